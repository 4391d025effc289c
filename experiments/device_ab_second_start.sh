#!/usr/bin/env bash
# The A/B of the fitter's second start (FitConfig.second_start = "mirror": the regression of the
# mirrored crop, fitted beside the init, the lower final loss kept) on the 500-image report:
# the shipped network, synth:test seed 1000, clean and AdvOcc@80, the same crops and the same
# AdvOcc positions in both arms (the search is regression-only and the init is the unmirrored
# regression, so the positions depend on the network alone). One GPU call, carry [".whl",
# ".prebuilt"]; about 2 x 60 s and the pairing.
#   bash experiments/device_ab_second_start.sh
# $OUT: eval_off/ and eval_on/ (results.json, samples.npz, report.md) and ab.json / ab.txt
# (experiments/compare_evals.py: fit_on − fit_off and fit − init per arm, paired 95 % intervals),
# then probe.json / probe.txt: experiments/second_start_probe.py on the same crops (the patch
# positions read from eval_off): per image the fits from the init, the mirrored regression and
# the truth run apart, their losses against their MPJPE (can the loss tell them apart?).
# NBF_EVAL_SECONDS bounds each arm (default 100), NBF_PROBE_SECONDS the probe (default 70; 0
# skips it).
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
for arm in off on; do
  opt=none; [ $arm = on ] && opt=mirror
  timeout $T python3 -m nbf eval --data synth:test --num 500 --seed 1000 --protocol clean advocc80 \
    --batch-size 16 --search-chunk 128 --workers 12 --device cuda --quiet \
    --fit-option second_start=$opt --out $OUT/eval_$arm 2>&1 | grep -v Warning | tail -4
  echo "arm $arm rc=$?"; date
done
python3 experiments/compare_evals.py $OUT/eval_off $OUT/eval_on --out $OUT/ab.json | tee $OUT/ab.txt
[ "${NBF_PROBE_SECONDS:-70}" = 0 ] && exit 0
timeout ${NBF_PROBE_SECONDS:-70} python3 experiments/second_start_probe.py --device cuda --num 500 \
  --seed 1000 --settings advocc80 clean --starts init mirror truth --batch 50 --workers 12 \
  --from-eval $OUT/eval_off --show 0 --out $OUT/probe.json 2>&1 | grep -v Warning | tee $OUT/probe.txt
date
