#!/usr/bin/env bash
# After experiments/device_train_chunk.sh on the same machine: issue 41's gates
# (experiments/gates.py, the report draw of seed 1000 and the selection draw of seed 7000) and
# the 500-image report (nbf eval: clean and AdvOcc@80, fit and regression, the constant
# baseline) of the network the chunk exported to /tmp/nbf_net.pt. $OUT gets gates.json and
# eval.tar. NBF_GATES_SECONDS / NBF_EVAL_SECONDS bound the gates (default 150) and the report
# (default 300); 0 skips it.
set -u -o pipefail
export PYTHONUNBUFFERED=1
export PYTHONPATH=$PWD:$PWD/python:/tmp/site
W=${NBF_WEIGHTS:-/tmp/nbf_net.pt}
test -f $W || { echo "no network at $W"; exit 1; }
date
[ "${NBF_GATES_SECONDS:-150}" = 0 ] || timeout ${NBF_GATES_SECONDS:-150} python3 experiments/gates.py --weights $W --device cuda --workers 12 \
  --out $OUT/gates.json 2>&1 | tail -14
date
[ "${NBF_EVAL_SECONDS:-300}" = 0 ] && exit 0
timeout ${NBF_EVAL_SECONDS:-300} python3 -m nbf eval --checkpoint new=$W --data synth:test --num 500 \
  --seed 1000 --protocol clean advocc80 --baseline --batch-size 16 --search-chunk 128 \
  --workers 12 --device cuda --quiet --out /tmp/eval_new 2>&1 | tail -14
tar cf $OUT/eval.tar -C /tmp eval_new 2> /dev/null
date
