#!/usr/bin/env python3
"""Interleaved side-by-side timing of reverie's kernels against PyTorch.

For each round, thread count and workload it runs, one after another: the PyTorch reference
(`torch_reference.py`, the eager-PyTorch twin of workloads W1-W4 defined in BENCHMARKS.md; it is not
part of this repository and is looked for at ../shared/bench/ beside the checkout, or at
$TORCH_REFERENCE), the candle reference ops
(`kernels --mode ref`) and reverie's kernels (`kernels --mode fast`), then prints the median of the
per-run medians as a Markdown table (torch ms, candle ms, reverie ms, ratios) plus every raw
JSON line to stderr. reverie runs each workload on a worker of rayon's pool, as training does; the
mode `main` runs it on the main thread instead (`--in-pool 0`). candle's own pool gets no workers
(`CANDLE_NUM_THREADS=1`), as every CLI command sets it.

    python3 scripts/bench_kernels.py --rounds 3 --ref-rounds 1 --threads 1,2 --only w1,w2,w3,w4,wm

Needs a release build of the bench (`cargo bench -p reverie-nn --bench kernels --no-run`) and a
Python with torch (default `.venv-bench/bin/python`, or $TORCH_PYTHON).
"""
import argparse, json, os, statistics, subprocess, sys
from collections import defaultdict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TORCH_PY = os.environ.get("TORCH_PYTHON", os.path.join(ROOT, ".venv-bench/bin/python"))
TORCH_REF = os.environ.get("TORCH_REFERENCE", os.path.join(ROOT, "../shared/bench/torch_reference.py"))

# The allocator setting of `reverie_nn::kernels::tune_allocator`, for binaries that do not call it.
TUNABLES = ("glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647:glibc.malloc.top_pad=268435456"
            ":glibc.malloc.arena_max=1")
WM_ARGS = ["--batch", "8", "--seq", "50", "--reps", "2", "--warmup", "1"]

# workload -> (torch args, candle args); shapes identical on both sides. "wm" is the full
# world-model update of `cargo bench -p reverie --bench update` beside its PyTorch twin
# (scripts/torch_fixtures.py bench wm), switched between paths with REVERIE_KERNELS.
WORKLOADS = {
    "wm": (["scripts/torch_fixtures.py", "bench", "wm"] + WM_ARGS, ["wm"] + WM_ARGS),
    "w1": (["w1", "--batch", "160", "--reps", "3", "--warmup", "1", "--skip_fwdbwd", "1"],
           ["w1", "--batch", "160", "--reps", "3", "--warmup", "1"]),
    "w2": (["w2", "--reps", "10", "--warmup", "2"], ["w2", "--reps", "10", "--warmup", "2"]),
    "w3": (["w3", "--reps", "3", "--warmup", "1"], ["w3", "--reps", "3", "--warmup", "1"]),
    "w4": (["w4", "--reps", "5", "--warmup", "1"], ["w4", "--reps", "5", "--warmup", "1"]),
    # The larger shapes: W1 at batch 800 (16 x 50 frames, as the candle survey ran it), Dyna-MPC at the
    # reference implementation's 537 candidates (512 samples + 25 actor sequences, reference notes §10).
    "w1b800": (["w1", "--batch", "800", "--reps", "3", "--warmup", "1", "--skip_fwdbwd", "1"],
               ["w1", "--batch", "800", "--reps", "3", "--warmup", "1"]),
    "w4c537": (["w4", "--cands", "537", "--reps", "5", "--warmup", "1"],
               ["w4", "--cands", "537", "--reps", "5", "--warmup", "1"]),
}


def bench_exe(pkg, name):
    out = subprocess.run(["cargo", "bench", "-p", pkg, "--bench", name, "--no-run",
                          "--message-format", "json"], cwd=ROOT, capture_output=True, text=True, check=True)
    for line in out.stdout.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == name:
            return m["executable"]
    sys.exit(f"bench executable {name} not found")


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
    ap.add_argument("--ref-rounds", type=int, default=99, help="run the slow candle reference only in the first N rounds")
    a = ap.parse_args()
    exe = bench_exe("reverie-nn", "kernels")
    wm_exe = bench_exe("reverie", "update") if "wm" in a.only.split(",") else None
    res = defaultdict(list)  # (bench, threads, fw) -> [median per run]
    gmacs = {}
    for rnd in range(a.rounds):
        for th in a.threads.split(","):
            for w in a.only.split(","):
                targs, cargs = WORKLOADS[w]
                env = dict(os.environ, RAYON_NUM_THREADS=th, CANDLE_NUM_THREADS="1",
                           OMP_NUM_THREADS=th, MKL_NUM_THREADS=th)
                for mode in a.modes.split(","):
                    if mode == "ref" and rnd >= a.ref_rounds:
                        continue
                    if mode == "torch":
                        script = [os.path.join(ROOT, targs[0])] + targs[1:] if w == "wm" else [TORCH_REF] + targs
                        rows = run([TORCH_PY] + script + ["--threads", th], env)
                    elif w == "wm":
                        e = dict(env, REVERIE_KERNELS="0" if mode == "ref" else "1")
                        if mode != "ref":
                            e["GLIBC_TUNABLES"] = TUNABLES
                        rows = run([wm_exe] + cargs + (["--in-pool", "0"] if mode == "main" else []), e)
                    elif mode == "main":
                        rows = run([exe] + cargs + ["--mode", "fast", "--in-pool", "0"], env)
                    else:
                        rows = run([exe] + cargs + ["--mode", mode], env)
                    for r in rows:
                        res[(r["bench"], th, mode)].append(r["median_ms"])
                        if "gmacs" in r:
                            gmacs[r["bench"]] = r["gmacs"]
        sys.stderr.write(f"round {rnd + 1} done; load {os.getloadavg()}\n")
    benches = sorted({b for (b, _, _) in res})
    print("| workload | threads | torch ms | candle ms | reverie main-thread ms | reverie ms | candle/torch | reverie/torch | GMACs |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b in benches:
        for th in a.threads.split(","):
            med = {m: statistics.median(res[(b, th, m)]) if res[(b, th, m)] else None
                   for m in ("torch", "ref", "main", "fast")}
            if b.endswith("_infer"):  # the no-autograd planner, against torch's planning loop
                base = res[(b[: -len("_infer")], th, "torch")]
                med["torch"] = statistics.median(base) if base else None
            def f(x): return "–" if x is None else f"{x:.1f}"
            def r(x, y): return "–" if x is None or y is None else f"{x / y:.2f}"
            print(f"| {b} | {th} | {f(med['torch'])} | {f(med['ref'])} | {f(med['main'])} | {f(med['fast'])} | "
                  f"{r(med['ref'], med['torch'])} | {r(med['fast'], med['torch'])} | {gmacs.get(b, 0):.2f} |")
    print(f"\nrounds {a.rounds}, median of per-run medians; load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
