#!/usr/bin/env bash
# One chunk of a long training run on the GPU machine (Python 3.12 + torch 2.11, no network):
# `nbf train --config $NBF_CONFIG --out runs/chunked --time-budget $NBF_TOTAL_SECONDS
# --stop-after $NBF_CHUNK_SECONDS`, resuming runs/chunked when the machine still holds it
# from the last call (it stays warm 30 s after a call: start the next call at once), else
# starting it (from $NBF_INIT with --init when set). After the chunk the network is exported
# (bf16) into $OUT in parts of 15 MB (cat nbf_net.pt.part-* > nbf_net.pt) and the record
# (log.jsonl, config.json, loss_curve.png, stdout) goes to $OUT/train_record.tar. Run after
# the module is in nbf_ext/ (experiments/device_engine.sh puts it there) or it builds it.
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
if ! python3 -c "import nbf_ext, sys; sys.exit(0 if nbf_ext.has_cuda_kernels() else 1)" 2> /dev/null; then
  csrc_hash() { find csrc setup.py -type f | LC_ALL=C sort | grep -v setup.py | xargs cat | sha256sum | cut -c1-64; }
  if [ -f .prebuilt/new/csrc.sha256 ] && [ "$(cat .prebuilt/new/csrc.sha256)" = "$(csrc_hash)" ]; then cp .prebuilt/new/_C*.so nbf_ext/
  else NBF_BUILD_CUDA=1 MAX_JOBS=16 python3 setup.py build_ext --inplace > /tmp/build.log 2>&1 || exit 1; fi
fi
CFG=${NBF_CONFIG:-python/nbf/model/assets/nbf_net_context_train.toml}
R=/root/runs/chunked; mkdir -p $R
ARGS="--time-budget ${NBF_TOTAL_SECONDS:-1500} --stop-after ${NBF_CHUNK_SECONDS:-400}"
if [ -f $R/last.ckpt ]; then ARGS="$ARGS --resume"; echo "resuming $R at $(tail -1 $R/log.jsonl | cut -c1-80)"
elif [ -n "${NBF_INIT:-}" ]; then ARGS="$ARGS --init $NBF_INIT"; fi
date
timeout $(( ${NBF_CHUNK_SECONDS:-400} + 150 )) python3 -m nbf train --config $CFG --out $R --quiet $ARGS > $R/stdout_$(date +%s).log 2>&1
echo "train rc=$?"; tail -3 $R/stdout_*.log | tail -4; tail -1 $R/log.jsonl
python3 -c "from nbf.train.checkpoint import export_pretrained; print(export_pretrained('$R/last.ckpt', '/tmp/nbf_net.pt'))" \
  && split -b 15M -d /tmp/nbf_net.pt $OUT/nbf_net.pt.part-
tar cf $OUT/train_record.tar -C $R log.jsonl config.json $(cd $R && ls loss_curve.png stdout_*.log 2> /dev/null)
date
