#!/usr/bin/env bash
# Fetch what the dmc env plugin needs, into ignored folders of this repository (idempotent):
#   third_party/mujoco-3.17.0/{lib,include}  libmujoco 3.17.0 from PyPI's mujoco==3.17.0 wheel (sha256 checked)
#   assets/dmc/{suite,third_party/kinova}     DeepMind Control Suite model files from dm-control==1.0.50
#   Debian Mesa packages for headless EGL rendering (libegl1, libgl1-mesa-dri)
#   assets/dmc/jaco/                          URLB's Jaco reach scene as one static MJCF + meshes,
#                                             exported by scripts/export_jaco.py with dm_control
#                                             1.0.50 in .venv-dmc (mujoco==3.17.0, dm-control==1.0.50)
# Set REVERIE_SKIP_APT=1 to skip the Debian step (e.g. a machine without root).
# The wheels are read with Python's zipfile, so only python3 + pip are needed.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

MJ_VERSION=3.17.0
MJ_SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
DMC_VERSION=1.0.50
lib_dir=third_party/mujoco-$MJ_VERSION/lib
inc_dir=third_party/mujoco-$MJ_VERSION/include
lib=$lib_dir/libmujoco.so.$MJ_VERSION

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

sha_of() { sha256sum "$1" | cut -d' ' -f1; }

# --- 1. libmujoco -------------------------------------------------------------------------------
if [ -f "$lib" ] && [ "$(sha_of "$lib")" = "$MJ_SHA256" ] && [ -L "$lib_dir/libmujoco.so" ]; then
  echo "setup-mujoco: libmujoco $MJ_VERSION already present"
else
  echo "setup-mujoco: fetching mujoco==$MJ_VERSION wheel"
  python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --python-version 3.11 --platform manylinux_2_28_x86_64 "mujoco==$MJ_VERSION" -d "$tmp/mj"
  whl=$(ls "$tmp"/mj/mujoco-"$MJ_VERSION"-*.whl)
  rm -rf "third_party/mujoco-$MJ_VERSION"
  mkdir -p "$lib_dir" "$inc_dir"
  python3 - "$whl" "$lib" "$inc_dir" "$MJ_VERSION" <<'PY'
import sys, zipfile, os, shutil
whl, lib, inc, ver = sys.argv[1:]
with zipfile.ZipFile(whl) as z:
    with z.open(f"mujoco/libmujoco.so.{ver}") as src, open(lib, "wb") as dst:
        shutil.copyfileobj(src, dst)
    for name in z.namelist():
        if name.startswith("mujoco/include/") and not name.endswith("/"):
            out = os.path.join(inc, name[len("mujoco/include/"):])
            os.makedirs(os.path.dirname(out), exist_ok=True)
            with z.open(name) as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
os.chmod(lib, 0o755)
PY
  ln -sf "libmujoco.so.$MJ_VERSION" "$lib_dir/libmujoco.so"
  got=$(sha_of "$lib")
  if [ "$got" != "$MJ_SHA256" ]; then
    echo "setup-mujoco: sha256 mismatch for $lib: got $got, want $MJ_SHA256" >&2
    rm -f "$lib"
    exit 1
  fi
  echo "setup-mujoco: libmujoco $MJ_VERSION installed in $lib_dir"
fi

# --- 2. DMC model files -------------------------------------------------------------------------
if [ -f assets/dmc/suite/walker.xml ] && [ -f assets/dmc/suite/quadruped.xml ] \
  && [ -f assets/dmc/suite/common/visual.xml ] && [ -f assets/dmc/third_party/kinova/jaco_arm.xml ]; then
  echo "setup-mujoco: DMC assets already present"
else
  echo "setup-mujoco: fetching dm-control==$DMC_VERSION wheel"
  python3 -m pip download --quiet --no-deps --only-binary=:all: "dm-control==$DMC_VERSION" -d "$tmp/dmc"
  whl=$(ls "$tmp"/dmc/dm_control-"$DMC_VERSION"-*.whl)
  rm -rf assets/dmc
  mkdir -p assets/dmc
  python3 - "$whl" assets/dmc <<'PY'
import sys, zipfile, os, shutil
whl, out = sys.argv[1:]
domains = ["walker", "quadruped", "cheetah", "point_mass", "reacher", "cartpole", "hopper",
           "finger", "acrobot", "pendulum", "ball_in_cup"]
wanted = {f"dm_control/suite/{d}.xml" for d in domains}
def keep(n):
    if n in wanted:
        return True
    if n.startswith("dm_control/suite/common/") and n.endswith(".xml"):
        return True
    return n.startswith("dm_control/third_party/kinova/") and not n.endswith("/")
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        if keep(name):
            dst = os.path.join(out, name[len("dm_control/"):])
        elif name.endswith(".dist-info/licenses/LICENSE"):
            dst = os.path.join(out, "LICENSE.dm_control")
        else:
            continue
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        with z.open(name) as src, open(dst, "wb") as f:
            shutil.copyfileobj(src, f)
for need in ["suite/walker.xml", "suite/quadruped.xml", "suite/common/visual.xml", "LICENSE.dm_control"]:
    if not os.path.isfile(os.path.join(out, need)):
        sys.exit(f"setup-mujoco: {need} missing from {whl}")
PY
  echo "setup-mujoco: DMC assets installed in assets/dmc"
fi

# --- 3. Debian packages for headless rendering ---------------------------------------------------
pkgs="libegl1 libgl1-mesa-dri"
if [ "${REVERIE_SKIP_APT:-0}" = 1 ]; then
  echo "setup-mujoco: REVERIE_SKIP_APT=1, not installing $pkgs"
elif dpkg-query -W -f='${Status}\n' $pkgs 2>/dev/null | grep -qv 'install ok installed' \
  || [ "$(dpkg-query -W -f='${Status}\n' $pkgs 2>/dev/null | wc -l)" -ne 2 ]; then
  echo "setup-mujoco: installing $pkgs"
  if [ "$(id -u)" = 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends $pkgs
else
  echo "setup-mujoco: $pkgs already installed"
fi

# --- 4. The Jaco scene (after the Mesa packages: dm_control loads its GL backend) ----------------
# dm_control composes it in Python (arena + arm + hand + brick, names prefixed per entity), so it
# is built once with dm_control itself and exported; the plugin loads the XML (docs/task-notes.md §5.8).
venv=.venv-dmc
if [ -f assets/dmc/jaco/jaco_reach.xml ]; then
  echo "setup-mujoco: Jaco scene already present"
else
  if ! "$venv/bin/python" -c "import dm_control, mujoco" 2>/dev/null; then
    echo "setup-mujoco: creating $venv with mujoco==$MJ_VERSION dm-control==$DMC_VERSION"
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
      "mujoco==$MJ_VERSION" "dm-control==$DMC_VERSION" pillow
  fi
  rm -rf assets/dmc/jaco.tmp
  MUJOCO_GL=${MUJOCO_GL:-egl} "$venv/bin/python" scripts/export_jaco.py assets/dmc/jaco.tmp
  mv assets/dmc/jaco.tmp assets/dmc/jaco
fi
