#!/usr/bin/env bash
# On a GPU call carrying .whl_real (experiments/real/device_prep_real.sh; untested on the GPU
# image: it assumes its python3 is 3.12 with numpy and cv2) and the shipped network: the
# 500-image report with and without detected 2D keypoints, clean and AdvOcc@80 (nbf eval
# --keypoints mediapipe: methods init, fit, fit_kp; the detector runs on the CPU, about
# 30 ms a crop). $OUT gets eval_kp.tar; NBF_EVAL_SECONDS bounds it, NBF_EVAL_NUM sizes it.
set -u -o pipefail
export PYTHONUNBUFFERED=1
mkdir -p /tmp/site_real && tar xzf .whl_real/site_real.tgz -C /tmp/site_real
python3 -c "import matplotlib.pyplot" 2> /dev/null && rm -rf /tmp/site_real/matplotlib
export PYTHONPATH=$PWD:$PWD/python:/tmp/site:/tmp/site_real
python3 -c "import mediapipe, cv2; print('mediapipe', mediapipe.__version__, 'cv2', cv2.__version__)"
date
timeout ${NBF_EVAL_SECONDS:-540} python3 -m nbf eval --data synth:test --num ${NBF_EVAL_NUM:-500} \
  --seed 1000 --protocol clean advocc80 --keypoints mediapipe --batch-size 16 \
  --search-chunk 128 --workers 12 --device cuda --quiet --out /tmp/eval_kp 2>&1 | tail -14
tar cf $OUT/eval_kp.tar -C /tmp eval_kp 2> /dev/null
date
