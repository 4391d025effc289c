#!/usr/bin/env bash
# Build the CUDA extension HERE (no GPU needed) for the GPU machine (Python 3.12, PyPI's torch
# 2.11.0+cu130, sm_90), so that a device call need not build: carry .prebuilt with it.
#
# Usage (repo root): bash experiments/prebuild_cuda.sh [NAME [COMMIT]]   -> .prebuilt/NAME/_C*.so
#   NAME    output folder under .prebuilt (default: new)
#   COMMIT  build that commit's sources (git archive) instead of the working tree, e.g. the
#           baseline of an A/B: bash experiments/prebuild_cuda.sh main db7ab4f
# Needs CPython 3.12 (PY312=...), nvcc (CUDA_HOME, default /usr/local/cuda), the package index
# once (torch 2.11.0 with its CUDA libraries, ~3 GB, into $VENV). About 3 minutes on 2 cores.
# .prebuilt/NAME/sources.sha256 records the sources' hash (experiments/source_hash.sh).
set -eu -o pipefail
name=${1:-new}
commit=${2:-}
root=$(cd "$(dirname "$0")/.." && pwd)
VENV=${VENV:-/tmp/v312}
PY312=${PY312:-$(ls "$HOME"/.pyenv/versions/3.12*/bin/python3.12 2> /dev/null | head -1 || true)}
PY312=${PY312:-$(command -v python3.12)}
export CUDA_HOME=${CUDA_HOME:-/usr/local/cuda}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY312" -m venv "$VENV"
  "$VENV/bin/pip" install -q torch==2.11.0 ninja numpy setuptools cmeel-eigen
fi
"$VENV/bin/python" -c "import torch; assert torch.__version__ == '2.11.0+cu130', torch.__version__"
out=$root/.prebuilt/$name
exclude=$(cd "$root" && git rev-parse --path-format=absolute --git-common-dir)/info/exclude
grep -qx '/.prebuilt/' "$exclude" 2> /dev/null || echo /.prebuilt/ >> "$exclude"
scratch=/tmp/nbf_prebuild_$name
rm -rf "$scratch" && mkdir -p "$scratch"
files="setup.py pyproject.toml README.md CMakeLists.txt csrc nbf_ext python"
if [ -n "$commit" ]; then
  (cd "$root" && git archive "$commit" $files) | tar xf - -C "$scratch"
else
  (cd "$root" && tar cf - $files) | tar xf - -C "$scratch"
fi
rm -f "$scratch"/nbf_ext/*.so
t0=$SECONDS
(cd "$scratch" && NBF_BUILD_CUDA=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=${MAX_JOBS:-2} \
  "$VENV/bin/python" setup.py build_ext --inplace > build.log 2>&1) || { tail -30 "$scratch/build.log"; exit 1; }
mkdir -p "$out"
rm -f "$out"/*.so
cp "$scratch"/nbf_ext/_C*.so "$out/"
# shellcheck source=experiments/source_hash.sh
(cd "$scratch" && . "$root/experiments/source_hash.sh" && nbf_source_hash) > "$out/sources.sha256"
echo "${commit:-working tree}" > "$out/built_from.txt"
echo "$name: $((SECONDS - t0)) s, $(du -h "$out"/_C*.so | cut -f1), sources $(cut -c1-12 "$out/sources.sha256")"
