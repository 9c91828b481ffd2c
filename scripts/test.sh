#!/usr/bin/env bash
# The test command (README, .ci/run): set-up, formatting, lints, a build of every crate and
# plugin, then every test. Run from anywhere; takes about 10-20 minutes from a cold target/.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

bash scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
# Plugin libraries (cdylibs) must exist before the integration tests load them. Building the test
# targets in the same command unifies dev-dependency features once, so `cargo test` rebuilds nothing.
cargo build --workspace --lib --bins --tests
cargo test --workspace
# The candle reference path behind the fused kernels stays checked against the PyTorch fixtures
# (the tests of reference_fixtures.rs, by name: `-p`/`--test` would resolve other features and
# rebuild candle).
REVERIE_KERNELS=0 cargo test --workspace -- matches_torch
