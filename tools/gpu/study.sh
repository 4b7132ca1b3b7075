#!/usr/bin/env bash
# The towel study of docs/results.md on one GPU, as a chain of device calls on one warm machine: every call runs
# this same script, which continues where the last call stopped (datagen skips committed segments, training
# resumes from checkpoints, the live eval reuses finished records) and stops starting work at its deadline.
#
#   bash tools/gpu/study.sh [SECONDS]        # default 540; results packed into $OUT/study.tgz
#
# Environment: STUDY (work folder, default /tmp/study), UPDATES (per model, default 3000), EPISODES (training
# episodes, default 1024), SEGMENT (episodes per segment = simulator batch, default 256), HELDOUT (default 64),
# DATAGEN / EVAL (configs, default the towel ones), WM (suffix of the worldmodel configs: "" = full size, "-tiny"
# for a CPU dry run), DTYPE (model.compute_dtype, default bfloat16), REPLAY (episodes of a dataset written with
# particles for the dissertation's replayed protocol beside the live one, default 32; 0 skips it), SEEDS (further
# training seeds, e.g. "1 2 3": each pair trained on the same data with only train.seed changed and evaluated live
# on the same sets, then all seeds pooled by `planners compare` and evaluated offline; default none).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2
S=${STUDY:-/tmp/study}; UPDATES=${UPDATES:-3000}; EPISODES=${EPISODES:-1024}; HELDOUT=${HELDOUT:-64}
SEGMENT=${SEGMENT:-256}; DATAGEN=${DATAGEN:-configs/datagen/towel.yaml}; EVAL=${EVAL:-configs/eval/towel.yaml}
WM=${WM:-}; DTYPE=${DTYPE:-bfloat16}; OUT=${OUT:-$S/out}; REPLAY=${REPLAY:-32}
END=$(( $(date +%s) + ${1:-540} ))
mkdir -p "$S" "$OUT"
LOG=$S/study.log
say() { echo "[$(date +%T)] $*" | tee -a "$LOG"; }
left() { echo $(( END - $(date +%s) )); }
pack() {  # the small artifacts, one file (the device returns at most 8)
  (cd "$S" && tar czf "$OUT/study.tgz" --ignore-failed-read stages.jsonl ./*.log \
      data/manifest.json data-heldout/manifest.json ./*/metrics.jsonl ./*/config.yaml offline eval/*.json \
      eval/*.md eval/*.csv eval/*.png eval/records/*/*.json eval/videos eval-s*/*.json eval-s*/*.md \
      eval-s*/records/*/*.json compare offline-seeds 2>/dev/null)
}
stage() {  # stage NAME CMD...: run with the remaining time, record its wall time and exit status
  local name=$1; shift
  local t=$(left)
  if [ "$t" -le 20 ]; then say "skip $name: deadline"; pack; exit 0; fi
  say "start $name"
  local t0=$(date +%s)
  timeout "$t" "$@" >> "$S/$name.log" 2>&1
  local rc=$?
  echo "{\"stage\": \"$name\", \"wall_s\": $(( $(date +%s) - t0 )), \"rc\": $rc}" >> "$S/stages.jsonl"
  say "end $name rc=$rc ($(( $(date +%s) - t0 )) s)"; tail -n 3 "$S/$name.log" | tee -a "$LOG"
  return $rc
}
trained() { python3 -c "import sys; from worldmodel.checkpoint import latest_step as l; \
s = l('$S/$1'); sys.exit(0 if s is not None and s >= $UPDATES else 1)" 2>/dev/null; }
train_pair() {  # train_pair SUFFIX [--set K=V ...]: both models at once, into $S/rssmSUFFIX and $S/tssmSUFFIX
  local sfx=$1 m p; shift
  local pids=()
  for m in rssm tssm; do  # side by side: the RSSM's small sequential kernels fill the gaps of the TSSM's large ones
    trained $m$sfx && continue
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 stage train-$m$sfx python3 -m worldmodel.cli train \
      --config configs/worldmodel/$m$WM.yaml --data "$S/data" --out "$S/$m$sfx" --steps "$UPDATES" --quiet \
      --set model.compute_dtype=$DTYPE --set train.ckpt_every=250 --set train.keep=2 "$@" &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  pack
  trained rssm$sfx && trained tssm$sfx || { say "training unfinished; rerun to continue"; exit 0; }
}
MODEL_FREE="random random_on_mask oracle"

nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >> "$LOG"
stage datagen python3 -m datagen.cli run --config "$DATAGEN" --out "$S/data" \
  --episodes "$EPISODES" --set episodes_per_segment="$SEGMENT" --no-progress || { pack; exit 1; }
stage heldout python3 -m datagen.cli run --config "$DATAGEN" --out "$S/data-heldout" \
  --episodes "$HELDOUT" --set seed=1000 --set episodes_per_segment=64 --no-progress || { pack; exit 1; }

train_pair ""

[ -f "$S/offline/tables.json" ] || stage offline python3 -m worldmodel.cli eval --checkpoint "$S/rssm" "$S/tssm" \
  --names rssm tssm --data "$S/data-heldout" --out "$S/offline" --split all
pack
stage live python3 -m planners.cli eval --config "$EVAL" --out "$S/eval" --quiet \
  $(printf -- '--agent %s ' $MODEL_FREE) --agent rssm="$S/rssm" --agent tssm="$S/tssm"
pack
if [ "$REPLAY" -gt 0 ] && [ ! -f "$S/eval/replay-all.json" ]; then
  stage replaydata python3 -m datagen.cli run --config "$DATAGEN" --out "$S/data-replay" --episodes "$REPLAY" \
    --set seed=2000 --set store_particles=true --set episodes_per_segment=$(( REPLAY < 64 ? REPLAY : 64 )) \
    --no-progress || { pack; exit 1; }
  stage replay python3 -m planners.cli eval --config "$EVAL" --replay "$S/data-replay" --split all --out "$S/eval" \
    --quiet --agent random_on_mask --agent oracle --agent rssm="$S/rssm" --agent tssm="$S/tssm"
  pack
fi
if [ -n "${SEEDS:-}" ]; then
  folders=("$S/eval"); ckpts=("$S/rssm" "$S/tssm"); names=(rssm tssm)
  for seed in $SEEDS; do
    train_pair "-s$seed" --set train.seed="$seed"
    E=$S/eval-s$seed
    # The eval sets and the model-free agents' records do not depend on the models: copied, not run again.
    (cd "$S/eval" && for f in evalset-*.json records/*/*.npz records/*/*.json; do
      [[ $f == evalset-* || " $MODEL_FREE " == *" $(basename "${f%.*}") "* ]] || continue
      mkdir -p "$E/$(dirname "$f")" && cp -n "$f" "$E/$f"
    done)
    stage live-s$seed python3 -m planners.cli eval --config "$EVAL" --out "$E" --quiet --no-video \
      $(printf -- '--agent %s ' $MODEL_FREE) --agent rssm="$S/rssm-s$seed" --agent tssm="$S/tssm-s$seed" \
      || { pack; exit 1; }
    folders+=("$E"); ckpts+=("$S/rssm-s$seed" "$S/tssm-s$seed"); names+=(rssm-s$seed tssm-s$seed)
  done
  stage compare python3 -m planners.cli compare "${folders[@]}" --out "$S/compare"
  [ -f "$S/offline-seeds/tables.json" ] || stage offline-seeds python3 -m worldmodel.cli eval \
    --checkpoint "${ckpts[@]}" --names "${names[@]}" --data "$S/data-heldout" --out "$S/offline-seeds" --split all
  pack
fi
say "study done"
