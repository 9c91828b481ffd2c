#!/usr/bin/env bash
# One-time set-up of a fresh checkout: everything the build and tests need beyond crates.io.
# Idempotent; safe to run again.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)

# libmujoco 3.17.0, the DMC model files and the Mesa packages for headless rendering (dmc env plugin).
bash "$here/setup-mujoco.sh"
