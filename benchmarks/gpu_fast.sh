#!/usr/bin/env bash
# The fast inference path (dcvsmnet.fast) on a GPU machine, in the same call as benchmarks/gpu.sh,
# which builds the extension in place first:
#
#   OUT=/tmp/gpu_out bash benchmarks/gpu.sh; OUT=/tmp/gpu_out bash benchmarks/gpu_fast.sh
#
# Runs the CUDA tests of tests/test_fast.py, times benchmarks/bench_fast.py on cuda (reference vs fast
# float32 / bfloat16 at 384x1248: batch 1 at default precision and with TF32 off, batch 4), then
# benchmarks/latency_vs_resolution.py. Files in $OUT: fast_tests.log, bench_fast.log,
# bench_fast_cuda.json, bench_fast_cuda.md, latency_vs_resolution.{md,json,png,log}. Each stage has
# a time limit (2 + 3 + 1.5 minutes; expected about 2.5 minutes in all on an H100, not yet measured), so
# that a hang still leaves the others' results.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/gpu_out}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export PYTHONPATH=$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}
status=0
"$PY" -c "import dcvsm_ext; assert dcvsm_ext.has_cuda(), 'no CUDA kernels in the build: run benchmarks/gpu.sh first'" || exit 1

echo "== fast path: CUDA tests"
SECONDS=0
timeout 120 "$PY" -m pytest -q -m cuda -p no:cacheprovider -rfEs tests/test_fast.py >"$OUT/fast_tests.log" 2>&1 || status=1
tail -8 "$OUT/fast_tests.log"
echo "tests in ${SECONDS}s"

echo "== fast path: benchmarks"
SECONDS=0
timeout 180 "$PY" -m pytest -q -p no:cacheprovider benchmarks/bench_fast.py -k cuda \
  --benchmark-columns=min,median,max --benchmark-json="$OUT/bench_fast_cuda.json" >"$OUT/bench_fast.log" 2>&1 || status=1
tail -3 "$OUT/bench_fast.log"
[ -f "$OUT/bench_fast_cuda.json" ] && "$PY" benchmarks/bench_fast.py "$OUT/bench_fast_cuda.json" >"$OUT/bench_fast_cuda.md"
echo "benchmarks in ${SECONDS}s"

echo "== latency against resolution"
SECONDS=0
timeout 90 "$PY" benchmarks/latency_vs_resolution.py --out "$OUT" --rounds 10 >"$OUT/latency_vs_resolution.log" 2>&1 \
  || { status=1; tail -20 "$OUT/latency_vs_resolution.log"; }
echo "latency in ${SECONDS}s"
[ -f "$OUT/bench_fast_cuda.md" ] && cat "$OUT/bench_fast_cuda.md"
[ -f "$OUT/latency_vs_resolution.md" ] && cat "$OUT/latency_vs_resolution.md"
exit $status
