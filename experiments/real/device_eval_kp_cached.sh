#!/usr/bin/env bash
# The 500-image report with and without detected 2D keypoints on a GPU machine without
# mediapipe: the detections come from experiments/results/real/eval_keypoints.npz, made on a
# CPU by experiments/real/detect_eval_keypoints.py (clean crops of synth:test, --num 500,
# --seed 1000, --crop-size 320, and the AdvOcc@80 crops at the corners the network's own
# search picks). Carry [".whl", ".cv2", ".prebuilt/new"] as for experiments/device_eval.sh.
# The AdvOcc position depends on the network, so it takes two calls per network W
# (NBF_WEIGHTS; default /tmp/nbf_net.pt when there, else the shipped network):
#   1. while the file has no advocc80 entries: the search alone (regression only, a minute),
#      $OUT/corners.tar with samples.npz (advocc80/index, advocc80/corner). Then on the CPU:
#      python experiments/real/detect_eval_keypoints.py experiments/results/real/eval_keypoints.npz \
#        --reuse experiments/results/real/eval_keypoints.npz --corners corners/samples.npz
#      and commit the file (about 0.7 MB).
#   2. with them: nbf eval, methods init, fit, fit_kp, fit_kp_lift, clean and AdvOcc@80,
#      the constant baselines; $OUT/eval_kp.tar. A crop the file has no entry for (another
#      network's search) stops the run with one line naming it. NBF_EVAL_SECONDS bounds it;
#      NBF_FIT_OPTIONS adds nbf eval arguments (e.g. "--fit-option keypoint_weight=0.3").
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile \
  --no-cache-dir --target /tmp/site .whl/*.whl
[ -f .cv2/cv2_4.10.tar.xz ] && mkdir -p /tmp/cv && tar xJf .cv2/cv2_4.10.tar.xz -C /tmp/cv
export PYTHONPATH=$PWD:$PWD/python:/tmp/site:/tmp/cv
. experiments/source_hash.sh
rm -f nbf_ext/_C*.so
if [ "$(cat .prebuilt/new/sources.sha256)" = "$(nbf_source_hash)" ]; then cp .prebuilt/new/_C*.so nbf_ext/ && echo "prebuilt new"
else echo "building"; (NBF_BUILD_CUDA=1 MAX_JOBS=16 python3 setup.py build_ext --inplace > /tmp/build.log 2>&1) || { tail -20 /tmp/build.log; exit 1; }; fi
W=${NBF_WEIGHTS:-/tmp/nbf_net.pt}
[ -n "${NBF_WEIGHTS:-}" ] || [ -f $W ] || W=python/nbf/model/assets/nbf_net.pt
KP=${NBF_KEYPOINTS:-experiments/results/real/eval_keypoints.npz}
test -f $W || { echo "no network at $W"; exit 1; }
COMMON="--checkpoint new=$W --data synth:test --num 500 --seed 1000 --batch-size 16 \
  --search-chunk 128 --workers 12 --device cuda --quiet ${NBF_FIT_OPTIONS:-}"
date
if ! python3 -c "import numpy, sys; sys.exit('advocc80' not in set(numpy.load('$KP')['setting']))"; then
  echo "$KP has no advocc80 crops: the AdvOcc@80 search of $W only (call 1 of 2)"
  timeout ${NBF_EVAL_SECONDS:-300} python3 -m nbf eval $COMMON --protocol advocc80 \
    --ablation init --out /tmp/corners 2>&1 | tail -6
  tar cf $OUT/corners.tar -C /tmp corners 2> /dev/null
else
  timeout ${NBF_EVAL_SECONDS:-540} python3 -m nbf eval $COMMON --protocol clean advocc80 \
    --baseline --keypoints $KP --out /tmp/eval_kp 2>&1 | tail -16
  tar cf $OUT/eval_kp.tar -C /tmp eval_kp 2> /dev/null
fi
date
