#!/usr/bin/env bash
# GPU benchmarks of docs/benchmarks.md in one device call (under 8 minutes after tools/gpu/install.sh), most
# important first, each with its own time limit and its JSON lines tee'd to $OUT (a timed-out call keeps them):
# simulator (self-collision on), world-model training float32 vs bfloat16, CEM planning float32 vs bfloat16.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2
OUT=${OUT:-/tmp/bench}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
json() { grep '^{' | tee -a "$OUT/$1"; }
timeout 170 python3 benchmarks/sim.py --garments towel64 --envs 256 1024 --self-collision on --repeats 2 2>&1 | json sim.jsonl
for m in tssm rssm; do
  for dt in float32 bfloat16; do
    [ "$m$dt" = rssmfloat32 ] && continue  # session 2 has it; keep the call short
    timeout 75 python3 benchmarks/worldmodel.py --models $m --train-only --steps 20 --set model.compute_dtype=$dt \
      2>&1 | sed "s/}$/, \"compute_dtype\": \"$dt\"}/" | json worldmodel.jsonl
  done
done
timeout 80 python3 benchmarks/planners.py --models tssm --envs 1 40 --repeats 5 --set model.compute_dtype=bfloat16 \
  2>&1 | json planners.jsonl
timeout 40 python3 benchmarks/planners.py --models tssm --envs 1 --repeats 5 2>&1 | json planners.jsonl
