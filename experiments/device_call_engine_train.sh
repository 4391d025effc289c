#!/usr/bin/env bash
# One full GPU call (H100 / H200, Python 3.12 + torch 2.11, no network): the compiled
# rasterizer's and the GPU engine's CUDA tests (log), the engine's throughput
# (bench/bench_data.py --gpu-engine-only, with ms per stage; experiments/profile_engine.py), then one training chunk of the
# second stage (experiments/device_train_chunk.sh with NBF_CONFIG / NBF_INIT as set below).
# Carry [".whl", ".prebuilt"]. $OUT: tests_cuda.log, data_gpu_engine.json, the network parts
# and train_record.tar. NBF_SKIP_CHECKS=1 goes straight to the chunk.
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
nvidia-smi -L; date
csrc_hash() { find csrc setup.py -type f | LC_ALL=C sort | grep -v setup.py | xargs cat | sha256sum | cut -c1-64; }
if [ "$(cat .prebuilt/new/csrc.sha256)" = "$(csrc_hash)" ]; then cp .prebuilt/new/_C*.so nbf_ext/ && echo prebuilt module
else echo building; NBF_BUILD_CUDA=1 MAX_JOBS=16 python3 setup.py build_ext --inplace > /tmp/build.log 2>&1 || { tail -20 /tmp/build.log; exit 1; }; fi
if [ -z "${NBF_SKIP_CHECKS:-}" ]; then
  timeout 150 python3 -m pytest -q -p no:cacheprovider tests/ext/test_raster_op.py \
    "tests/data/test_data_synth_gpu.py::test_gpu_engine_matches_cpu_engine" \
    "tests/data/test_data_synth_gpu.py::test_gpu_engine_normalized_and_stream" \
    "tests/data/test_data_synth_gpu.py::test_trainer_reads_the_gpu_engine" 2>&1 | tee $OUT/tests_cuda.log | tail -5
  date
  timeout 60 python3 experiments/profile_engine.py --device cuda --out $OUT/profile_engine.txt 2>&1 | head -3
  timeout 120 python3 bench/bench_data.py --device cuda --workers 15 --repeats 3 --gpu-engine-only \
    --out $OUT/data_gpu_engine.json 2>&1 | tail -8
  date
fi
export NBF_CONFIG=${NBF_CONFIG:-experiments/configs/nbf_net_context_stage2.toml}
export NBF_INIT=${NBF_INIT:-shipped}
bash experiments/device_train_chunk.sh
