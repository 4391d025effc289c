#!/usr/bin/env bash
# One GPU call, carry [".whl", ".prebuilt"]: the bend-prior A/B on the 500-image report
# (experiments/device_ab_fill_view.sh, NBF_ARMS="off bend0", each arm bounded by NBF_AB_SECONDS,
# default 125) and then the training step's A/B (experiments/device_step_ab.sh, arms of
# NBF_ARM_SECONDS, default 150). $OUT: ab.txt, ab_evals.tar, step_{A,B}.json,
# profile_{A,B}.txt, ab.log.
set -u -o pipefail
NBF_ARMS="off bend0" NBF_EVAL_SECONDS=${NBF_AB_SECONDS:-125} NBF_CALL_SECONDS=280 \
  bash experiments/device_ab_fill_view.sh
NBF_ARMS="A B" NBF_ARM_SECONDS=${NBF_ARM_SECONDS:-150} bash experiments/device_step_ab.sh
