#!/usr/bin/env bash
# The main job on the default preset (README): set-up, a release build of every crate and plugin,
# the plugin listing, and a short run of the fast test env.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

bash scripts/setup.sh
cargo build --release --workspace
reverie=target/release/reverie
"$reverie" plugins list
"$reverie" env run org.reverie.env.pointmass --episodes 2
