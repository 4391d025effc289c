#!/usr/bin/env bash
# The working tree that travels to the GPU machine is capped at 64 MiB (tracked files, untracked
# ones, and the carried .whl and .prebuilt): with the shipped network and the committed records
# it no longer fits. Before a device call, from the repository root:
#   bash experiments/device_tree.sh slim [NETWORK.pt]
# deletes (in the working tree only) the committed per-image records under experiments/
# (samples*.npz, the real-photo face probes' JSON) that no device script reads, writes HEAD to
# .prebuilt/engine_new.commit (what bench/_meta.py reports there, without .git), and, given a
# network, lays it over python/nbf/model/assets/nbf_net.pt (the `--init` of device_train_ab.sh;
# the shipped one is kept in /tmp/nbf_shipped_net.pt). After the calls:
#   bash experiments/device_tree.sh restore
# puts the records and the shipped network back as committed. Never commit in between.
set -eu
cd "$(git rev-parse --show-toplevel)"
case "${1:-}" in
  slim)
    git ls-files -z 'experiments/results/*samples*.npz' 'experiments/real/results/faces/*.json' \
      | xargs -0 rm -f
    git rev-parse HEAD > .prebuilt/engine_new.commit
    if [ -n "${2:-}" ]; then
      cp python/nbf/model/assets/nbf_net.pt /tmp/nbf_shipped_net.pt
      cp "$2" python/nbf/model/assets/nbf_net.pt
    fi
    git ls-files -z | xargs -0 du -cb 2> /dev/null | tail -1 ;;  # what travels, less .whl/.prebuilt
  restore)
    git ls-files -d -z | xargs -0 -r git checkout --  # the deleted records
    git checkout -- python/nbf/model/assets/nbf_net.pt
    git status --short ;;
  *) echo "usage: $0 slim [NETWORK.pt] | restore" >&2; exit 2 ;;
esac
