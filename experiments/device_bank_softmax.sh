#!/usr/bin/env bash
# One GPU call, carry [".whl", ".prebuilt"] (after `bash experiments/device_tree.sh slim`): the
# shipped network's bank re-estimated by the product's refit (nbf export --refit-bank 4096) in
# the ways NBF_REFITS names (METHOD:STEPS, default "softmax:300 softmax:50"; /tmp/net_<METHOD><STEPS>.pt),
# then the 500-image report (seed 1000, clean and AdvOcc@80, fit and regression) of each arm of
# NBF_EVAL_ARMS (NET:OPTION, default "softmax300:- softmax50:- softmax300:flip_regression=true";
# OPTION a --fit-option or -; NET "shipped" is the committed network, NBF_REFITS=- refits
# nothing). $OUT: <net>.pt.part-*, refit_<net>.json, eval_<arm>.tar.
set -u -o pipefail
export PYTHONUNBUFFERED=1
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
cp .prebuilt/new/_C*.so nbf_ext/
export PYTHONPATH=$PWD:$PWD/python:/tmp/site NBF_COMMIT=$(cat .prebuilt/engine_new.commit 2> /dev/null)
nvidia-smi -L; date
for r in ${NBF_REFITS:-softmax:300 softmax:50}; do
  [ "$r" = - ] && continue
  m=${r%%:*}; s=${r##*:}; W=/tmp/net_$m$s.pt
  python3 -m nbf export python/nbf/model/assets/nbf_net.pt $W --refit-bank 4096 \
    --refit-method $m --refit-steps $s --device cuda --workers 15 2>&1 | grep -v "it/s\]\|img/s\]" | tail -3
  split -b 15M -d $W $OUT/net_$m$s.pt.part-; sha256sum $W
  python3 -c "import torch, json; print(json.dumps(torch.load('$W', weights_only=True)['bank_refit']))" > $OUT/refit_$m$s.json
  date
done
for a in ${NBF_EVAL_ARMS:-softmax300:- softmax50:- softmax300:flip_regression=true}; do
  net=${a%%:*}; o=${a#*:}; opt=""; tag=$net; [ "$o" = - ] || { opt="--fit-option $o"; tag=${net}_${o%%=*}; }
  W=/tmp/net_$net.pt; [ $net = shipped ] && W=python/nbf/model/assets/nbf_net.pt
  timeout ${NBF_EVAL_SECONDS:-150} python3 -m nbf eval --checkpoint new=$W --data synth:test \
    --num 500 --seed 1000 --protocol clean advocc80 --baseline --batch-size 16 --search-chunk 128 \
    --workers 12 --device cuda --quiet $opt --out /tmp/eval_$tag 2>&1 | tail -4
  tar cf $OUT/eval_$tag.tar -C /tmp eval_$tag 2> /dev/null
  echo "arm $tag done"; date
done
