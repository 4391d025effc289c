#!/usr/bin/env bash
# The fourth stage (experiments/configs/nbf_net_context_stage4.toml) in three GPU calls on one
# warm machine, each started at once after the last (the machine stays warm 30 s). Carry
# [".whl", ".prebuilt"]. NBF_PHASE picks the call:
#   1  the engine's speed, this tree against 1f82c81 (experiments/device_engine_ab.sh), then the
#      first training chunk (--init shipped, NBF_CHUNK_SECONDS, default 330);
#   2  the second chunk (--resume to the config's 3,830 steps), issue 41's gates of the exported
#      network (experiments/gates.py on both draws);
#   3  the 500-image report of the exported network in two arms, the angle-limit prior on the
#      nearer Euler triple (the package) and on the principal one
#      (experiments/eval_principal_euler_prior.py), paired by experiments/compare_evals.py; then
#      the AdvOcc@80 search alone of that network (the corners for
#      experiments/real/device_eval_kp_cached.sh's detections).
# $OUT: 1: engine_{new,base}.json, profile_new.txt, nbf_net.pt.part-*, train_record.tar;
# 2: the same network files and gates.json; 3: eval_{new,old}.tar, prior_fix.{txt,json},
# corners.tar.
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
cp .prebuilt/new/_C*.so nbf_ext/
nvidia-smi -L; echo "tree $(git log -1 --format=%h 2>/dev/null) (stale on the device: see the caller's record)"; date
export NBF_CONFIG=experiments/configs/nbf_net_context_stage4.toml NBF_INIT=shipped NBF_TOTAL_SECONDS=1500
case ${NBF_PHASE:?set NBF_PHASE to 1, 2 or 3} in
  1) bash experiments/device_engine_ab.sh 2>&1 | grep -v Warning
     NBF_CHUNK_SECONDS=${NBF_CHUNK_SECONDS:-330} bash experiments/device_train_chunk.sh ;;
  2) NBF_CHUNK_SECONDS=${NBF_CHUNK_SECONDS:-420} bash experiments/device_train_chunk.sh
     NBF_EVAL_SECONDS=0 bash experiments/device_eval_new.sh ;;
  3) W=/tmp/nbf_net.pt; test -f $W || { echo "no network at $W"; exit 1; }
     ARGS="--checkpoint new=$W --data synth:test --num 500 --seed 1000 --protocol clean advocc80 \
       --batch-size 16 --search-chunk 128 --workers 12 --device cuda --quiet"
     timeout 200 python3 -m nbf eval $ARGS --baseline --out /tmp/eval_new 2>&1 | grep -v Warning | tail -14
     tar cf $OUT/eval_new.tar -C /tmp eval_new; date
     timeout 150 python3 experiments/eval_principal_euler_prior.py $ARGS --out /tmp/eval_old 2>&1 | grep -v Warning | tail -3
     tar cf $OUT/eval_old.tar -C /tmp eval_old
     python3 experiments/compare_evals.py /tmp/eval_old /tmp/eval_new --out $OUT/prior_fix.json | tee $OUT/prior_fix.txt
     date
     timeout 90 python3 -m nbf eval $ARGS --protocol advocc80 --ablation init --out /tmp/corners 2>&1 | tail -3
     tar cf $OUT/corners.tar -C /tmp corners ;;
esac
date
