#!/usr/bin/env bash
# Builds every crate (the `reverie` binary, libreverie_c, the plugins) with candle's CUDA backend
# where a crate has one (the runtime, the C library, the explorers that train networks), into
# target/cuda/. A GPU is not needed to build, only to run.
#   bash scripts/build-cuda.sh           release build: target/cuda/release/{reverie,lib*.so}
#   bash scripts/build-cuda.sh --check   CI's compile check (profile cuda-check, nothing optimised)
# CUDA_COMPUTE_CAP (default 90: H100/H200) is the GPU architecture candle's kernels compile for.
# Run with LD_LIBRARY_PATH=third_party/cuda-13.4/lib (libcudart); the plugins lie beside the binary.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
profile=release
if [ "${1:-}" = --check ]; then profile=cuda-check; fi
bash scripts/setup-cuda.sh
# shellcheck source=/dev/null
source third_party/cuda-13.4/env.sh
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
features=reverie/cuda,reverie-capi/cuda
for e in lbs icm rnd p2e diayn aps; do features="$features,reverie-explorer-$e/cuda"; done
cargo build --profile "$profile" --target-dir target/cuda --workspace --exclude reverie-python \
  --lib --bins --features "$features"
echo "build-cuda: built target/cuda/$profile/ (reverie, libreverie_c, plugins) for sm_$CUDA_COMPUTE_CAP"
