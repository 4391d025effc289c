#!/usr/bin/env bash
# One GPU call, carry [".whl", ".prebuilt"] (after `bash experiments/device_tree.sh slim`): the
# averaged regression's extra views (FitConfig.regression_roll / regression_zoom) under
# AdvOcc@80, each arm searched against itself. First the regression alone on the selection draw
# (seed 7000, 256 images, clean and AdvOcc@80) for every arm of NBF_SEL_ARMS (TAG:OPTIONS,
# OPTIONS comma-separated --fit-option values or -), then the whole report (seed 1000, 500
# images, fit and regression; NBF_REPORT_FLAGS="--ablation init" for the regression alone) for
# every arm of NBF_REPORT_ARMS (- for none). $OUT: sel_<tag>.tar,
# report_<tag>.tar, views.log.
set -u -o pipefail
export PYTHONUNBUFFERED=1
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
cp .prebuilt/new/_C*.so nbf_ext/
export PYTHONPATH=$PWD:$PWD/python:/tmp/site NBF_COMMIT=$(cat .prebuilt/engine_new.commit 2> /dev/null)
opts() { [ "$1" = - ] && return; for o in ${1//,/ }; do printf -- "--fit-option %s " "$o"; done; }
{
nvidia-smi -L; date
for a in ${NBF_SEL_ARMS:-flip:- roll15:regression_roll=15 zoom085:regression_zoom=0.85}; do
  tag=${a%%:*}
  timeout ${NBF_SEL_SECONDS:-120} python3 -m nbf eval --data synth:test --num 256 --seed 7000 \
    --protocol clean advocc80 --ablation init --batch-size 16 --search-chunk 128 --workers 12 \
    --device cuda --quiet $(opts "${a#*:}") --out /tmp/sel_$tag 2>&1 | tail -3
  tar cf $OUT/sel_$tag.tar -C /tmp sel_$tag 2> /dev/null; echo "selection $tag done"; date
done
for a in ${NBF_REPORT_ARMS:-roll15:regression_roll=15}; do
  [ "$a" = - ] && continue
  tag=${a%%:*}
  timeout ${NBF_REPORT_SECONDS:-260} python3 -m nbf eval --data synth:test --num 500 --seed 1000 \
    --protocol clean advocc80 ${NBF_REPORT_FLAGS:---baseline} --batch-size 16 --search-chunk 128 --workers 12 \
    --device cuda --quiet $(opts "${a#*:}") --out /tmp/report_$tag 2>&1 | tail -3
  tar cf $OUT/report_$tag.tar -C /tmp report_$tag 2> /dev/null; echo "report $tag done"; date
done
} 2>&1 | tee $OUT/views.log
