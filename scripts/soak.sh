#!/usr/bin/env bash
# Soak test: the `tiny` preset on the point mass trained twice with the same
# seed — once uninterrupted (run A, its RSS sampled every 5 s for the leak slope) and once
# SIGKILLed at random moments and resumed each time (run B; a fresh start in the same folder
# when no checkpoint was written yet) — then: B's final weights and metric records must equal
# A's bit for bit, and both folders' sizes stay bounded. The short form runs in CI
# (runtime/tests/train_resume.rs, sigkills_at_random_moments_resume_exactly).
#   bash scripts/soak.sh [FRAMES] [KILLS] [OUT]   (default 60000 frames, 12 kills, runs/soak)
# Env: KILL_MIN_S / KILL_MAX_S, the uniform range of the time from a (re)start to its kill
# (default 20 / 240); SOAK_SEED (default 7) seeds both the training and the kill times.
# Needs a release build (cargo build --release -p reverie -p reverie-env-pointmass).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
frames=${1:-60000}
kills=${2:-12}
out=${3:-runs/soak}
seed=${SOAK_SEED:-7}
kmin=${KILL_MIN_S:-20}
kmax=${KILL_MAX_S:-240}
exe=target/release/reverie
rm -rf "$out"
mkdir -p "$out"
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
args=(train --preset tiny --env pointmass --quiet --frames "$frames" --seed "$seed"
  --set train.checkpoint_every_frames=2000 --set train.eval_every_frames=10000)
now() { date +%s.%N; }
t0=$(now)
# sample RUN PID FILE: time (s since start), RSS (kB) and the run folder's size (kB) every 5 s.
sample() {
  while kill -0 "$2" 2>/dev/null; do
    rss=$(awk '/^VmRSS/ {print $2}' "/proc/$2/status" 2>/dev/null || echo 0)
    echo "$(awk "BEGIN{print $(now) - $t0}"),$2,${rss:-0},$(du -sk "$1" 2>/dev/null | cut -f1)" >> "$3"
    sleep 5
  done
}
echo "t_s,pid,rss_kb,run_kb" > "$out/a.csv"
echo "t_s,pid,rss_kb,run_kb" > "$out/b.csv"
# Run A in the background, uninterrupted.
"$exe" "${args[@]}" --run "$out/a" 2> "$out/a.log" &
pa=$!
sample "$out/a" "$pa" "$out/a.csv" &
# Run B in the foreground: kill, resume, until KILLS kills have landed, then to the end.
RANDOM=$seed
tb=$(now)
done_kills=0
before_first=0
while :; do
  extra=()
  [ -f "$out/b/ckpt/LATEST" ] && extra=(--resume)
  "$exe" "${args[@]}" --run "$out/b" "${extra[@]}" 2>> "$out/b.log" &
  pb=$!
  sample "$out/b" "$pb" "$out/b.csv" &
  if [ "$done_kills" -ge "$kills" ]; then
    wait "$pb"
    break
  fi
  delay=$(( kmin + RANDOM % (kmax - kmin + 1) ))
  end=$(( $(date +%s) + delay ))
  while kill -0 "$pb" 2>/dev/null && [ "$(date +%s)" -lt "$end" ]; do sleep 0.2; done
  if ! kill -0 "$pb" 2>/dev/null; then
    wait "$pb"   # finished (or failed) before its kill: set -e stops on a failure
    break
  fi
  kill -9 "$pb"
  wait "$pb" 2>/dev/null || true
  done_kills=$((done_kills + 1))
  [ -f "$out/b/ckpt/LATEST" ] || before_first=$((before_first + 1))
  echo "kill $done_kills after ${delay}s at checkpoint $(cat "$out/b/ckpt/LATEST" 2>/dev/null || echo none)" | tee -a "$out/kills.txt"
done
wall_b=$(awk "BEGIN{print $(now) - $tb}")
wait "$pa"
sleep 6   # the samplers notice their process is gone
python3 - "$out" "$done_kills" "$before_first" "$wall_b" <<'PY'
import csv, hashlib, json, os, struct, sys
out, kills, before_first, wall_b = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
def latest(run):
    d = os.path.join(out, run, "ckpt")
    return os.path.join(d, open(os.path.join(d, "LATEST")).read().strip())
def agent(path):
    # Tensors (header and data) and metadata as parsed: the metadata's key order in the header
    # follows a hash map's and differs between processes.
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    meta = header.pop("__metadata__", {})
    return header, meta, hashlib.sha256(b[8 + n:]).hexdigest()
def records(run):
    rows = []
    for line in open(os.path.join(out, run, "metrics.jsonl")):
        r = json.loads(line); r.pop("wall_s", None); rows.append(r)
    return rows
def rows(name):
    with open(os.path.join(out, name)) as f:
        return [(float(r["t_s"]), int(r["pid"]), int(r["rss_kb"]), int(r["run_kb"] or 0)) for r in csv.DictReader(f)]
a, b = rows("a.csv"), rows("b.csv")
wall_a = a[-1][0] - a[0][0]  # A's last RSS sample: its end, within the 5 s sampling interval
# RSS slope of the uninterrupted run after its first tenth (start-up, replay filling), least squares.
span = a[-1][0] - a[0][0]
pts = [(t, r / 1024) for t, _, r, _ in a if t - a[0][0] > 0.1 * span and r > 0]
n = len(pts); mt = sum(t for t, _ in pts) / n; mr = sum(r for _, r in pts) / n
slope = sum((t - mt) * (r - mr) for t, r in pts) / sum((t - mt) ** 2 for t, _ in pts)
same_agent = agent(os.path.join(latest("a"), "agent.safetensors")) == agent(os.path.join(latest("b"), "agent.safetensors"))
same_records = records("a") == records("b")
summary = {
    "kills": kills, "kills_before_first_checkpoint": before_first,
    "wall_s_uninterrupted_within_5s": round(wall_a, 1), "wall_s_killed": round(wall_b, 1),
    "final_checkpoint": os.path.basename(latest("a")),
    "agent_bit_identical": same_agent, "metric_records_equal": same_records,
    "rss_mb_a_first_max_last": [round(pts[0][1], 1), round(max(r for _, r in pts), 1), round(pts[-1][1], 1)],
    "rss_slope_mb_per_hour": round(slope * 3600, 2),
    "rss_mb_b_max": round(max(r for _, _, r, _ in b) / 1024, 1),
    "run_mb_a_max_final": [round(max(s for *_, s in a) / 1024, 1), round(a[-1][3] / 1024, 1)],
    "run_mb_b_max_final": [round(max(s for *_, s in b) / 1024, 1), round(b[-1][3] / 1024, 1)],
}
print(json.dumps(summary))
json.dump(summary, open(os.path.join(out, "summary.json"), "w"), indent=1)
sys.exit(0 if same_agent and same_records else 1)
PY
