#!/usr/bin/env bash
# GPU: live-evaluation wall time per agent (40 towels x 20 actions; docs/benchmarks.md, planners). The four agents
# took 327 s on an H100 (session 25, compiles included), so this fills most of one call; datagen throughput is
# tools/gpu/datagen.sh. Extra arguments go to benchmarks/planners.py (e.g. --set model.compute_dtype=bfloat16).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2
timeout 540 python3 benchmarks/planners.py --live --episodes 40 --steps 20 "$@" 2>&1 | grep '^{' | tee $OUT/live_gpu.jsonl
