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
#             fixed: it only moves the choice between starts);
#   arm both: fill_view=true and betas_weight=0 together, with the constant baselines (--baseline):
#             the candidate report if both win;
#   arm drop: fill_view=true with fill_loss_drop=0.01 (a view is eligible only where painting
#             its square lowers the crop regression's own loss by more than 0.01: on CPU crops
#             0-63 it kept 1 of the 9 clean crops the margin alone painted, 42 of its 54 AdvOcc);
#   arm dropb: drop with betas_weight=0 (the "both" arm's settings plus the drop).
#   arm bend0: the defaults with --fit-option bend_weight=0 and the constant baselines (the bend
#             prior holds 1.5 mm of the template population's walk from the truth; on 32 CPU
#             people dropping it wins clean): NBF_ARMS="off bend0" bash experiments/device_ab_fill_view.sh
#   NBF_ARMS="off drop dropb" bash experiments/device_ab_fill_view.sh   (the drop's A/B)
#   NBF_SEED=7000 NBF_NUM=256 NBF_ARMS="off drop dropb" ...   (the same on the selection draw)
#   bash experiments/device_ab_fill_view.sh
# $OUT: ab_evals.tar (eval_ARM/: results.json, samples.npz, report.md; and the pairings of
# experiments/compare_evals.py against off: fill_view (on), fill_view_015 (on15), betas (beta),
# both, fill_drop (drop), fill_drop_betas (dropb), each .txt / .json: fit − init per arm and
# fit B − fit A, paired 95 % intervals), and
# ab.txt (the pairings' texts). About 70 s an arm on an H200 (the painted arms add 17 regressions and 32 loss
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
R=/tmp/ab; mkdir -p $R  # $OUT takes 8 files: the runs come back as one tarball
DEV=${NBF_DEVICE:-cuda}  # NBF_DEVICE=cpu NBF_NUM=2: a dry run of the script on a CPU
ARGS="--data synth:test --num ${NBF_NUM:-500} --seed ${NBF_SEED:-1000} --protocol clean advocc80 --batch-size 16 --search-chunk 128 --workers 12 --device $DEV --quiet"
for arm in ${NBF_ARMS:-off both on beta on15}; do
  # an arm starts only if it can end before the call's 600 s (NBF_CALL_SECONDS)
  [ $((SECONDS + T)) -le ${NBF_CALL_SECONDS:-570} ] || { echo "arm $arm skipped: no time"; continue; }
  case $arm in
    off)  opt="" ;;
    on)   opt="--fit-option fill_view=true" ;;
    on15) opt="--fit-option fill_view=true --fit-option fill_margin=0.015" ;;
    beta) opt="--fit-option betas_weight=0" ;;
    both) opt="--fit-option fill_view=true --fit-option betas_weight=0 --baseline" ;;
    drop) opt="--fit-option fill_view=true --fit-option fill_loss_drop=0.01" ;;
    dropb) opt="--fit-option fill_view=true --fit-option fill_loss_drop=0.01 --fit-option betas_weight=0" ;;
    bend0) opt="--fit-option bend_weight=0 --baseline" ;;
  esac
  timeout $T python3 -m nbf eval $ARGS $opt --out $R/eval_$arm 2>&1 | grep -v Warning | tail -3
  echo "arm $arm rc=$?"; date
done
[ -f $R/eval_both/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_both --out $R/both.json | tee $R/both.txt
[ -f $R/eval_on/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_on --out $R/fill_view.json | tee $R/fill_view.txt
[ -f $R/eval_on15/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_on15 --out $R/fill_view_015.json | tee $R/fill_view_015.txt
[ -f $R/eval_drop/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_drop --out $R/fill_drop.json | tee $R/fill_drop.txt
[ -f $R/eval_dropb/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_dropb --out $R/fill_drop_betas.json | tee $R/fill_drop_betas.txt
[ -f $R/eval_bend0/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_bend0 --out $R/bend0.json | tee $R/bend0.txt
[ -f $R/eval_beta/samples.npz ] && python3 experiments/compare_evals.py $R/eval_off $R/eval_beta --out $R/betas.json | tee $R/betas.txt
[ -f $R/eval_dropb/samples.npz ] && [ -f $R/eval_drop/samples.npz ] && python3 experiments/compare_evals.py $R/eval_drop $R/eval_dropb --out $R/dropb_vs_drop.json | tee $R/dropb_vs_drop.txt
cat $R/*.txt > $OUT/ab.txt
find $R -name '*.png' -not -path '*eval_both*' -not -path '*eval_bend0*' -delete  # the tarball stays under 16 MiB
tar cf $OUT/ab_evals.tar -C $R . ; ls -la $OUT
date
