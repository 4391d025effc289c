#!/usr/bin/env bash
# The painted-view fit (FitConfig.fill_view) against the defaults on the 500-image report (the
# shipped network, synth:test seed 1000, clean and AdvOcc@80; the same crops and AdvOcc
# positions in every arm: the search is regression-only), one GPU call, carry [".whl", ".prebuilt"]:
#   arm off:  the package's defaults;
#   arm on:   --fit-option fill_view=true (each sample fitted in the crop with one square of a
#             4 x 4 grid painted over, where that view's regression explains its own features
#             better than the crop's by more than fill_margin 0.008);
#   arm on15: the same with fill_margin=0.015 (on 48 CPU crops 0.008 painted 6 of 48 clean crops
#             and cost +3.5 mm there; at 0.015 the CPU starts paint 1 of 32 clean, 17 of 32 AdvOcc);
#   arm beta: the defaults with --fit-option betas_weight=0 (no prior on the shape the fit holds
#             fixed: it only moves the choice between starts).
#   bash experiments/device_ab_fill_view.sh
# $OUT: eval_{off,on,on15,beta}/ (results.json, samples.npz, report.md); fill_view.txt / .json
# (on against off), fill_view_015.txt / .json (on15 against off) and betas.txt / .json (beta
# against off), experiments/compare_evals.py: fit − init per arm and fit B − fit A, paired 95 %
# intervals. About 70 s an arm on an H200 (the painted arms add 17 regressions and 32 loss
# evaluations a batch). NBF_EVAL_SECONDS bounds each arm (default 100).
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
. experiments/source_hash.sh
if [ ! -f nbf_ext/_C.cpython-312-x86_64-linux-gnu.so ]; then
  [ "$(cat .prebuilt/new/sources.sha256)" = "$(nbf_source_hash)" ] || echo "warning: the prebuilt module was built from other sources"
  cp .prebuilt/new/_C*.so nbf_ext/
fi
nvidia-smi -L; date
T=${NBF_EVAL_SECONDS:-100}
DEV=${NBF_DEVICE:-cuda}  # NBF_DEVICE=cpu NBF_NUM=2: a dry run of the script on a CPU
ARGS="--data synth:test --num ${NBF_NUM:-500} --seed 1000 --protocol clean advocc80 --batch-size 16 --search-chunk 128 --workers 12 --device $DEV --quiet"
for arm in off on on15 beta; do
  case $arm in
    off)  opt="" ;;
    on)   opt="--fit-option fill_view=true" ;;
    on15) opt="--fit-option fill_view=true --fit-option fill_margin=0.015" ;;
    beta) opt="--fit-option betas_weight=0" ;;
  esac
  timeout $T python3 -m nbf eval $ARGS $opt --out $OUT/eval_$arm 2>&1 | grep -v Warning | tail -3
  echo "arm $arm rc=$?"; date
done
python3 experiments/compare_evals.py $OUT/eval_off $OUT/eval_on --out $OUT/fill_view.json | tee $OUT/fill_view.txt
python3 experiments/compare_evals.py $OUT/eval_off $OUT/eval_on15 --out $OUT/fill_view_015.json | tee $OUT/fill_view_015.txt
python3 experiments/compare_evals.py $OUT/eval_off $OUT/eval_beta --out $OUT/betas.json | tee $OUT/betas.txt
date
