#!/usr/bin/env bash
# One GPU call of either card, carry [".whl", ".prebuilt"] (after `bash experiments/device_tree.sh
# slim`). On an H100: the training throughput at the shipped configuration
# (experiments/device_step_ab.sh, arm A, 150 steps) and the regression views on the selection
# draw (experiments/device_regression_views.sh, flip and roll 15, the regression alone). On an
# H200: the same selection arms, then the whole 500-image report with roll 15, then the
# shipped network's fit at robust temperature 0.2 (experiments/device_bank_softmax.sh).
set -u -o pipefail
if nvidia-smi -L | grep -q H100; then
  NBF_ARMS=A NBF_STEPS=150 NBF_ARM_SECONDS=220 bash experiments/device_step_ab.sh
  NBF_SEL_ARMS="flip:- roll15:regression_roll=15" NBF_SEL_SECONDS=150 NBF_REPORT_ARMS=- \
    bash experiments/device_regression_views.sh
else
  NBF_SEL_ARMS="flip:- roll15:regression_roll=15" NBF_SEL_SECONDS=120 \
    NBF_REPORT_ARMS="roll15:regression_roll=15" NBF_REPORT_SECONDS=250 \
    bash experiments/device_regression_views.sh
  NBF_REFITS=- NBF_EVAL_ARMS="shipped:temperature=0.2" NBF_EVAL_SECONDS=150 \
    bash experiments/device_bank_softmax.sh
fi
ls -la $OUT
