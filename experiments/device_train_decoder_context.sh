#!/usr/bin/env bash
# One chunk of the decoder-context run (experiments/configs/nbf_net_decoder_context.toml) on the
# GPU machine: on the first call, grow the shipped network into NetConfig.decoder_context
# (experiments/grow_decoder_context.py, new parts at zero: it starts as the shipped network),
# then experiments/device_train_chunk.sh with --init from it; later calls on the same warm
# machine resume. Chunk length: NBF_CHUNK_SECONDS (default 330).
set -u -o pipefail
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
if [ ! -f /root/runs/chunked/last.ckpt ] && [ ! -f /root/grown.pt ]; then
  PYTHONPATH=$PWD:$PWD/python:/tmp/site python3 experiments/grow_decoder_context.py --out /root/grown.pt || exit 1
fi
NBF_CONFIG=experiments/configs/nbf_net_decoder_context.toml NBF_INIT=/root/grown.pt \
  NBF_TOTAL_SECONDS=100000 NBF_CHUNK_SECONDS=${NBF_CHUNK_SECONDS:-330} \
  bash experiments/device_train_chunk.sh
