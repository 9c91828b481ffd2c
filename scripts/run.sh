#!/usr/bin/env bash
# The main job on the default preset (README): set-up, a release build of every crate and plugin,
# the plugin listing, a short run of the fast test env, then Dreamer trained end to end on the
# `tiny` preset (point mass, state observations; about 10 minutes on 2 vCPUs) and its learning
# curves as a PNG, then that checkpoint served through the step API with each planner (return and
# step latency). A second invocation continues the same run (--resume).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

bash scripts/setup.sh
cargo build --release --workspace
reverie=target/release/reverie
"$reverie" plugins list
"$reverie" env run org.reverie.env.pointmass --episodes 2

run=runs/main-tiny
if [ -f "$run/ckpt/LATEST" ]; then resume=--resume; else resume=; fi
"$reverie" train --preset tiny --env pointmass --run "$run" $resume
"$reverie" plot "$run" -o "$run/curves.png"
echo "learning curves: $run/curves.png"
# The trained checkpoint served through the step API, as a host application runs it.
"$reverie" agent run "$run" --planner actor,dyna_mpc,mppi --episodes 1
