#!/usr/bin/env bash
# One GPU call of either card, carry [".whl", ".prebuilt"] (after `bash experiments/device_tree.sh
# slim`): on an H100 first the training throughput at the shipped configuration
# (experiments/device_step_ab.sh, arm A, 150 steps); then, on either card, the 500-image report
# of the shipped network and defaults with the robust temperature 0.2
# (experiments/device_bank_softmax.sh, $OUT/eval_shipped_temperature.tar).
set -u -o pipefail
if nvidia-smi -L | grep -q H100; then
  NBF_ARMS=A NBF_STEPS=150 NBF_ARM_SECONDS=220 bash experiments/device_step_ab.sh
fi
NBF_REFITS=- NBF_EVAL_ARMS="shipped:temperature=0.2" NBF_EVAL_SECONDS=270 \
  bash experiments/device_bank_softmax.sh
ls -la $OUT
