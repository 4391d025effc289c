#!/usr/bin/env bash
# Time the README's demo command, Python's start included: N runs (default 3), each line
# wall / user / sys seconds, with the load average before it (the machine's cores may be
# shared). Usage: experiments/demo_time.sh [N] > experiments/results/logs/demo_time.txt
set -euo pipefail
n=${1:-3}
echo "# $(date -u +%FT%TZ) $(nproc) cores; $(python -c 'import torch; print("torch", torch.__version__)')"
echo "# command: nbf demo --out /tmp/d   (TIMEFORMAT: real user sys, s)"
nbf demo --out /tmp/d_warm > /dev/null 2>&1  # page cache warm: the first run reads the files
for i in $(seq "$n"); do
  rm -rf /tmp/d
  load=$(cut -d' ' -f1-3 /proc/loadavg)
  t=$( { TIMEFORMAT='%R %U %S'; time nbf demo --out /tmp/d > /tmp/d_stdout.txt 2>/tmp/d_stderr.txt; } 2>&1 )
  echo "run $i  load(1,5,15 min) $load  real user sys: $t  demo's own: $(grep -o 'in [0-9.]* s' /tmp/d_stdout.txt | tail -1)"
done
