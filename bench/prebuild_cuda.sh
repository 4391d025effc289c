#!/usr/bin/env bash
# Build the CUDA extension HERE (no GPU needed) for the GPU machine, so that a device call can
# skip its 2-minute build: bench/device_run.sh uses .prebuilt/<variant>/ (NBF_PREBUILT here) when the hash of the
# sources it was built from matches the checkout there, and builds as before otherwise (or when
# the prebuilt module fails to load). Not for users: it targets that machine's Python 3.12 +
# torch 2.11.0+cu130, which PyPI's torch 2.11.0 wheel is (same version and CUDA, seen 2026-12-13).
#
# Usage (repo root): bash bench/prebuild_cuda.sh [plain|rolled|exact|regs|both]   -> .prebuilt/<variant>/
# (rolled: compact compositing loops; exact: CUDA erff / expf in the compositing; regs: the
# compositing's slot state in registers only, forward and backward; both: plain + rolled)
# Needs: CPython 3.12 (PY312=...), nvcc (CUDA_HOME, default /usr/local/cuda), the package index
# (torch 2.11.0 with its CUDA libraries, ~3 GB) and ~5 GB for the venv in $VENV.
# 2 cores: about 2.5 minutes a variant. Add .prebuilt to the device call's carry list.
set -eu -o pipefail
what=${1:-plain}
root=$(cd "$(dirname "$0")/.." && pwd)
VENV=${VENV:-/tmp/nbf_v312}
# (pyenv's python3.12 shim fails unless 3.12 is selected, so its own install comes first)
PY312=${PY312:-$(ls "$HOME"/.pyenv/versions/3.12*/bin/python3.12 2> /dev/null | head -1 || true)}
PY312=${PY312:-$(command -v python3.12)}
export CUDA_HOME=${CUDA_HOME:-/usr/local/cuda}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY312" -m venv "$VENV"
  "$VENV/bin/pip" install -q torch==2.11.0 ninja numpy setuptools cmeel-eigen  # setup.py finds Eigen there
fi
"$VENV/bin/python" -c "import torch; assert torch.__version__ == '2.11.0+cu130', torch.__version__"
out=${NBF_PREBUILT:-$root/.prebuilt}  # the device call sends the session's checkout: put it there
exclude=$(cd "$root" && git rev-parse --path-format=absolute --git-common-dir)/info/exclude
grep -qx '/.prebuilt/' "$exclude" 2>/dev/null || echo /.prebuilt/ >> "$exclude"
# shellcheck source=bench/source_hash.sh
. "$root/bench/source_hash.sh"
build() {  # $1: variant, $2: extra nvcc flags
  local scratch=/tmp/nbf_prebuild_$1
  rm -rf "$scratch" && mkdir -p "$scratch"
  (cd "$root" && tar cf - setup.py pyproject.toml README.md csrc nbf_ext python) | tar xf - -C "$scratch"
  rm -f "$scratch"/nbf_ext/*.so
  local t0=$SECONDS
  (cd "$scratch" && NVCC_APPEND_FLAGS="$2" NBF_BUILD_CUDA=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=${MAX_JOBS:-2} \
    "$VENV/bin/python" setup.py build_ext --inplace > build.log 2>&1) || { tail -30 "$scratch/build.log"; exit 1; }
  mkdir -p "$out/$1"
  rm -f "$out/$1"/*.so
  cp "$scratch"/nbf_ext/_C*.so "$out/$1/"
  (cd "$scratch" && nbf_source_hash) > "$out/$1/sources.sha256"
  echo "$1: $((SECONDS - t0)) s, $(du -h "$out/$1"/_C*.so | cut -f1), sources $(cut -c1-12 "$out/$1/sources.sha256")"
}
case $what in
  plain) build plain "" ;;
  rolled) build rolled "-DNBF_CUDA_ROLLED=1" ;;
  exact) build exact "-DNBF_CUDA_EXACT_ERF=1" ;;
  regs) build regs "-DNBF_CUDA_SLOT_REGS=1" ;;
  both) build plain "" && build rolled "-DNBF_CUDA_ROLLED=1" ;;
  *) echo "usage: $0 [plain|rolled|exact|regs|both]" >&2; exit 2 ;;
esac
