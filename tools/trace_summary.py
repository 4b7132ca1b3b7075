"""Top operations of a jax.profiler Perfetto trace (``perfetto_trace.json.gz``), summed by name per process.

    python tools/trace_summary.py TRACE_DIR_OR_FILE [--top 30]

On a GPU trace the device streams are their own processes, so kernel time and host time are listed apart.
"""

import argparse
import collections
import gzip
import json
from pathlib import Path


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("path")
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args()
    path = Path(args.path)
    files = sorted(path.rglob("perfetto_trace.json.gz")) if path.is_dir() else [path]
    if not files:
        raise SystemExit(f"no perfetto_trace.json.gz under {path}")
    trace = json.load(gzip.open(files[-1]))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    total = collections.defaultdict(collections.Counter)
    count = collections.defaultdict(collections.Counter)
    for e in events:
        if e.get("ph") == "X":
            total[e["pid"]][e["name"]] += e.get("dur", 0)
            count[e["pid"]][e["name"]] += 1
    for pid, ops in total.items():
        print(f"== {names.get(pid, pid)}: {sum(ops.values()) / 1e3:.1f} ms in {sum(count[pid].values())} events")
        for name, us in ops.most_common(args.top):
            print(f"{us / 1e3:10.2f} ms {count[pid][name]:7d}  {name[:110]}")


if __name__ == "__main__":
    main()
