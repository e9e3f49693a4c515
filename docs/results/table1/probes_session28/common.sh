#!/bin/bash
# Shared by run_l.sh .. run_o.sh (session 28): session 26's train/evalp helpers and the table's
# SAMTM flags (BASE), with runs in $T, plus a flag setter and an evaluation on the table's seeds.
export T=/work/data/t28
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session26/common.sh"
set_flag() {  # set_flag ARRAY KEY VALUE: the flag array ARRAY with KEY's value replaced
  local -n flags=$1
  local i
  for ((i = 0; i < ${#flags[@]}; i++)); do
    [ "${flags[i]}" = "$2" ] && flags[i + 1]=$3
  done
}
set_arg() { set_flag BASE "$@"; }  # set_arg KEY VALUE: in BASE, the policy flags
evalt() {  # evalt RUN_DIR NAME: 40 episodes on the table's seeds 100000-100039
  [ -e $T/table-$2/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 40 --seed-start 100000 \
    --checkpoint $1 --out $T/table-$2 --max-steps 150 --no-strip > $T/table-$2.log 2>&1; }
report() {  # report NAME...: "table NAME SUCCESSES EPISODES" per evalt run, "not run" if absent
  # (REPORT=dev: per evalp run on the dev seeds, "dev NAME ...")
  local r kind=${REPORT:-table} dir=table
  [ "$kind" = dev ] && dir=eval
  for r in "$@"; do python3 -c "import json; s = json.load(open('$T/$dir-$r/summary.json')); print('$kind $r', s.get('successes'), s.get('episodes'))" 2>/dev/null || echo "$kind $r not run"; done; }
strip() {  # strip RUN SEED METHOD TAG: a single-episode rerun of table-RUN's episode SEED (one
  # of the table's seeds) with its rollout strip, copied into docs/results/table1/ as
  # rollout_TAG_METHOD_{success,failure}.png; the rerun's outcome printed beside the table's.
  local out=$T/strip-$1-$2
  [ -e $out/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 1 --seed-start $2 \
    --checkpoint $T/$1 --out $out --max-steps 150 > $out.log 2>&1
  python3 -c "
import json; a = json.load(open('$out/summary.json'))['successes']
b = json.load(open('$T/table-$1/episodes/seed$2.json'))['success']
print('strip $1 $2: rerun', bool(a), 'table', b, '' if bool(a) == b else '(differs)')"
  for k in success failure; do
    [ -e $out/rollout_$k.png ] && cp $out/rollout_$k.png docs/results/table1/rollout_${4}_${3}_$k.png
  done
}
# The re-collected demos (the wrist view's background tracked, session 27).
set_arg --data /work/data/t27x/demos
