#!/usr/bin/env bash
# One training arm (or stage) per GPU call, carry [".whl", ".prebuilt"]: `nbf train` of
# $NBF_CONFIG (default experiments/configs/nbf_net_context_ab_nb_$NBF_ARM.toml; fixed steps, the
# same seeds and crops in every arm) `--init` from python/nbf/model/assets/nbf_net.pt, exported
# (bf16) to /tmp/nbf_net.pt, then experiments/device_eval_new.sh on it (issue 41's gates on both
# draws, the 500-image report). NBF_REFIT_BANK=N re-estimates the bank over N training images
# first (nbf.train.bank_refit; the trained bank goes to $OUT/bank_trained.pt). The
# neighbour-negative A/B ran NBF_ARM=off and NBF_ARM=on (experiments/results/ab_neighbour_h200/).
# NBF_TRAIN_SECONDS bounds the training (400).
# $OUT: gates.json, eval.tar, train_record.tar (log.jsonl, config.json, stdout), the network in
# parts of 15 MB (cat nbf_net.pt.part-* > nbf_net.pt).
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
. experiments/source_hash.sh
if [ ! -f nbf_ext/_C.cpython-312-x86_64-linux-gnu.so ]; then
  [ "$(cat .prebuilt/new/sources.sha256)" = "$(nbf_source_hash)" ] || echo "warning: the prebuilt module was built from other sources"
  cp .prebuilt/new/_C*.so nbf_ext/
fi
ARM=${NBF_ARM:?NBF_ARM names the arm}
CFG=${NBF_CONFIG:-experiments/configs/nbf_net_context_ab_nb_$ARM.toml}
R=/root/runs/ab_$ARM; rm -rf $R; mkdir -p $R
nvidia-smi -L; date
timeout ${NBF_TRAIN_SECONDS:-400} python3 -m nbf train --config $CFG --out $R --quiet \
  --init python/nbf/model/assets/nbf_net.pt > $R/stdout.log 2>&1
echo "train rc=$?"; grep -i "compile\|error" $R/stdout.log | head -3; tail -1 $R/log.jsonl
python3 -c "from nbf.train.checkpoint import export_pretrained; print(export_pretrained('$R/last.ckpt', '/tmp/nbf_net.pt'))"
if [ -n "${NBF_REFIT_BANK:-}" ]; then  # keep the trained bank for the CPU-side A/B
  python3 -c "import torch; torch.save(torch.load('/tmp/nbf_net.pt', weights_only=True)['bank'], '$OUT/bank_trained.pt')"
  python3 -c "from nbf.train.bank_refit import refit_bank; print(refit_bank('/tmp/nbf_net.pt', '/tmp/nbf_net.pt', $NBF_REFIT_BANK, device='cuda', batch_size=64, workers=15, progress=False))"
fi
split -b 15M -d /tmp/nbf_net.pt $OUT/nbf_net.pt.part-
tar cf $OUT/train_record.tar -C $R log.jsonl config.json stdout.log
NBF_WEIGHTS=/tmp/nbf_net.pt bash experiments/device_eval_new.sh
