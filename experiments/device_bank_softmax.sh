#!/usr/bin/env bash
# One GPU call, carry [".whl", ".prebuilt"] (after `bash experiments/device_tree.sh slim`): the
# shipped network's bank re-estimated by the softmax refit (nbf export --refit-bank 4096
# --refit-method softmax), its gates (both draws), and the 500-image report (seed 1000, clean
# and AdvOcc@80, fit and regression) three times: as it is, with the flip-averaged regression
# (--fit-option flip_regression=true), and with the fitter's lr and depth anchor held at the
# depth-blind bank's (--fit-option bank_depth=false). $OUT: nbf_net_softmax.pt.part-*, refit.log,
# gates.json, eval_<arm>.tar. NBF_EVAL_ARMS picks the reports (default "plain flip pinned").
set -u -o pipefail
export PYTHONUNBUFFERED=1
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
cp .prebuilt/new/_C*.so nbf_ext/
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
nvidia-smi -L; date
W=/tmp/nbf_net_softmax.pt
python3 -m nbf export python/nbf/model/assets/nbf_net.pt $W --refit-bank 4096 \
  --refit-method softmax --device cuda --workers 15 2>&1 | grep -v "it/s\]\|img/s\]" | tail -4 | tee $OUT/refit.log
split -b 15M -d $W $OUT/nbf_net_softmax.pt.part-; sha256sum $W | tee -a $OUT/refit.log
python3 -c "import torch, json; print(json.dumps(torch.load('$W', weights_only=True)['bank_refit']))" > $OUT/bank_refit.json
date
timeout 120 python3 experiments/gates.py --weights $W --device cuda --workers 12 --out $OUT/gates.json 2>&1 | tail -3
date
for arm in ${NBF_EVAL_ARMS:-plain flip pinned}; do
  opt=""; [ $arm = flip ] && opt="--fit-option flip_regression=true"
  [ $arm = pinned ] && opt="--fit-option bank_depth=false"
  timeout ${NBF_EVAL_SECONDS:-150} python3 -m nbf eval --checkpoint new=$W --data synth:test --num 500 \
    --seed 1000 --protocol clean advocc80 --baseline --batch-size 16 --search-chunk 128 \
    --workers 12 --device cuda --quiet $opt --out /tmp/eval_$arm 2>&1 | tail -4
  tar cf $OUT/eval_$arm.tar -C /tmp eval_$arm 2> /dev/null
  echo "arm $arm done"; date
done
