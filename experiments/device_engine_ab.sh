#!/usr/bin/env bash
# The GPU engine's speed, this tree against a baseline, on one machine (timings compare only
# within a machine), and the engine's CUDA tests. Carry [".whl", ".prebuilt"]; timeout_s 600.
#
# The baseline travels inside .prebuilt, as a tarball of its Python sources that this script
# makes here first (a few hundred KB: no assets, no results; the device's .git copy is stale):
#   bash experiments/device_engine_ab.sh --pack BASE_COMMIT   # -> .prebuilt/engine_base.tar.gz
# On the device the tarball is unpacked into /tmp/base and given this tree's assets and
# prebuilt module (csrc must be the same in both trees). Without the tarball, NBF_BASE is
# checked out with git worktree if the machine's git copy has it; else only this tree is timed.
#
# NBF_STEPS (default "new base tests profile paint256"), in that order: the bench of this tree,
# of the baseline, the engine's CUDA tests, the profile, this tree with one batch a paint (the
# grouping's share); also "planner" (the host planner's ms a sample, this tree against the
# baseline, two warm processes planning the same batches in turn: planner_ab.json), "workers"
# (this tree's stream at 6, 10 and 15 workers after one compile: stream_workers.json) and
# "outputs" (engine_outputs_ab.py on this machine's CPU, the baseline's plans and batches
# against this tree's: outputs_ab.txt). A cold machine compiles every engine function first:
# if the call is cut, call again on the warm machine with the steps left (the inductor cache
# is kept there).
# $OUT: engine_new.json / engine_base.json / engine_paint256.json (bench/bench_data.py
# --gpu-engine-only), tests_cuda.log, profile_new.txt, summary.txt (after each bench).
set -u -o pipefail
if [ "${1:-}" = "--pack" ]; then  # here, in the repo root
  base=${2:?give the baseline commit}
  mkdir -p .prebuilt
  git archive --format=tar.gz -o .prebuilt/engine_base.tar.gz "$base" python nbf_ext bench \
    experiments/profile_engine.py ':(exclude)*.npz' ':(exclude)*.pt' ':(exclude)bench/results'
  git rev-parse "$base" > .prebuilt/engine_base.commit
  git rev-parse HEAD > .prebuilt/engine_new.commit  # the tree that travels: commit before packing
  ls -l .prebuilt/engine_base.tar.gz; exit 0
fi
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
cp .prebuilt/new/_C*.so nbf_ext/
nvidia-smi -L; nproc; date

summary() {  # one line per bench JSON so far
  python3 - "$OUT" > $OUT/summary.txt << 'PY'
import json, os, sys
for tag in ("new", "base", "paint256"):
    f = os.path.join(sys.argv[1], f"engine_{tag}.json")
    if not os.path.exists(f):
        continue
    r = json.load(open(f))["results"]
    line = [f"{tag:9s}"]
    for k, v in r.items():
        if isinstance(v, dict) and "images_per_s_median" in v and "eager" not in k:
            line.append(f"{k.replace('gpu_engine_', '')} {v['images_per_s_median']:.0f} "
                        f"({v['images_per_s_min']:.0f}-{v['images_per_s_max']:.0f})")
        elif k.endswith("_call_ms"):
            line.append(f"{k.replace('gpu_engine_', '')} {v:.1f}")
    stage = r.get("gpu_engine_stage_ms", {})
    line.append("stage ms " + " ".join(f"{k} {v:.1f}" for k, v in stage.items()))
    print("; ".join(line))
PY
  cat $OUT/summary.txt
}

bench() {  # tree, tag, commit file, extra bench arguments (the JSON records the commit)
  local tree=$1 tag=$2 commit; commit=$(cat "$3" 2> /dev/null || echo unknown); shift 3
  (cd "$tree" && NBF_COMMIT=$commit PYTHONPATH=$tree:$tree/python:/tmp/site timeout 300 \
     python3 bench/bench_data.py \
     --device cuda --workers 15 --repeats 3 --gpu-engine-only "$@" --out $OUT/engine_$tag.json \
     2>&1 | tail -4)
  summary; date
}

base_tree() {  # the baseline's sources in /tmp/base, with this tree's assets and module
  [ -d /tmp/base/python ] && return 0
  rm -rf /tmp/base; mkdir -p /tmp/base
  if [ -f .prebuilt/engine_base.tar.gz ] && tar -xzf .prebuilt/engine_base.tar.gz -C /tmp/base; then
    echo "baseline: $(cat .prebuilt/engine_base.commit 2> /dev/null) (tarball)"
  elif git worktree add -f /tmp/base "${NBF_BASE:-1f82c81}" > /dev/null 2>&1; then
    echo "baseline: ${NBF_BASE:-1f82c81} (the machine's git copy)"
  else
    echo "no baseline tarball or commit: the baseline is not timed"; rm -rf /tmp/base; return 1
  fi
  for d in python/nbf/*/assets; do mkdir -p /tmp/base/$d && cp -rn $d/. /tmp/base/$d/; done
  cp nbf_ext/_C*.so /tmp/base/nbf_ext/
}

for step in ${NBF_STEPS:-new base tests profile paint256}; do
  echo "== $step"
  case $step in
    new) bench "$PWD" new .prebuilt/engine_new.commit ;;
    base) base_tree && bench /tmp/base base .prebuilt/engine_base.commit ;;
    tests) PYTHONPATH=$PWD:$PWD/python:/tmp/site timeout 300 python3 -m pytest -q \
             -p no:cacheprovider tests/data/test_data_synth_gpu.py tests/data/test_data_streams.py \
             2>&1 | tee $OUT/tests_cuda.log \
             | tail -3 ;;
    profile) PYTHONPATH=$PWD:$PWD/python:/tmp/site timeout 90 python3 experiments/profile_engine.py \
               --device cuda --out $OUT/profile_new.txt 2>&1 | head -2 ;;
    paint256) bench "$PWD" paint256 .prebuilt/engine_new.commit --gpu-paint-size 256 ;;
    planner) base_tree && PYTHONPATH=/tmp/site timeout 240 python3 experiments/planner_ab.py ab \
               --old /tmp/base --new "$PWD" --pairs 30 --out $OUT/planner_ab.json \
               2>&1 | tail -14 ;;
    workers) PYTHONPATH=$PWD:$PWD/python:/tmp/site timeout 300 python3 \
               experiments/stream_workers.py --workers 6 10 15 --out $OUT/stream_workers.json ;;
    outputs) base_tree && PYTHONPATH=/tmp/base/python:/tmp/base:/tmp/site timeout 200 python3 \
               experiments/engine_outputs_ab.py dump /tmp/outputs_base.pt | tail -1 \
             && PYTHONPATH=$PWD:$PWD/python:/tmp/site timeout 200 python3 \
               experiments/engine_outputs_ab.py dump /tmp/outputs_new.pt | tail -1 \
             && python3 experiments/engine_outputs_ab.py compare /tmp/outputs_base.pt \
               /tmp/outputs_new.pt | tee $OUT/outputs_ab.txt ;;
    *) echo "unknown step $step" ;;
  esac
done
date
