#!/bin/bash
# Session 36: rollout strips for g_table.md (single-episode reruns on the table's seeds of one
# success and one failure per method, seeds from the table's per-episode records), copied into
# docs/results/table1/ as rollout_g_{method}_{success,failure}.png. A rerun's outcome is checked
# against the table's record of that episode and reported when it differs.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t35g}
strip() {  # strip RUN SEED METHOD
  local out=$T/strip-$1-$2
  [ -e $out/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 1 --seed-start $2 \
    --checkpoint $T/$1 --out $out --max-steps 150 > $out.log 2>&1
  python3 -c "
import json; a = json.load(open('$out/summary.json'))['successes']
b = json.load(open('$T/table-$1/episodes/seed$2.json'))['success']
print('strip $1 $2: rerun', bool(a), 'table', b, '' if bool(a) == b else '(differs)')"
  for k in success failure; do
    [ -e $out/rollout_$k.png ] && cp $out/rollout_$k.png docs/results/table1/rollout_g_${3}_$k.png
  done
}
strip g 100000 samtm; strip g 100002 samtm
strip atmgs1 100000 atm; strip atmgs1 100001 atm
strip bcgs1 100026 bc; strip bcgs1 100000 bc
