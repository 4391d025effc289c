#!/usr/bin/env bash
# The A/B of square occlusion patches in training (the network issue's AdvOcc@80 gate), on one
# GPU machine in two warm calls. Both arms start from the shipped network with the third stage's
# configuration (experiments/configs/nbf_net_context_stage3_patches.toml: seed 2, lr 3e-4) and
# the same time budget; arm B sets data.patch_prob = 0, so the arms differ in the patches alone.
#   call 1: NBF_AB_STEP=train   bash experiments/device_ab_patches.sh   # both arms, ~560 s
#   call 2: NBF_AB_STEP=eval    bash experiments/device_ab_patches.sh   # gates + report, ~200 s
# Carry [".whl", ".prebuilt"]. Call 1's $OUT: each arm's network in 15 MB parts and its record;
# call 2's: gates_{a,b}.json and eval_ab.tar (nbf eval with both networks on the same crops,
# the AdvOcc positions searched against each arm in turn; the report's paired lines compare
# their fits). NBF_ARM_SECONDS sizes each arm (default 230).
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
[ -f nbf_ext/_C.cpython-312-x86_64-linux-gnu.so ] || cp .prebuilt/new/_C*.so nbf_ext/
CFG=experiments/configs/nbf_net_context_stage3_patches.toml
T=${NBF_ARM_SECONDS:-230}
case ${NBF_AB_STEP:-train} in
train)
  python3 - "$CFG" <<'PY'
import json, sys
from nbf.train.config import load_config, config_to_dict
d = config_to_dict(load_config(sys.argv[1]))
json.dump(d, open("/tmp/arm_a.json", "w"))
d["data"]["patch_prob"] = 0.0
json.dump(d, open("/tmp/arm_b.json", "w"))
PY
  for arm in a b; do
    date; R=/root/runs/arm_$arm; mkdir -p /root/runs
    timeout $((T + 120)) python3 -m nbf train --config /tmp/arm_$arm.json --out $R --init shipped \
      --time-budget $T --quiet > $R.log 2>&1; echo "arm $arm rc=$?"; tail -1 $R/log.jsonl | cut -c1-200
    python3 -c "from nbf.train.checkpoint import export_pretrained as e; e('$R/last.ckpt', '/tmp/net_$arm.pt')" \
      && split -b 15M -d /tmp/net_$arm.pt $OUT/net_$arm.pt.part-
    mkdir -p /tmp/record/arm_$arm && cp $R/log.jsonl $R/config.json $R.log /tmp/record/arm_$arm/
  done
  tar cf $OUT/record.tar -C /tmp record ;;
eval)
  for arm in a b; do
    timeout 90 python3 experiments/gates.py --weights /tmp/net_$arm.pt --device cuda --workers 12 \
      --out $OUT/gates_$arm.json 2>&1 | tail -3
  done
  # the AdvOcc positions are searched with the first network: once against each arm
  for order in "patches=/tmp/net_a.pt plain=/tmp/net_b.pt" "plain=/tmp/net_b.pt patches=/tmp/net_a.pt"; do
    set -- $order; out=/tmp/eval_ab_${1%%=*}_first
    timeout 200 python3 -m nbf eval --checkpoint $1 --checkpoint $2 --data synth:test --num 500 \
      --seed 1000 --protocol clean advocc80 --batch-size 16 --search-chunk 128 --workers 12 \
      --device cuda --quiet --out $out 2>&1 | tail -8
  done
  tar cf $OUT/eval_ab.tar -C /tmp eval_ab_patches_first eval_ab_plain_first ;;
esac
date
