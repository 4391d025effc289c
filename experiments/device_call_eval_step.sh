#!/usr/bin/env bash
# After experiments/device_call_engine_train.sh on the same warm machine (its module and the
# exported network /tmp/nbf_net.pt in place): the 500-image report of that network
# (experiments/device_eval_new.sh without the gates), then the training step's own throughput at
# the shipped configuration (bench/bench_train.py --step-only: the upper bound when data is
# free) and, when NBF_KP_FILE names a keypoint file, the report with those keypoints
# (experiments/real/device_eval_kp_cached.sh). $OUT: eval.tar, train_step.json, eval_kp.tar.
set -u -o pipefail
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PWD/python:/tmp/site
[ -f nbf_ext/_C.cpython-312-x86_64-linux-gnu.so ] || cp .prebuilt/new/_C*.so nbf_ext/
[ -f /tmp/nbf_net.pt ] || cp python/nbf/model/assets/nbf_net.pt /tmp/nbf_net.pt
NBF_GATES_SECONDS=0 NBF_EVAL_SECONDS=${NBF_EVAL_SECONDS:-240} bash experiments/device_eval_new.sh
date
timeout 150 python3 bench/bench_train.py --device cuda --step-only --batch 256 \
  --config python/nbf/model/assets/nbf_net_context_train.toml --out $OUT/train_step.json 2>&1 | tail -8
date
if [ -n "${NBF_KP_FILE:-}" ] && [ -f experiments/real/device_eval_kp_cached.sh ]; then
  bash experiments/real/device_eval_kp_cached.sh
fi
date
