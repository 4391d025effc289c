#!/usr/bin/env bash
# Paired timing of `nbf demo --out DIR` from two source trees, alternating A B A B ... so that
# both see the same load on shared cores. Usage: experiments/demo_ab.sh TREE_A TREE_B [PAIRS]
# (a tree: a checkout with the compiled nbf_ext/_C*.so in place).
set -euo pipefail
a=$1; b=$2; n=${3:-3}
echo "# $(date -u +%FT%TZ) $(nproc) cores; A=$a ($(git -C "$a" rev-parse --short HEAD)) B=$b ($(git -C "$b" rev-parse --short HEAD))"
echo "# each line: tree, load average before, real user sys (s), the demo's own total"
for i in $(seq "$n"); do
  for t in A B; do
    tree=$a; [ "$t" = B ] && tree=$b
    rm -rf /tmp/d_ab
    load=$(cut -d' ' -f1-3 /proc/loadavg)
    r=$( { TIMEFORMAT='%R %U %S'; time PYTHONPATH="$tree/python:$tree" python -m nbf demo --out /tmp/d_ab > /tmp/d_ab_out.txt 2>/dev/null; } 2>&1 )
    echo "$t pair $i  load $load  real user sys: $r  demo's own: $(grep -o 'in [0-9.]* s' /tmp/d_ab_out.txt | tail -1)"
  done
done
