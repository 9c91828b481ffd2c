#!/usr/bin/env bash
# Fine-tuning evidence on walker_stand at the cpu-state preset (state observations): from an LBS
# pre-training snapshot vs from scratch, acting with the actor vs with Dyna-MPC, one run after
# another on one thread. A small-scale check of the paper's protocol (its runs: 2M pre-training
# frames from pixels, 100k fine-tuning frames), not a reproduction.
#   bash scripts/finetune_walker.sh [PRETRAIN_FRAMES] [FRAMES] [SEED...]   (default 10000 10000 1)
# Env: DYNA_CONFIG, the Dyna-MPC plugin's config (default "iterations = 4\nsamples = 256": a third
# of the reference's 12 × 512 per step, so that a run fits in under an hour on one thread; "" for
# the reference's), EVAL_EPISODES (5 for actor runs, 3 for planner runs: each planner step costs
# ~0.2 s at 4 × 256 here). Then: reverie plot --eval runs/finetune-walker/{lbs,scratch}-* -o ...
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
pre_frames=${1:-10000}
frames=${2:-10000}
shift 2 || true
seeds=("${@:-1}")
seeds=(${seeds[@]})
dyna_config=${DYNA_CONFIG-iterations = 4\\nsamples = 256}
out=runs/finetune-walker
mkdir -p "$out"
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
done_before() { grep -q "^$1:" "$out/times.txt" 2>/dev/null; }
timed() { # name, command... (a run cut short is started again from nothing)
  local name=$1 start
  shift
  rm -rf "${out:?}/$name"
  start=$(date +%s)
  "$@" --quiet > "$out/$name.log" 2>&1
  echo "$name: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
}
for s in "${seeds[@]}"; do
  pre=$out/pretrain-lbs-s$s
  done_before "pretrain-lbs-s$s" || timed "pretrain-lbs-s$s" target/release/reverie pretrain --explorer lbs \
    --domain walker --preset cpu-state --frames "$pre_frames" --seed "$s" --run "$pre" \
    --set 'explore.config="layers = 2\nunits = 256"'
  snapshot=$pre/ckpt/$(cat "$pre/ckpt/LATEST")
  for planner in actor dyna_mpc; do
    eval_set=(--set train.eval_every_frames=5000)
    if [ "$planner" = actor ]; then
      eval_set+=(--set train.num_eval_episodes=5)
    else
      eval_set+=(--set "train.num_eval_episodes=${EVAL_EPISODES:-3}" --set "finetune.planner_config=\"$dyna_config\"")
    fi
    for init in lbs scratch; do
      name=$init-$planner-s$s
      done_before "$name" && continue
      from=()
      [ "$init" = lbs ] && from=(--from "$snapshot")
      timed "$name" target/release/reverie finetune "${from[@]}" --task walker_stand --preset cpu-state \
        --planner "$planner" --frames "$frames" --seed "$s" --run "$out/$name" "${eval_set[@]}"
    done
  done
done
