#!/usr/bin/env bash
# On a lent multi-GPU host (after tools/gpu/install.sh): the scaling tables of docs/benchmarks.md. JSON lines go to
# $OUT/scaling.jsonl. Keep NCCL_NVLS_ENABLE=0 and the other multicast-off variables the machine sets (KINDS.md).
#
#   bash tools/gpu/scaling.sh train      # TSSM and RSSM, bfloat16: strong (batch 50 in all) and weak (50 per GPU)
#   bash tools/gpu/scaling.sh datagen    # towel datagen with 1, 2, ... G local workers, one per GPU (+ Ray)
#   bash tools/gpu/scaling.sh curve      # the first minutes' loss curve on all G GPUs against one GPU's
#
# Environment: GPUS (device counts, default "1 2 4 8" up to what nvidia-smi lists), MODELS (default "tssm rssm";
# for curve one model per call fits the 10 minutes), EPISODES (datagen episodes per worker, default 256), SEGMENT
# (episodes per segment, default 128), STEPS (curve updates, default 2000).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2 NCCL_NVLS_ENABLE=0
OUT=${OUT:-/tmp/scaling}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
G=$(nvidia-smi -L | grep -c '^GPU ')
COUNTS=""; for n in ${GPUS:-1 2 4 8}; do [ "$n" -le "$G" ] && COUNTS="$COUNTS $n"; done
json() { grep '^{' | sed "s/}$/, \"job\": \"$1\"}/" | tee -a "$OUT/scaling.jsonl"; }
case ${1:-train} in
  train)
    for m in ${MODELS:-tssm rssm}; do
      for mode in strong weak; do
        flag=; [ $mode = weak ] && flag=--weak
        timeout 280 python3 benchmarks/worldmodel.py --models "$m" --train-only --steps 20 $flag --devices $COUNTS \
          --set model.compute_dtype=bfloat16 2>&1 | json "train-$mode"
      done
    done ;;
  curve)  # strong scaling (the same batches), every update's loss, and the curves' gap (benchmarks/worldmodel.py)
    for m in ${MODELS:-tssm rssm}; do
      timeout 560 python3 benchmarks/worldmodel.py --models "$m" --train-only --steps "${STEPS:-2000}" --losses \
        --devices 1 "$G" --set model.compute_dtype=bfloat16 2>&1 | json train-curve
    done ;;
  datagen)
    for n in $COUNTS; do
      timeout 400 python3 benchmarks/datagen.py --config configs/datagen/towel.yaml --workers "$n" \
        --episodes $(( n * ${EPISODES:-256} )) --set episodes_per_segment="${SEGMENT:-128}" 2>&1 | json datagen
    done
    if python3 -c "import ray" 2>/dev/null; then  # the Ray backend on this host: a task per segment, a GPU each
      timeout 400 python3 benchmarks/datagen.py --config configs/datagen/towel.yaml --workers "$G" --backend ray \
        --episodes $(( G * ${EPISODES:-256} )) --set episodes_per_segment="${SEGMENT:-128}" 2>&1 | json datagen-ray
    fi ;;
  *) echo "usage: $0 train|datagen|curve" >&2; exit 2 ;;
esac
