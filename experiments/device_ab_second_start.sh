#!/usr/bin/env bash
# Two A/Bs of the fit on the 500-image report (the shipped network, synth:test seed 1000, clean
# and AdvOcc@80; the same crops and AdvOcc positions in every arm: the search is
# regression-only and the init is the unmirrored regression, so the positions depend on the
# network alone), one GPU call, carry [".whl", ".prebuilt"]:
#   arm old: the angle-limit prior on the principal Euler triple only, as before the fix
#            (experiments/eval_principal_euler_prior.py);
#   arm off: the prior on the nearer of both Euler triples (the package now);
#   arm on:  that, and FitConfig.second_start = "mirror" (the mirrored crop's regression
#            fitted beside the init, the lower final loss kept).
#   bash experiments/device_ab_second_start.sh
# $OUT: eval_{old,off,on}/ (results.json, samples.npz, report.md); prior_fix.txt / .json (off
# against old) and second_start.txt / .json (on against off), experiments/compare_evals.py:
# fit − init per arm and fit B − fit A, paired 95 % intervals; then probe.txt / .json:
# experiments/second_start_probe.py on the first NBF_PROBE_NUM (default 150) of the same crops
# (positions read from eval_off): the fits from the init, the mirrored regression and the
# truth run apart, their losses against their MPJPE (can the loss tell them apart?).
# About 3 x 65 s and 30 s. NBF_EVAL_SECONDS bounds each arm (default 70; the report alone took
# 53 s on an H200), NBF_PROBE_SECONDS the probe (default 30; 0 skips it).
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
T=${NBF_EVAL_SECONDS:-70}
DEV=${NBF_DEVICE:-cuda}  # NBF_DEVICE=cpu NBF_NUM=2 NBF_PROBE_NUM=2: a dry run of the script on a CPU
ARGS="--data synth:test --num ${NBF_NUM:-500} --seed 1000 --protocol clean advocc80 --batch-size 16 --search-chunk 128 --workers 12 --device $DEV --quiet"
for arm in old off on; do
  case $arm in
    old) cmd="python3 experiments/eval_principal_euler_prior.py"; opt=none ;;
    off) cmd="python3 -m nbf eval"; opt=none ;;
    on)  cmd="python3 -m nbf eval"; opt=mirror ;;
  esac
  timeout $T $cmd $ARGS --fit-option second_start=$opt --out $OUT/eval_$arm 2>&1 | grep -v Warning | tail -3
  echo "arm $arm rc=$?"; date
done
python3 experiments/compare_evals.py $OUT/eval_old $OUT/eval_off --out $OUT/prior_fix.json | tee $OUT/prior_fix.txt
python3 experiments/compare_evals.py $OUT/eval_off $OUT/eval_on --out $OUT/second_start.json | tee $OUT/second_start.txt
[ "${NBF_PROBE_SECONDS:-30}" = 0 ] && exit 0
timeout ${NBF_PROBE_SECONDS:-30} python3 experiments/second_start_probe.py --device $DEV \
  --num ${NBF_PROBE_NUM:-150} --seed 1000 --settings advocc80 clean --starts init mirror truth \
  --batch 50 --workers 12 --from-eval $OUT/eval_off --show 0 --out $OUT/probe.json 2>&1 \
  | grep -v Warning | tee $OUT/probe.txt
date
