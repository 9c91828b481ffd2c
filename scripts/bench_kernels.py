#!/usr/bin/env python3
"""Interleaved side-by-side timing of reverie's kernels against PyTorch (issue 5).

For each round, thread count and workload it runs, one after another: the PyTorch reference
(`../shared/bench/torch_reference.py`, or $TORCH_REFERENCE), the candle reference ops
(`kernels --mode ref`) and reverie's kernels (`kernels --mode fast`), then prints the median of the
per-run medians as a Markdown table (torch ms, candle ms, reverie ms, ratios) plus every raw
JSON line to stderr.

    python3 scripts/bench_kernels.py --rounds 3 --threads 1,2 --only w1,w2,w3,w4

Needs a release build of the bench (`cargo bench -p reverie-nn --bench kernels --no-run`) and a
Python with torch (default `.venv-bench/bin/python`, or $TORCH_PYTHON).
"""
import argparse, json, os, statistics, subprocess, sys
from collections import defaultdict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TORCH_PY = os.environ.get("TORCH_PYTHON", os.path.join(ROOT, ".venv-bench/bin/python"))
TORCH_REF = os.environ.get("TORCH_REFERENCE", os.path.join(ROOT, "../shared/bench/torch_reference.py"))

# workload -> (torch args, candle args); shapes identical on both sides.
WORKLOADS = {
    "w1": (["w1", "--batch", "160", "--reps", "3", "--warmup", "1", "--skip_fwdbwd", "1"],
           ["w1", "--batch", "160", "--reps", "3", "--warmup", "1"]),
    "w2": (["w2", "--reps", "10", "--warmup", "2"], ["w2", "--reps", "10", "--warmup", "2"]),
    "w3": (["w3", "--reps", "3", "--warmup", "1"], ["w3", "--reps", "3", "--warmup", "1"]),
    "w4": (["w4", "--reps", "5", "--warmup", "1"], ["w4", "--reps", "5", "--warmup", "1"]),
}


def bench_exe():
    out = subprocess.run(["cargo", "bench", "-p", "reverie-nn", "--bench", "kernels", "--no-run",
                          "--message-format", "json"], cwd=ROOT, capture_output=True, text=True, check=True)
    for line in out.stdout.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "kernels":
            return m["executable"]
    sys.exit("bench executable not found")


def run(cmd, env):
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if p.returncode != 0:
        sys.stderr.write(p.stdout + p.stderr)
        raise SystemExit(f"failed: {' '.join(cmd)}")
    rows = [json.loads(l) for l in p.stdout.splitlines() if l.startswith("{")]
    for r in rows:
        sys.stderr.write(json.dumps(r) + "\n")
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--only", default="w1,w2,w3,w4")
    ap.add_argument("--modes", default="torch,ref,fast")
    a = ap.parse_args()
    exe = bench_exe()
    res = defaultdict(list)  # (bench, threads, fw) -> [median per run]
    gmacs = {}
    for rnd in range(a.rounds):
        for th in a.threads.split(","):
            for w in a.only.split(","):
                targs, cargs = WORKLOADS[w]
                env = dict(os.environ, RAYON_NUM_THREADS=th, CANDLE_NUM_THREADS=th,
                           OMP_NUM_THREADS=th, MKL_NUM_THREADS=th)
                for mode in a.modes.split(","):
                    if mode == "torch":
                        rows = run([TORCH_PY, TORCH_REF] + targs + ["--threads", th], env)
                    else:
                        rows = run([exe] + cargs + ["--mode", mode], env)
                    for r in rows:
                        res[(r["bench"], th, mode)].append(r["median_ms"])
                        if "gmacs" in r:
                            gmacs[r["bench"]] = r["gmacs"]
        sys.stderr.write(f"round {rnd + 1} done; load {os.getloadavg()}\n")
    benches = sorted({b for (b, _, _) in res})
    print("| workload | threads | torch ms | candle ms | reverie ms | candle/torch | reverie/torch | GMACs |")
    print("|---|---|---|---|---|---|---|---|")
    for b in benches:
        for th in a.threads.split(","):
            med = {m: statistics.median(res[(b, th, m)]) if res[(b, th, m)] else None
                   for m in ("torch", "ref", "fast")}
            def f(x): return "–" if x is None else f"{x:.1f}"
            def r(x, y): return "–" if x is None or y is None else f"{x / y:.2f}"
            print(f"| {b} | {th} | {f(med['torch'])} | {f(med['ref'])} | {f(med['fast'])} | "
                  f"{r(med['ref'], med['torch'])} | {r(med['fast'], med['torch'])} | {gmacs.get(b, 0):.2f} |")
    print(f"\nrounds {a.rounds}, median of per-run medians; load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
