#!/usr/bin/env bash
# Short reward-free pre-training on walker from pixels (cpu preset) with each explorer, one after
# another on one thread, then one PNG of their intrinsic rewards. Evidence that every explorer
# pre-trains end to end at a real scale; not a reproduction of the paper's 2M-frame runs.
#   bash scripts/pretrain_walker.sh [FRAMES] [EXPLORER...]     (default 6000 frames, all)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
frames=${1:-6000}
shift || true
explorers=("${@:-random lbs icm rnd p2e apt diayn aps}")
explorers=(${explorers[@]})
out=runs/pretrain-walker
mkdir -p "$out"
# Explorer networks sized like the cpu preset's (its reward head 2x256, encoder depth 16).
config() {
  case "$1" in
    lbs) printf 'layers = 2\nunits = 256' ;;
    rnd) printf 'cnn_depth = 16' ;;
    *) printf '' ;;
  esac
}
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
for e in "${explorers[@]}"; do
  start=$(date +%s)
  target/release/reverie pretrain --explorer "$e" --domain walker --preset cpu --frames "$frames" \
    --run "$out/$e" --set train.log_every_updates=10 --set "explore.config=\"$(config "$e" | sed 's/$/\\n/' | tr -d '\n')\"" \
    --set train.report_every_frames=0 --quiet > "$out/$e.log" 2>&1
  echo "$e: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
done
runs=()
for e in "${explorers[@]}"; do runs+=("$out/$e"); done
target/release/reverie plot "${runs[@]}" --key imag_reward_raw -o "$out/intrinsic_rewards.png"
