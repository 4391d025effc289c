#!/usr/bin/env bash
# Everything a GPU call carries, made here (no GPU needed), in one go: .whl (trimesh, which the
# GPU image lacks), .whl_peers (gsplat 1.5.3 for the peers bench; the image has its needs),
# .prebuilt/new (this checkout's CUDA module) and, with `main`, .prebuilt/main (the module
# before the cleanup, db7ab4f, for experiments/ab_modules.py), the modules stripped of debug info.
# Then it checks that the working tree and the carried folders fit a call's 64 MiB.
#
#   bash experiments/device_prep.sh [main]     # about 2 minutes a module on 2 cores, plus torch's
#                                        # 2.11 download into /tmp/v312 the first time
set -eu -o pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
PY312=${PY312:-$(ls "$HOME"/.pyenv/versions/3.12*/bin/python3.12 2> /dev/null | head -1 || true)}
PY312=${PY312:-$(command -v python3.12)}
exclude=$(git rev-parse --path-format=absolute --git-common-dir)/info/exclude
for d in /.whl/ /.whl_peers/ /.prebuilt/; do grep -qx "$d" "$exclude" || echo "$d" >> "$exclude"; done
get() {  # folder, then pip requirements
  local dir=$1; shift
  "$PY312" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 -d "$dir" "$@"
}
get .whl trimesh
get .whl_peers gsplat==1.5.3
PY312=$PY312 bash experiments/prebuild_cuda.sh new
[ "${1:-}" = main ] && PY312=$PY312 bash experiments/prebuild_cuda.sh main db7ab4f
for f in .prebuilt/*/_C*.so; do strip --strip-debug "$f"; done
tree=$(git ls-files -z --cached --others --exclude-standard | xargs -0 du -cb 2> /dev/null | tail -1 | cut -f1)
carried=$(du -cb .whl .whl_peers .prebuilt | tail -1 | cut -f1)
echo "tree $((tree >> 20)) MiB + carried $((carried >> 20)) MiB (a call takes 64 MiB)"
[ $((tree + carried)) -lt $((64 << 20)) ] || { echo "too big for one call: carry less"; exit 1; }
