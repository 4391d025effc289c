#!/usr/bin/env bash
# The training step's A/B on one GPU call, carry [".whl", ".prebuilt"]: bench/bench_train.py at
# the shipped configuration (python/nbf/model/assets/nbf_net_context_train.toml, batch 256, the
# GPU data engine, 15 planning workers), the real loop (NBF_STEPS logged steps in segments of
# 25, the first dropped) and the step alone with torch.profiler's table, once on this tree (arm
# A) and once with the files under experiments/ab_tree/ laid over a copy of python/ (arm B;
# untracked, made on the CPU side with
#   mkdir -p experiments/ab_tree && git diff --name-only main BRANCH -- python | \
#     xargs -I{} install -D -m644 /path/to/BRANCH/{} experiments/ab_tree/{}
# ). $OUT: step_A.json, step_B.json, profile_A.txt, profile_B.txt, ab.log.
set -u -o pipefail
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0
[ -d /tmp/site/trimesh ] || python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
. experiments/source_hash.sh
if [ ! -f nbf_ext/_C.cpython-312-x86_64-linux-gnu.so ]; then
  [ "$(cat .prebuilt/new/sources.sha256)" = "$(nbf_source_hash)" ] || echo "warning: the prebuilt module was built from other sources"
  cp .prebuilt/new/_C*.so nbf_ext/
fi
rm -rf /tmp/treeB && cp -r python /tmp/treeB && cp -r experiments/ab_tree/python/. /tmp/treeB/
nvidia-smi -L; date
for arm in ${NBF_ARMS:-A B}; do
  root=$PWD/python; [ $arm = B ] && root=/tmp/treeB
  PYTHONPATH=$PWD:$root:/tmp/site timeout ${NBF_ARM_SECONDS:-260} python3 bench/bench_train.py \
    --device cuda --batch 256 --workers 15 --steps ${NBF_STEPS:-150} --segment 25 \
    --config python/nbf/model/assets/nbf_net_context_train.toml \
    --out $OUT/step_$arm.json --profile $OUT/profile_$arm.txt ${NBF_STEP_ARGS:-} 2>&1 | grep -v Warning | tail -5
  echo "arm $arm rc=$?"; date
done 2>&1 | tee $OUT/ab.log
