#!/usr/bin/env bash
# One-time set-up of a fresh checkout: everything the build and tests need beyond crates.io.
# Idempotent; safe to run again.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)

# libmujoco 3.17.0, the DMC model files and the Mesa packages for headless rendering (dmc env plugin).
bash "$here/setup-mujoco.sh"

# Slurm and munge for the protocol runner's one-node cluster test (runtime/tests/protocol_slurm.rs).
bash "$here/setup-slurm.sh"

# A TrueType font for the text in plots and image strips (reverie plot; REVERIE_FONT overrides).
if [ "${REVERIE_SKIP_APT:-0}" != 1 ] && [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ]; then
  echo "setup: installing fonts-dejavu-core"
  if [ "$(id -u)" = 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends fonts-dejavu-core
fi

# The Python module's example and tests (tests/python.rs): numpy and pytest in .venv-py.
venv="$here/../.venv-py"
if ! "$venv/bin/python" -c "import numpy, pytest" 2>/dev/null; then
  echo "setup: creating .venv-py with numpy and pytest"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "numpy>=1.21" pytest
fi
