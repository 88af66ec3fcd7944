#!/usr/bin/env bash
# One call of a GPU machine does it all: builds the extension with its CUDA kernels, runs the CUDA
# tests, times the ops (benchmarks/gpu_report.py, then benchmarks/bench_ops.py on cuda) and writes
# everything under $OUT, the markdown table last on stdout.
#
#   OUT=/tmp/gpu_out benchmarks/gpu.sh      (needs a CUDA torch, nvcc and a GPU; builds in place)
#
# Files in $OUT: env.txt, build.log, tests.log, gpu_report.md, gpu_report.json, bench_ops.log,
# bench_ops_cuda.json, bench_ops_cuda.md. Each stage has a time limit, cut to what is left of LIMIT
# (default 560 s from the start, inside the device's 600 s per call), so that a hang still leaves the
# others' results.
set -uo pipefail
START=$(date +%s)
LIMIT=${LIMIT:-560}
within() {  # within SECONDS: SECONDS, or what is left of LIMIT if less (at least 1)
  local left=$(( LIMIT - ($(date +%s) - START) ))
  (( left < $1 )) && echo $(( left > 1 ? left : 1 )) || echo "$1"
}
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/gpu_out}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 MAX_JOBS=${MAX_JOBS:-$(nproc)} DCVSM_CUDA=1
export PYTHONPATH=$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}
status=0

{
  date -u
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.max.sm --format=csv
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"
  nvcc --version | tail -2
} 2>&1 | tee "$OUT/env.txt"

echo "== build"
SECONDS=0
if ! timeout -k 5 "$(within 300)" "$PY" setup.py build_ext --inplace >"$OUT/build.log" 2>&1; then
  tail -40 "$OUT/build.log"
  echo "build failed"
  exit 1
fi
grep -E "^dcvsm_ext:" "$OUT/build.log"
echo "built in ${SECONDS}s"
"$PY" -c "import dcvsm_ext; assert dcvsm_ext.has_cuda(), 'no CUDA kernels in the build'" || exit 1

echo "== CUDA tests"
SECONDS=0
timeout -k 5 "$(within 240)" "$PY" -m pytest -q -m cuda -p no:cacheprovider -n 4 --timeout 180 -rf \
  tests/test_ops.py tests/test_ops_cuda.py >"$OUT/tests.log" 2>&1 || status=1
tail -25 "$OUT/tests.log"
echo "tests in ${SECONDS}s"

echo "== benchmarks"
SECONDS=0
timeout -k 5 "$(within 200)" "$PY" benchmarks/gpu_report.py --out "$OUT" >"$OUT/gpu_report.log" 2>&1 || { status=1; tail -30 "$OUT/gpu_report.log"; }
rm -f "$OUT/gpu_report.log"
timeout -k 5 "$(within 120)" "$PY" -m pytest -q -p no:cacheprovider benchmarks/bench_ops.py -k cuda \
  --benchmark-json="$OUT/bench_ops_cuda.json" >"$OUT/bench_ops.log" 2>&1 || status=1
tail -3 "$OUT/bench_ops.log"
[ -f "$OUT/bench_ops_cuda.json" ] && "$PY" benchmarks/speedup_table.py "$OUT/bench_ops_cuda.json" >"$OUT/bench_ops_cuda.md"
echo "benchmarks in ${SECONDS}s"
[ -f "$OUT/bench_ops_cuda.md" ] && cat "$OUT/bench_ops_cuda.md"
[ -f "$OUT/gpu_report.md" ] && cat "$OUT/gpu_report.md"
exit $status
