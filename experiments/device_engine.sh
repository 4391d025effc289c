#!/usr/bin/env bash
# One GPU call (H100 / H200, Python 3.12 + torch 2.11, no network) for the GPU data engine:
# its CUDA tests, its parity with the CPU engine at 320 px (JSON + picture), its throughput
# (bench/bench_data.py --gpu-engine-only), then `nbf train` at the shipped configuration for
# NBF_TRAIN_SECONDS (default 120; 0 ends the call before training) with the GPU engine and NBF_CPU_SECONDS (default 60, 0 skips)
# with the CPU engine: images/s and the data-wait share from each log. Carry
# [".whl", ".prebuilt"] (trimesh/tqdm wheels; the module from bench/prebuild_cuda.sh, used when
# its csrc.sha256 matches this checkout's csrc/). $OUT gets results.tar.
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
RES=/tmp/res; mkdir -p $RES/train_gpu $RES/train_cpu
pack() { tar cf $OUT/results.tar -C $RES . 2> /dev/null; }
nvidia-smi -L; nproc; date
csrc_hash() { find csrc setup.py -type f | LC_ALL=C sort | grep -v setup.py | xargs cat | sha256sum | cut -c1-64; }
rm -f nbf_ext/_C*.so
if [ -f .prebuilt/new/csrc.sha256 ] && [ "$(cat .prebuilt/new/csrc.sha256)" = "$(csrc_hash)" ]; then
  cp .prebuilt/new/_C*.so nbf_ext/ && echo "prebuilt module"
else echo "building"; (NBF_BUILD_CUDA=1 MAX_JOBS=16 python3 setup.py build_ext --inplace > $RES/build.log 2>&1) || { tail -20 $RES/build.log; pack; exit 1; }; fi
python3 -c "import cv2, torch, nbf_ext; assert nbf_ext.has_cuda_kernels(); print('torch', torch.__version__, 'cv2', cv2.__version__)" || exit 1
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/data/test_data_synth_gpu.py -k "cuda or rasterize" 2>&1 | tee $RES/tests_cuda_engine.log | tail -4
pack; date
timeout 90 python3 experiments/engine_parity.py --device cuda --num 64 --out $RES/engine_parity_cuda.json --picture $RES/engine_parity.jpg 2>&1 | tail -20
pack; date
timeout 120 python3 bench/bench_data.py --device cuda --workers 15 --repeats 3 --gpu-engine-only --out $RES/data_gpu_engine.json 2>&1 | tail -6
pack; date
cfg=python/nbf/model/assets/nbf_net_train.toml
python3 - "$cfg" <<'PY'
import json, sys
from nbf.train.config import load_config, config_to_dict
d = config_to_dict(load_config(sys.argv[1]))
for engine in ("gpu", "cpu"):
    d["data"]["engine"] = engine
    json.dump(d, open(f"/tmp/train_{engine}.json", "w"))
PY
T=${NBF_TRAIN_SECONDS:-120}
[ "$T" -gt 0 ] || exit 0
timeout $((T + 120)) python3 -m nbf train --config /tmp/train_gpu.json --out $RES/train_gpu --time-budget $T --quiet > $RES/train_gpu/stdout.log 2>&1; echo "gpu train rc=$?"
tail -3 $RES/train_gpu/stdout.log; rm -f $RES/train_gpu/*.ckpt; pack; date
C=${NBF_CPU_SECONDS:-60}
if [ "$C" -gt 0 ]; then
timeout $((C + 90)) python3 -m nbf train --config /tmp/train_cpu.json --out $RES/train_cpu --time-budget $C --quiet > $RES/train_cpu/stdout.log 2>&1; echo "cpu train rc=$?"
rm -f $RES/train_cpu/*.ckpt; fi
python3 - <<'PY'
import json
for e in ("gpu", "cpu"):
    try:
        rec = [json.loads(l) for l in open(f"/tmp/res/train_{e}/log.jsonl")][1:]
    except OSError:
        continue
    if rec:
        print(e, "images/s %.1f" % (sum(r["images_per_s"] for r in rec) / len(rec)),
              "data_wait_share %.3f" % (sum(r["data_wait_share"] for r in rec) / len(rec)), len(rec), "log records")
PY
pack; date
