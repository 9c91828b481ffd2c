#!/usr/bin/env bash
# Step latency of the step API (runtime/benches/agent.rs) beside its PyTorch twin
# (scripts/bench_agent.py, fp32 and autocast-bf16), interleaved per preset, planner and thread
# count; then the budget and step_batch lines and a table of medians and ratios.
# Usage: scripts/bench_agent.sh [out.jsonl]   (needs .venv-bench with torch)
# Env: THREADS="1 2", PRESETS="cpu urlb-pixels", PLANNERS="actor dyna_mpc mppi", STEPS=5
#      (planners; the actor takes 10x), WARMUP=2, BUDGET_cpu=250 / BUDGET_urlb=1500 (ms, dyna-mpc,
#      about two iterations of each preset's model), BATCH=8, SKIP_BF16="urlb-pixels_mppi" (autocast-bf16
#      runs skipped: that one takes minutes a step).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${1:-bench_agent.jsonl}
py=${PYTHON:-.venv-bench/bin/python}
steps=${STEPS:-5}
warm=${WARMUP:-2}
cargo build --release -p reverie-planner-actor -p reverie-planner-dyna-mpc -p reverie-planner-mppi 2>&1 | tail -1
exe=$(cargo bench -p reverie --bench agent --no-run 2>&1 | sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
load() { echo "{\"load\":\"$(uptime | sed 's/.*load average: //')\",\"at\":\"$(date -u +%FT%TZ)\",\"what\":\"$1\"}" | tee -a "$out"; }
# Model shapes of each preset, as the Python twin takes them.
shapes() {
  case "$1" in
    cpu) echo "--depth 16 --deter 128 --hidden 128 --stoch 16 --discrete 16 --units 256 --layers 2" ;;
    urlb-pixels) echo "--depth 48 --deter 200 --hidden 200 --stoch 32 --discrete 32 --units 400 --layers 4" ;;
  esac
}
budget() { case "$1" in cpu) echo "${BUDGET_cpu:-250}" ;; *) echo "${BUDGET_urlb:-1500}" ;; esac; }
for th in ${THREADS:-1 2}; do
  for preset in ${PRESETS:-cpu urlb-pixels}; do
    for p in ${PLANNERS:-actor dyna_mpc mppi}; do
      n=$steps; [ "$p" = actor ] && n=$((steps * 10))
      load "$preset $p threads $th"
      RAYON_NUM_THREADS=$th CANDLE_NUM_THREADS=$th "$exe" --preset "$preset" --planners "$p" \
        --steps "$steps" --warmup "$warm" --batch 1 | tee -a "$out"
      for bf in 0 1; do
        case " ${SKIP_BF16-urlb-pixels_mppi} " in *" ${preset}_$p "*) [ "$bf" = 1 ] && continue ;; esac
        OMP_NUM_THREADS=$th "$py" scripts/bench_agent.py --preset "$preset" --planner "$p" $(shapes "$preset") \
          --steps "$n" --warmup "$warm" --threads "$th" --bf16 "$bf" | tee -a "$out"
      done
    done
    load "$preset budget and batch threads $th"
    RAYON_NUM_THREADS=$th CANDLE_NUM_THREADS=$th "$exe" --preset "$preset" --planners "" \
      --steps "$((steps * 4))" --warmup "$warm" --budget "$(budget "$preset")" --batch "${BATCH:-8}" | tee -a "$out"
  done
done
load "end"
"$py" - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{") and '"fw"' in l]
med = {}
for r in rows:  # the latest line of each
    med[(r["fw"], r["bench"], r["variant"], r["threads"])] = r
print(f"\n{'step':28} {'thr':>3} {'ours p50':>9} {'p99':>9} {'torch':>9} {'bf16':>9} {'ratio':>6}")
for (fw, bench, var, th), r in med.items():
    if fw != "reverie":
        continue
    if bench == "agent_step":
        t = med.get(("torch", bench, var, th)); tb = med.get(("torch", bench, var + "_bf16", th))
        bar = min(x["median_ms"] for x in (t, tb) if x) if (t or tb) else None
        ratio = f"{r['median_ms'] / bar:6.2f}" if bar else "     -"
        f = lambda x: f"{x['median_ms']:9.2f}" if x else "        -"
        print(f"{var:28} {th:>3} {r['median_ms']:9.2f} {r['p99_ms']:9.2f} {f(t)} {f(tb)} {ratio}")
    else:
        extra = f" budget {r['budget_ms']} ms, p99/budget {r['p99_over_budget']}" if "budget_ms" in r else ""
        print(f"{bench} {var:28} {th:>3} p50 {r['median_ms']:.3f} p99 {r['p99_ms']:.3f}{extra}")
PY
