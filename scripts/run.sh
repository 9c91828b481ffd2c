#!/usr/bin/env bash
# The main job on the default preset (README): set-up, a release build of every crate and plugin,
# the plugin listing, a short run of the fast test env, then Dreamer trained end to end on the
# `tiny` preset (point mass, state observations; about 10 minutes on 2 vCPUs) and its learning
# curves as a PNG, then that checkpoint and the shipped walker checkpoint served through the step
# API with each planner (return and step latency). A second invocation continues the same run
# (--resume).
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
# The shipped pixel checkpoint (checkpoints/README.md) on walker_stand: a whole episode with the
# actor, then the first 100 steps with each planner under an anytime budget (a full Dyna-MPC step
# takes ~1.3 s and an MPPI step ~9 s at these shapes on one thread).
shipped=checkpoints/walker_stand-lbs-cpu
"$reverie" agent run "$shipped" --planner actor --episodes 1
"$reverie" agent run "$shipped" --planner dyna_mpc --episodes 1 --max-steps 100 --budget-ms 250
"$reverie" agent run "$shipped" --planner mppi --episodes 1 --max-steps 100 --budget-ms 1000
