#!/usr/bin/env bash
# One call on the GPU machine (Python 3.12, torch 2.11 + CUDA 13, no network): the CUDA tests and
# compute-sanitizer on this checkout's module, then an interleaved A/B of it against a baseline
# build, then the peers (gsplat) on the same inputs. $OUT gets tests_cuda.log, res_usage.txt
# (registers of both modules), ab.json and peers.json; the rest goes to stdout.
#
#   NBF_COMMIT=<sha> bash experiments/device_run.sh [all|tests|ab|peers]
#
# Beforehand, here (no GPU needed): bash experiments/device_prep.sh main, which makes .whl, .whl_peers
# (gsplat 1.5.3; the image has its needs), .prebuilt/new and .prebuilt/main (the baseline, the
# module before the cleanup at db7ab4f); carry [".whl", ".whl_peers", ".prebuilt"]. A
# .prebuilt/new whose sources differ from the checkout's is rebuilt there (about 2 minutes).
# Budget: about 6 minutes, most of it gsplat's first compile.
set -u -o pipefail
what=${1:-all}
OUT=${OUT:-/tmp/nbf_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
# .whl: trimesh (the image has pytest); .whl_peers: gsplat
wheels=$(ls .whl/*.whl .whl_peers/*.whl 2> /dev/null)
if [ -n "$wheels" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $wheels \
    && export PYTHONPATH=/tmp/site
fi
export PYTHONPATH=$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}
nvidia-smi -L; python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
. experiments/source_hash.sh
# The modules: prebuilt here (experiments/prebuild_cuda.sh) when their sources match, else built now,
# both at once (about 2-3 minutes on 16 cores): this checkout's into nbf_ext/, the baseline's
# from .prebuilt/main_src.tar (git archive of its commit) into .prebuilt/main/.
build_in() {  # $1: source folder, $2: log name
  (cd "$1" && rm -f nbf_ext/_C*.so && NBF_BUILD_CUDA=1 MAX_JOBS=16 python3 setup.py build_ext --inplace \
    > "/tmp/build_$2.log" 2>&1) || { tail -30 "/tmp/build_$2.log"; return 1; }
}
rm -f nbf_ext/_C*.so
if [ -f .prebuilt/new/sources.sha256 ] && [ "$(cat .prebuilt/new/sources.sha256)" = "$(nbf_source_hash)" ]; then
  cp .prebuilt/new/_C*.so nbf_ext/ && echo "prebuilt module used (sources $(cut -c1-12 .prebuilt/new/sources.sha256))"
else
  echo "no prebuilt module for these sources: building"
  build_in . new &
fi
if ! ls .prebuilt/main/_C*.so > /dev/null 2>&1 && [ -f .prebuilt/main_src.tar ] && [ "$what" != tests ]; then
  echo "no prebuilt baseline: building it from .prebuilt/main_src.tar"
  rm -rf /tmp/main_src && mkdir -p /tmp/main_src && tar xf .prebuilt/main_src.tar -C /tmp/main_src
  (build_in /tmp/main_src main && mkdir -p .prebuilt/main && cp /tmp/main_src/nbf_ext/_C*.so .prebuilt/main/) &
fi
wait
# gsplat compiles its CUDA code on first use: start that now, beside the tests.
if [ "$what" = all ] || [ "$what" = peers ]; then
  (MAX_JOBS=14 timeout 240 python3 -c "from gsplat.cuda._backend import _C; assert _C is not None" \
    > /tmp/gsplat_build.log 2>&1; echo "gsplat build rc=$?" >> /tmp/gsplat_build.log) &
  gsplat_pid=$!
fi
new=$(ls nbf_ext/_C*.so)
python3 -c "import nbf_ext; assert nbf_ext.has_cuda_kernels(), 'no CUDA kernels'" || exit 1
cuobjdump -res-usage "$new" > "$OUT/res_usage.txt" 2>&1 || true
ls .prebuilt/main/_C*.so > /dev/null 2>&1 && { echo "== baseline"; cuobjdump -res-usage .prebuilt/main/_C*.so; } >> "$OUT/res_usage.txt" 2>&1
rc=0
if [ "$what" = all ] || [ "$what" = tests ]; then
  timeout 240 python3 -m pytest tests/ext/test_render_cuda.py tests/ext/test_ops.py -q -p no:cacheprovider 2>&1 \
    | tee "$OUT/tests_cuda.log" | tail -5 || rc=1
  timeout 120 compute-sanitizer --tool memcheck --error-exitcode 1 python3 experiments/cuda_sanitize.py > /tmp/sanitizer.log 2>&1
  echo "compute-sanitizer rc=$?" | tee -a "$OUT/tests_cuda.log"; tail -3 /tmp/sanitizer.log | tee -a "$OUT/tests_cuda.log"
fi
# No compilation beside the timings: wait for gsplat's (at most 240 s from its start).
[ -n "${gsplat_pid:-}" ] && wait "$gsplat_pid"
if [ "$what" = all ] || [ "$what" = ab ]; then
  if ls .prebuilt/main/_C*.so > /dev/null 2>&1; then
    timeout 300 python3 experiments/ab_modules.py --module main="$(ls .prebuilt/main/_C*.so)" --module new="$new" \
      --rounds "${NBF_AB_ROUNDS:-2}" --out "$OUT/ab.json" 2>&1 | tail -16
  else
    echo "no .prebuilt/main: A/B skipped"
  fi
fi
if [ "$what" = all ] || [ "$what" = peers ]; then
  tail -2 /tmp/gsplat_build.log
  timeout 200 python3 bench/bench_render.py --device cuda --no-reference --peers gsplat --repeats 50 \
    --only "W-fit D=128,W-scale,W-dense" --out "$OUT/peers.json" 2>&1 | grep -v "^done" | tail -16
fi
exit $rc
