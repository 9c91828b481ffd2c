#!/usr/bin/env bash
# The paper's oracle analyses end to end at the smallest scale (docs/results/analyses): on the point
# mass, four tasks (reward widths 0.02, 0.05, 0.2, 0.5), one Plan2Explore pre-training, per task an
# oracle (`reverie train` on the task), a fine-tune from the snapshot with the decoder frozen, then
#   reverie protocol discrepancy   (paper Eq. 1 along the oracle's episodes)
#   reverie protocol intrinsic     (the explorer's reward of the oracle's episodes, Table 1's x)
#   reverie protocol correlate     (Pearson r and p across the tasks)
#   bash scripts/analyses_pointmass.sh OUT [ORACLE_FRAMES] [FINETUNE_FRAMES] [EPISODES]
# Runs skip what their folder already holds; the CSV and the printed lines land in OUT.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=${1:?usage: analyses_pointmass.sh OUT [ORACLE_FRAMES] [FINETUNE_FRAMES] [EPISODES]}
oracle_frames=${2:-10000}
ft_frames=${3:-4000}
episodes=${4:-30}
bin=${REVERIE:-$root/target/release/reverie}
mkdir -p "$out"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1} CANDLE_NUM_THREADS=1
env_cfg() { printf 'image_size = 0\nstate = true\naction_repeat = 2\nmax_steps = 100\nreward_width = %s' "$1"; }
once() { # dir, command...: runs the command unless dir holds a checkpoint
  local dir=$1
  shift
  [ -f "$dir/ckpt/LATEST" ] || "$@" --run "$dir" --quiet
}
pre=$out/pretrain-p2e
once "$pre" "$bin" pretrain --explorer p2e --preset tiny --env pointmass --frames 5000 \
  --set 'explore.snapshots=[5000]'
snap=$pre/snapshots/0000005000
csv=$out/tasks.csv
echo "task,width,oracle_return,finetuned_return,performance,discrepancy,intrinsic" > "$csv"
for w in 0.02 0.05 0.2 0.5; do
  cfg=$(env_cfg "$w")
  oracle=$out/oracle-w$w
  ft=$out/finetune-w$w
  once "$oracle" "$bin" train --preset tiny --env pointmass --frames "$oracle_frames" \
    --set "env.config=\"${cfg//$'\n'/\\n}\""
  once "$ft" "$bin" finetune --from "$snap" --env pointmass --frames "$ft_frames" \
    --set "env.config=\"${cfg//$'\n'/\\n}\"" --set agent.model.freeze_decoder=true \
    --set train.num_seed_frames=1000 --set train.eval_every_frames=2000 --set train.num_eval_episodes=10
  d=$("$bin" protocol discrepancy --pretrained "$snap" --finetuned "$ft" --oracle "$oracle" --episodes "$episodes")
  i=$("$bin" protocol intrinsic --snapshot "$snap" --oracle "$oracle" --episodes "$episodes")
  echo "$d" | tee -a "$out/analyses.txt"
  echo "$i" | tee -a "$out/analyses.txt"
  oracle_ret=$(echo "$d" | sed -n 's/.*return \([-0-9.]*\) ±.*/\1/p')
  disc=$(echo "$d" | sed -n 's/.*): \([-0-9.e]*\) ±.*/\1/p')
  intr=$(echo "$i" | sed -n 's/.*): \([-0-9.e]*\) ±.*/\1/p')
  ft_ret=$(grep '"kind":"eval"' "$ft/metrics.jsonl" | tail -1 | sed -n 's/.*"return":\([-0-9.e]*\).*/\1/p')
  perf=$(python3 -c "print($ft_ret / $oracle_ret)")
  echo "w$w,$w,$oracle_ret,$ft_ret,$perf,$disc,$intr" >> "$csv"
done
{
  "$bin" protocol correlate "$csv" --x intrinsic --y performance
  "$bin" protocol correlate "$csv" --x discrepancy --y performance
} | tee -a "$out/analyses.txt"
