#!/usr/bin/env bash
# What a GPU call needs for `nbf eval --keypoints mediapipe` (the GPU image has no mediapipe
# and no network), made here: mediapipe 0.10.14 and the parts of its requirements the pose
# task imports (absl-py, attrs, flatbuffers, protobuf 4), cp312, unpacked, the models of the
# other solutions removed (only pose_detection and pose_landmark stay), and a two-line
# stand-in for matplotlib (mediapipe imports matplotlib.pyplot for its drawing helpers only;
# device_eval_kp.sh drops it when the image has matplotlib). jax, sounddevice and
# opencv-contrib are not needed (the image's cv2 serves). One file: .whl_real/site_real.tgz
# (about 19 MB). Then it checks that the working tree and it fit a call's 64 MiB.
#
#   bash experiments/real/device_prep_real.sh     # then experiments/real/device_eval_kp.sh
set -eu -o pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
exclude=$(git rev-parse --path-format=absolute --git-common-dir)/info/exclude
grep -qx "/.whl_real/" "$exclude" || echo "/.whl_real/" >> "$exclude"
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 -d "$tmp/whl" \
  mediapipe==0.10.14 absl-py attrs flatbuffers "protobuf>=4.25,<5"
mkdir -p "$tmp/site/matplotlib"
for w in "$tmp"/whl/*.whl; do (cd "$tmp/site" && python3 -m zipfile -e "$w" .); done
for d in "$tmp"/site/mediapipe/modules/*; do
  case $d in *pose_detection|*pose_landmark) ;; *) rm -rf "$d" ;; esac
done
printf '"""Stand-in: mediapipe imports matplotlib.pyplot for its drawing helpers only."""\n' \
  | tee "$tmp/site/matplotlib/__init__.py" > "$tmp/site/matplotlib/pyplot.py"
rm -rf .whl_real && mkdir -p .whl_real
tar czf .whl_real/site_real.tgz -C "$tmp/site" .
rm -rf "$tmp"
tree=$(git ls-files -z --cached --others --exclude-standard | xargs -0 du -cb 2> /dev/null | tail -1 | cut -f1)
carried=$(du -cb .whl_real | tail -1 | cut -f1)
echo "tree $((tree >> 20)) MiB + carried $((carried >> 20)) MiB (a call takes 64 MiB)"
[ $((tree + carried)) -lt $((64 << 20)) ] || { echo "too big for one call"; exit 1; }
