#!/usr/bin/env bash
# GPU benchmarks of docs/benchmarks.md, one command (under 10 minutes): planner, simulator, world-model training.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
timeout 170 python3 benchmarks/planners.py --models rssm tssm --envs 1 40 --repeats 5 2>&1 | grep -v "^Warp" | tee $OUT/planners_gpu.jsonl
timeout 220 python3 benchmarks/sim.py --garments towel64 --envs 64 256 1024 --self-collision on --repeats 3 2>&1 | tee $OUT/sim_gpu.jsonl
timeout 150 python3 benchmarks/worldmodel.py --models rssm tssm --steps 20 2>&1 | tee $OUT/worldmodel_gpu.jsonl
