#!/usr/bin/env bash
# The GPU engine's speed, this tree against a baseline commit, in one call on one machine
# (timings compare only within a call). Carry [".whl", ".prebuilt"]. NBF_BASE (default
# 1f82c81: before the skinning products, the planner's rows, the cached indices and the
# pinned plans) is checked out into /tmp/base with git worktree, if the machine's git copy has
# it; else only this tree is timed. $OUT: engine_new.json, engine_base.json (bench/bench_data.py
# --gpu-engine-only) and profile_new.txt (experiments/profile_engine.py).
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
cp .prebuilt/new/_C*.so nbf_ext/
nvidia-smi -L; git log -1 --format=%H 2>/dev/null; date
BASE=${NBF_BASE:-1f82c81}
run() {  # tree, tag
  (cd $1 && PYTHONPATH=$1:$1/python:/tmp/site timeout 150 python3 bench/bench_data.py --device cuda \
     --workers 15 --repeats 3 --gpu-engine-only --out $OUT/engine_$2.json 2>&1 | tail -6)
}
run $PWD new
PYTHONPATH=$PWD:$PWD/python:/tmp/site timeout 60 python3 experiments/profile_engine.py --device cuda \
  --out $OUT/profile_new.txt 2>&1 | tail -2
if git worktree add -f /tmp/base $BASE > /dev/null 2>&1; then
  cp nbf_ext/_C*.so /tmp/base/nbf_ext/ && run /tmp/base base   # csrc is the same at 1f82c81
else
  echo "no $BASE in this machine's git copy: the baseline is not timed"
fi
date
