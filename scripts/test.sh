#!/usr/bin/env bash
# The test command (README, .ci/run): set-up, formatting, lints, a build of every crate and
# plugin, then every test. Run from anywhere; a fresh clone took 55 minutes on a loaded 2-vCPU machine.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
# A one-off build gains nothing from incremental caches (they were GBs of CI's disk).
export CARGO_INCREMENTAL=${CARGO_INCREMENTAL:-0}

bash scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
# Plugin libraries (cdylibs) must exist before the integration tests load them. Building the test
# targets in the same command unifies dev-dependency features once, so `cargo test` rebuilds nothing.
out=${CARGO_TARGET_DIR:-target}
cargo build --workspace --lib --bins --tests --message-format=json-render-diagnostics > "$out/build.jsonl"
# The pixel smoke test trains for ~20 minutes: it runs on one thread beside the other tests
# instead of after them (its own binary, so it shares no thread pool with them).
pixels=$(grep -o '"executable":"[^"]*/train_smoke_pixels-[^"]*"' "$out/build.jsonl" | tail -1 | cut -d'"' -f4)
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 "$pixels" > "$out/pixel-smoke.log" 2>&1 &
smoke=$!
cargo test --workspace -- --skip tiny_pixels_preset_learns_pointmass_from_pixels
# The candle reference path behind the fused kernels stays checked against the PyTorch fixtures
# (the tests of reference_fixtures.rs, by name: `-p`/`--test` would resolve other features and
# rebuild candle).
REVERIE_KERNELS=0 cargo test --workspace -- matches_torch
# The CUDA build compiles (there is no GPU here): the toolkit from PyPI, then every crate with the
# `cuda` features into target/cuda, unoptimised. nvcc compiles candle's kernels one file at a time,
# so this runs on one core beside the pixel smoke test.
bash scripts/build-cuda.sh --check
status=0
wait "$smoke" || status=$?
cat "$out/pixel-smoke.log"
exit "$status"
