#!/usr/bin/env bash
# One GPU call when little device time is left: the objective's A/B in three arms (the
# defaults; betas_weight=0; betas_weight=0 with fill_view, which pairs against each: "beta"
# isolates the β prior, "both" against "beta" the painted view), then the GPU engine's bench
# of this tree and of the baseline packed with `bash experiments/device_engine_ab.sh --pack`.
# Carry [".whl", ".prebuilt"]; timeout_s 600. $OUT: ab.txt, ab_evals.tar
# (experiments/device_ab_fill_view.sh), engine_new.json, engine_base.json, summary.txt
# (experiments/device_engine_ab.sh).
set -u -o pipefail
echo "tree $(cat .prebuilt/engine_new.commit 2> /dev/null)"; date
NBF_ARMS="off both beta" NBF_EVAL_SECONDS=${NBF_EVAL_SECONDS:-110} NBF_CALL_SECONDS=330 \
  bash experiments/device_ab_fill_view.sh 2>&1 | grep -v Warning | tail -45
left=$((585 - SECONDS))
echo "engine: ${left} s left"
[ $left -gt 60 ] && NBF_STEPS="${NBF_STEPS:-new base}" timeout $left \
  bash experiments/device_engine_ab.sh 2>&1 | tail -12
date
