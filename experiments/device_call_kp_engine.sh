#!/usr/bin/env bash
# One GPU call after the objective's A/B (experiments/device_ab_fill_view.sh): the keypoint
# report with the shipped network, then the GPU engine's bench, CUDA tests and profile of this
# tree. Carry [".whl", ".prebuilt"]; timeout_s 600. NBF_FIT_OPTIONS passes the fitter options
# that won the A/B to the keypoint report (e.g. "--fit-option betas_weight=0").
# $OUT: eval_kp.tar (experiments/real/device_eval_kp_cached.sh), engine_new.json,
# tests_cuda.log, profile_new.txt, summary.txt (experiments/device_engine_ab.sh).
set -u -o pipefail
echo "tree $(cat .prebuilt/engine_new.commit 2> /dev/null)"; date
NBF_WEIGHTS=python/nbf/model/assets/nbf_net.pt NBF_EVAL_SECONDS=${NBF_KP_SECONDS:-260} \
  bash experiments/real/device_eval_kp_cached.sh 2>&1 | grep -v Warning | tail -16
NBF_STEPS="${NBF_STEPS:-new tests profile}" bash experiments/device_engine_ab.sh 2>&1 | tail -20
date
