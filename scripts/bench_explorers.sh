#!/usr/bin/env bash
# Per-update cost of each explorer plugin at the reference shapes, through the plugin ABI
# (runtime/benches/explorers.rs) beside its PyTorch twin (scripts/explorer_fixtures.py bench),
# interleaved per explorer and thread count; then one full agent update at B=50 (the wm + ac runs
# of scripts/bench_update.sh) and APT's k-NN (knn_bench) beside torch.cdist + topk; then a table.
# Usage: scripts/bench_explorers.sh [out.jsonl]   (needs .venv-bench with torch)
# Env: THREADS="1 2", EXPLORERS="lbs p2e icm rnd apt diayn aps", REPS=3, WARMUP=1,
#      REPS_<explorer>=n / WARMUP_<explorer>=n per explorer (e.g. REPS_p2e=1 for the slow ones),
#      UPDATE_THREADS="1" (thread counts for the full update; "" skips it and the table then uses
#      UPDATE_MS, a full update's ms taken from BENCHMARKS.md), UPDATE_REPS=1, UPDATE_WARMUP=1,
#      KNN_THREADS="1 2" ("" skips the k-NN comparison).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${1:-bench_explorers.jsonl}
py=${PYTHON:-.venv-bench/bin/python}
reps=${REPS:-3}
warm=${WARMUP:-1}
cargo build --release -p reverie-explorer-lbs -p reverie-explorer-p2e -p reverie-explorer-icm \
  -p reverie-explorer-rnd -p reverie-explorer-apt -p reverie-explorer-diayn -p reverie-explorer-aps \
  --example knn_bench 2>&1 | tail -1
exe=$(cargo bench -p reverie --bench explorers --no-run 2>&1 | sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
load() { echo "{\"load\":\"$(uptime | sed 's/.*load average: //')\",\"at\":\"$(date -u +%FT%TZ)\",\"what\":\"$1\"}" | tee -a "$out"; }
for th in ${THREADS:-1 2}; do
  for e in ${EXPLORERS:-lbs p2e icm rnd apt diayn aps}; do
    r=$(eval echo "\${REPS_$e:-$reps}"); w=$(eval echo "\${WARMUP_$e:-$warm}")
    load "$e threads $th"
    RAYON_NUM_THREADS=$th CANDLE_NUM_THREADS=$th "$exe" --only "$e" --reps "$r" --warmup "$w" | tee -a "$out"
    OMP_NUM_THREADS=$th "$py" scripts/explorer_fixtures.py bench "$e" --threads "$th" --reps "$r" \
      --warmup "$w" | tee -a "$out"
  done
done
if [ -n "${UPDATE_THREADS-1}" ]; then
  uexe=$(cargo bench -p reverie --bench update --no-run 2>&1 | sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
  for th in ${UPDATE_THREADS-1}; do
    for which in wm ac; do
      load "update $which threads $th"
      RAYON_NUM_THREADS=$th CANDLE_NUM_THREADS=$th "$uexe" "$which" --batch 50 --seq 50 \
        --reps "${UPDATE_REPS:-1}" --warmup "${UPDATE_WARMUP:-1}" | tee -a "$out"
      OMP_NUM_THREADS=$th "$py" scripts/torch_fixtures.py bench "$which" --batch 50 --seq 50 \
        --threads "$th" --reps "${UPDATE_REPS:-1}" --warmup "${UPDATE_WARMUP:-1}" | tee -a "$out"
    done
  done
fi
for th in ${KNN_THREADS-1 2}; do
  load "knn threads $th"
  s=$(RAYON_NUM_THREADS=$th target/release/examples/knn_bench | tee -a "$out.knn.txt" | tee /dev/stderr |
    sed -n 's/.*blocked GEMM + top-k.*: *\([0-9.]*\) s/\1/p')
  echo "{\"fw\":\"reverie\",\"bench\":\"knn_40000x200\",\"variant\":\"blocked_gemm_topk\",\"threads\":\"$th\",\"median_ms\":$(awk "BEGIN{print $s*1000}"),\"reps\":1}" | tee -a "$out"
  OMP_NUM_THREADS=$th "$py" - "$th" <<'PY' | tee -a "$out"
import json, sys, time, torch
sys.path.insert(0, "scripts")
from explorer_fixtures import knn_dists
th = int(sys.argv[1]); torch.set_num_threads(th)
x = torch.randn(40000, 200, generator=torch.Generator().manual_seed(0)).tanh()
t0 = time.perf_counter(); knn_dists(x, 12, chunk=2048); ms = (time.perf_counter() - t0) * 1e3
print(json.dumps(dict(fw="torch", bench="knn_40000x200", variant="cdist_topk_chunk2048", threads=str(th),
                      median_ms=round(ms, 1), min_ms=round(ms, 1), reps=1, all_ms=[round(ms, 1)])))
PY
done
load "end"
"$py" - "$out" "${UPDATE_MS:-}" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{") and '"fw"' in l]
fixed = float(sys.argv[2]) if sys.argv[2] else None
med = {}
for r in rows:  # the latest line of each (fw, bench, threads)
    med[(r["fw"], r["bench"], r["threads"])] = r["median_ms"]
def update(fw, th):
    for t in (th, "1"):
        a, b = med.get((fw, "wm_update", t)), med.get((fw, "ac_update", t))
        if a is not None and b is not None:
            return a + b, t
    return fixed, "BENCHMARKS.md"
print(f"\n{'explorer call':28} {'thr':>3} {'ours ms':>10} {'torch ms':>10} {'ratio':>6}")
for (fw, bench, th), ours in med.items():
    if fw != "reverie" or bench.startswith("knn"):
        continue
    t = med.get(("torch", bench, th))
    ratio = f"{ours / t:6.2f}" if t else "     -"
    print(f"{bench:28} {th:>3} {ours:10.1f} {t if t is not None else float('nan'):10.1f} {ratio}")
print(f"\nshare of one full update at B=50 (wm + ac; ours: candle, torch: torch twin)")
for (fw, bench, th), ours in med.items():
    if fw == "reverie" and bench.endswith("_total"):
        t = med.get(("torch", bench, th))
        uo, so = update("candle", th)
        ut, st = update("torch", th)
        po = f"{100 * ours / uo:6.1f}%" if uo else "      -"
        pt = f"{100 * t / ut:6.1f}%" if (t and ut) else "      -"
        print(f"{bench[:-6]:8} threads {th}: ours +{po} of {uo or float('nan'):.0f} ms (update at {so} thr), "
              f"torch +{pt} of {ut or float('nan'):.0f} ms (update at {st} thr)")
for (fw, bench, th), v in med.items():
    if bench.startswith("knn"):
        print(f"knn 40000x200 {fw} threads {th}: {v:.0f} ms")
PY
