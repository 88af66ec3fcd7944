"""Prints a markdown table of medians and speedups from a pytest-benchmark JSON file.

    python benchmarks/speedup_table.py ops.json [model.json ...]

Rows are benchmark groups; columns are the implementations (the `impl` parameter); the speedups are
each implementation's median against the reference's, measured in the same run.
"""

import json
import platform
import sys
from collections import defaultdict


def table(paths):
    groups, came_from, cards, single = defaultdict(dict), {}, set(), []
    machine = None
    for path in paths:
        with open(path) as f:
            data = json.load(f)
        machine = machine or data.get("machine_info", {})
        for bench in data["benchmarks"]:
            group = bench["group"]
            if came_from.setdefault(group, path) != path:  # a speedup compares timings of one run
                raise SystemExit(f"group {group} is in both {came_from[group]} and {path}: give files of "
                                 "different groups (each measured in one run)")
            if "card" in bench.get("extra_info", {}):
                cards.add(bench["extra_info"]["card"])
            if "impl" not in bench["params"]:  # a measurement of its own (bench_ops' first touch), no speedup
                single.append(f"- {bench['name']}: median {bench['stats']['median'] * 1e3:.2f} ms")
                continue
            groups[group][bench["params"]["impl"]] = bench["stats"]["median"]
    impls = [i for i in ("reference", "torch", "ext") if any(i in g for g in groups.values())]
    impls += sorted({i for g in groups.values() for i in g} - set(impls))
    lines = [f"machine: {machine.get('cpu', {}).get('brand_raw', platform.processor())}, "
             f"{machine.get('cpu', {}).get('count', '?')} cores, python {machine.get('python_version', '?')}"
             + (f"; card: {', '.join(sorted(cards))}" if cards else ""), "",
             "| group | " + " | ".join(f"{i} median (ms)" for i in impls) + " | "
             + " | ".join(f"{i} speedup" for i in impls if i != "reference") + " |",
             "|" + "---|" * (1 + 2 * len(impls) - 1)]
    for name in sorted(groups):
        g = groups[name]
        ref = g.get("reference")
        medians = [f"{g[i] * 1e3:.2f}" if i in g else "" for i in impls]
        speedups = [f"{ref / g[i]:.1f}x" if ref and i in g else "" for i in impls if i != "reference"]
        lines.append(f"| {name} | " + " | ".join(medians) + " | " + " | ".join(speedups) + " |")
    return "\n".join(lines + ([""] + single if single else []))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    print(table(sys.argv[1:]))
