#!/bin/bash
# Shared by session 35's drivers: session 34's helpers (collect_labelled, planner, train, evalp
# on dev seeds, the table's SAMTM flags in BASE, the shipped head's policy dimensions), with
# runs in $T = /work/data/t35.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session34/common.sh"
S34=$T
export T=/work/data/t35
mkdir -p $T
[ -e $T/dims-samtm.json ] || cp $S34/dims-samtm.json $T/
# The protocol's sampling (the shipped checkpoint's: masks on the external view, the grid on
# the wrist view), for a planner fine-tuned as planner-bg was.
[ -e $T/sampling-protocol.json ] || python3 -c "
import json; json.dump(json.load(open('docs/results/table1/checkpoints/pl-samtm/config.json'))['sampling'], open('$T/sampling-protocol.json', 'w'), indent=1)"
# atm_setup: for ATM's row in $T, the table's ATM planner's grid sampling ($T/sampling-grid.json),
# its policy dimensions with the head's flags off ($T/dims-atm.json), and the planner recipe PL
# fine-tuning that planner (pl-atm, variant atm) instead of SAMTM's.
atm_setup() {
  local ATM=docs/results/table1/checkpoints/pl-atm
  [ -e $T/sampling-grid.json ] || python3 -c "
import json; json.dump(json.load(open('$ATM/config.json'))['sampling'], open('$T/sampling-grid.json', 'w'), indent=1)"
  [ -e $T/dims-atm.json ] || python3 -c "
import json; p = json.load(open('$ATM/config.json'))['policy']
p.update(head_plan=False, head_plan_groups=[], head_plan_height=False,
         head_plan_without_change=False, head_plan_noise=0.0)
json.dump(p, open('$T/dims-atm.json', 'w'), indent=1)"
  set_pl --init $ATM; set_pl --variant atm; }
