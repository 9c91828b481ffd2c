#!/usr/bin/env bash
# One world-model update and one actor-critic update at the reference shapes, candle (reverie)
# beside the PyTorch twin in scripts/torch_fixtures.py, interleaved, at 1 and 2 threads.
# Usage: scripts/bench_update.sh [out.jsonl]  (needs .venv-bench with torch, see torch_fixtures.py)
# Env: SHAPES="16 50" (batch sizes; sequence length 50), THREADS="1 2", REPS=3, WARMUP=1,
# PRECISIONS="fp32" (bf16: reverie's agent.precision = "bf16" beside torch under autocast bf16).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${1:-bench_update.jsonl}
py=${PYTHON:-.venv-bench/bin/python}
exe=$(cargo bench -p reverie --bench update --no-run 2>&1 | sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
reps=${REPS:-3}
warm=${WARMUP:-1}
for b in ${SHAPES:-16 50}; do
  for th in ${THREADS:-1 2}; do
    for which in wm ac; do
      for prec in ${PRECISIONS:-fp32}; do
        RAYON_NUM_THREADS=$th CANDLE_NUM_THREADS=$th "$exe" "$which" --batch "$b" --seq 50 \
          --reps "$reps" --warmup "$warm" --precision "$prec" | tee -a "$out"
        OMP_NUM_THREADS=$th "$py" scripts/torch_fixtures.py bench "$which" --batch "$b" --seq 50 \
          --threads "$th" --reps "$reps" --warmup "$warm" --autocast "$([ "$prec" = bf16 ] && echo 1 || echo 0)" \
          | tee -a "$out"
      done
    done
  done
done
