#!/usr/bin/env bash
# One GPU call for the shipped network's reports and two A/Bs, in order of need (each step
# bounded, so a slow one cannot starve the next past the call's 600 s). Carry [".whl",
# ".prebuilt"]. $OUT (8 files at most):
#   eval_main.tar  the 500-image report (bench/results/eval/), the fitter's defaults, baselines
#   eval_kp.tar    the same draw with the detected keypoints (experiments/real/device_eval_kp_cached.sh)
#   eval_on.tar    the report with FitConfig.second_start = "mirror"; ab.txt / ab.json: the pairing
#                  against eval_main (experiments/compare_evals.py)
#   ab_skinning.json  experiments/ab_skinning.py;  data_gpu_engine.json  bench/bench_data.py
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
cp .prebuilt/new/_C*.so nbf_ext/
nvidia-smi -L; date
R=/tmp/r; mkdir -p $R
EVAL="python3 -m nbf eval --data synth:test --num 500 --seed 1000 --protocol clean advocc80 \
  --batch-size 16 --search-chunk 128 --workers 12 --device cuda --quiet"
timeout 150 $EVAL --checkpoint new=python/nbf/model/assets/nbf_net.pt --baseline --out $R/eval_main \
  2>&1 | grep -v Warning | tail -8
tar cf $OUT/eval_main.tar -C $R eval_main; date
NBF_WEIGHTS=python/nbf/model/assets/nbf_net.pt NBF_EVAL_SECONDS=200 \
  bash experiments/real/device_eval_kp_cached.sh 2>&1 | grep -v Warning | tail -14
timeout 120 $EVAL --fit-option second_start=mirror --out $R/eval_on 2>&1 | grep -v Warning | tail -6
tar cf $OUT/eval_on.tar -C $R eval_on
python3 experiments/compare_evals.py $R/eval_main $R/eval_on --out $OUT/ab.json | tee $OUT/ab.txt
date
timeout 120 python3 experiments/ab_skinning.py --device cuda --out $OUT/ab_skinning.json 2>&1 | grep -v Warning | tail -30
timeout 100 python3 bench/bench_data.py --device cuda --workers 15 --repeats 3 --gpu-engine-only \
  --out $OUT/data_gpu_engine.json 2>&1 | tail -8
date
