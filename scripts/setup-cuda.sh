#!/usr/bin/env bash
# Fetch NVIDIA's CUDA compiler and runtime from their PyPI wheels into third_party/cuda-13.4
# (idempotent), for builds with `--features cuda`; no GPU or driver is needed to build.
#   bin/nvcc, ptxas, ...   nvidia-cuda-nvcc      (candle-kernels compiles its kernels with it)
#   include/, include/crt  nvidia-cuda-runtime, nvidia-cuda-crt, nvidia-cuda-cccl (headers)
#   nvvm/                  nvidia-nvvm           (nvcc's device compiler, cicc, and libdevice)
#   lib/libcudart.so       nvidia-cuda-runtime   (linked by candle-kernels' static kernels)
#   lib/stubs/             link-time stubs of the driver and of cuBLAS, cuBLASLt, cuRAND and NVRTC
#                          (candle links cudarc against them; a GPU machine's driver and CUDA
#                          libraries provide the real ones at run time, as the toolkit's own
#                          lib/stubs/libcuda.so does for the driver)
# 13.4 is the newest CUDA that cudarc 0.19 (candle 0.11's driver bindings) knows. Then
#   source third_party/cuda-13.4/env.sh
# sets CUDA_HOME, PATH, LIBRARY_PATH and LD_LIBRARY_PATH for cargo (scripts/build-cuda.sh does).
#   bash scripts/setup-cuda.sh --runtime
# also fetches what a GPU machine needs to run the build besides its driver: cuBLAS, cuBLASLt,
# cuRAND and NVRTC of CUDA 13 (~520 MB of wheels) into lib/.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

CUDA=13.4.92
CCCL=13.3.5.0.6
dir=third_party/cuda-13.4
runtime=0
if [ "${1:-}" = --runtime ]; then runtime=1; fi
platforms=(--platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64
  --platform manylinux2010_x86_64 --platform manylinux_2_27_x86_64)

# The run-time libraries (--runtime), into an existing toolkit.
fetch_runtime() {
  if [ -f "$dir/lib/libcublasLt.so.13" ] && [ -f "$dir/lib/libnvrtc.so.13" ]; then
    echo "setup-cuda: cuBLAS, cuRAND and NVRTC already present in $dir/lib"
    return
  fi
  local w
  w=$(mktemp -d)
  echo "setup-cuda: fetching cuBLAS 13.4.0.1, cuRAND 10.4.2.51 and NVRTC $CUDA wheels"
  python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
    "${platforms[@]}" -d "$w" nvidia-cublas==13.4.0.1 nvidia-curand==10.4.2.51 \
    "nvidia-cuda-nvrtc==$CUDA"
  python3 - "$w" "$dir/lib" <<'PY'
import os, sys, zipfile, shutil
wheels, out = sys.argv[1:]
for whl in sorted(os.listdir(wheels)):
    with zipfile.ZipFile(os.path.join(wheels, whl)) as z:
        for info in z.infolist():
            name = info.filename
            if name.startswith("nvidia/cu13/lib/") and ".so" in name:
                with z.open(info) as src, open(os.path.join(out, os.path.basename(name)), "wb") as f:
                    shutil.copyfileobj(src, f)
PY
  rm -rf "$w"
  echo "setup-cuda: cuBLAS, cuRAND and NVRTC installed in $dir/lib"
}

if [ -x "$dir/bin/nvcc" ] && [ -f "$dir/env.sh" ] && [ -L "$dir/lib/libcudart.so" ] &&
  [ -f "$dir/lib/stubs/libcublasLt.so" ]; then
  echo "setup-cuda: CUDA $CUDA already present in $dir"
  if [ "$runtime" = 1 ]; then fetch_runtime; fi
  exit 0
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "setup-cuda: fetching CUDA $CUDA wheels (nvcc, runtime, crt, nvvm; cccl $CCCL)"
python3 -m pip download --quiet --no-deps --only-binary=:all: \
  --python-version 3.11 "${platforms[@]}" -d "$tmp/w" \
  "nvidia-cuda-nvcc==$CUDA" "nvidia-cuda-runtime==$CUDA" "nvidia-cuda-crt==$CUDA" \
  "nvidia-nvvm==$CUDA" "nvidia-cuda-cccl==$CCCL"
rm -rf "$dir"
mkdir -p "$dir"
# Every wheel holds one tree under nvidia/cu13/: merged, it is a CUDA toolkit's layout.
python3 - "$tmp/w" "$dir" <<'PY'
import os, sys, zipfile, shutil
wheels, out = sys.argv[1:]
prefix = "nvidia/cu13/"
for whl in sorted(os.listdir(wheels)):
    with zipfile.ZipFile(os.path.join(wheels, whl)) as z:
        for info in z.infolist():
            if not info.filename.startswith(prefix) or info.is_dir():
                continue
            dst = os.path.join(out, info.filename[len(prefix):])
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            with z.open(info) as src, open(dst, "wb") as f:
                shutil.copyfileobj(src, f)
            mode = (info.external_attr >> 16) & 0o777
            os.chmod(dst, mode or 0o644)
PY
ln -sf libcudart.so.13 "$dir/lib/libcudart.so"
ln -sfn lib "$dir/lib64"
# Link stubs: every function cudarc's bindings declare for a library, as an empty function in a
# shared object with the real library's soname (so the binary asks for the real one at run time).
cudarc=$(cargo metadata --format-version 1 --locked --features reverie/cuda 2>/dev/null |
  python3 -c "import json, sys; print(next(p['manifest_path'] for p in json.load(sys.stdin)['packages'] if p['name'] == 'cudarc'))")
mkdir -p "$dir/lib/stubs"
for spec in driver:cuda:libcuda.so.1 nvrtc:nvrtc:libnvrtc.so.13 curand:curand:libcurand.so.10 \
  cublas:cublas:libcublas.so.13 cublaslt:cublasLt:libcublasLt.so.13; do
  IFS=: read -r module name soname <<< "$spec"
  sed -n 's/^pub unsafe fn \([A-Za-z0-9_]*\)(.*/void \1(void) {}/p' \
    "$(dirname "$cudarc")/src/$module/sys/mod.rs" | sort -u > "$tmp/$name.c"
  [ -s "$tmp/$name.c" ] || { echo "setup-cuda: no functions found for lib$name" >&2; exit 1; }
  cc -shared -fPIC -Wl,-soname,"$soname" -o "$dir/lib/stubs/lib$name.so" "$tmp/$name.c"
done
abs=$(cd "$dir" && pwd)
cat > "$dir/env.sh" <<ENV
# Written by scripts/setup-cuda.sh: the toolkit for cargo builds with --features cuda.
export CUDA_HOME="$abs"
export PATH="$abs/bin:\$PATH"
export LIBRARY_PATH="$abs/lib:$abs/lib/stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export LD_LIBRARY_PATH="$abs/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
ENV
# A kernel through the whole chain (cicc, ptxas, the headers), so a broken toolkit fails here.
printf '__global__ void k(float *x) { x[threadIdx.x] *= 2.0f; }\n' > "$tmp/k.cu"
"$dir/bin/nvcc" --ptx -arch=sm_80 -o "$tmp/k.ptx" "$tmp/k.cu"
grep -q ".entry" "$tmp/k.ptx"
echo "setup-cuda: CUDA $("$dir/bin/nvcc" --version | grep -o 'release [0-9.]*') installed in $dir"
if [ "$runtime" = 1 ]; then fetch_runtime; fi
