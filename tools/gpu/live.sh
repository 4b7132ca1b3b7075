#!/usr/bin/env bash
# GPU: live-evaluation wall time per agent (40 towels x 20 actions) and datagen throughput.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
timeout 300 python3 benchmarks/planners.py --live --episodes 40 --steps 20 2>&1 | grep -v "^Warp" | tee $OUT/live_gpu.jsonl
timeout 240 python3 benchmarks/datagen.py --config configs/datagen/towel.yaml --episodes 512 2>&1 | tail -5 | tee $OUT/datagen_gpu.jsonl
