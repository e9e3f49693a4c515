#!/bin/bash
# Session 38: the table's three rows on probe P's demos (run_p.sh: probe G's demos with two
# pushes of ~25-30 mm in the last 1-3 cm of the reach; $T = /work/data/t38p), the same recipes
# as session 36's table (probes_session36/run_table_g.sh, probes_session35/run_atm_g.sh), three
# training seeds each, the table's episodes (100000-100039, horizon 150):
# - SAMTM: planner-p (run_p.sh), p (seed 0, run_p.sh), ps1, ps2;
# - ATM: the table's ATM planner (pl-atm) fine-tuned 3,000 steps on these videos (planner-atm),
#   its heads atmp, atmps1, atmps2;
# - BC: bcp, bcps1, bcps2 (probes_session36/common.sh's bc; 9 min per seed alone).
# Every step is skipped when its output exists. PART=samtm|atm|bc runs one part.
# common.sh sets T to DATA, the capped labels LAB and BC's dims there.
export DATA=${DATA:-/work/data/t38p}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
samtm() {
  set_arg --data $T/demos; set_arg --planner $T/planner-p
  for r in ps1 ps2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
  train ps1 --head-plan-height --pseudo-labels $LAB --seed 1
  train ps2 --head-plan-height --pseudo-labels $LAB --seed 2
  evalt $T/p p; evalt $T/ps1 ps1; evalt $T/ps2 ps2; }
atm() {
  atm_setup
  planner atm $T/demos $T/sampling-grid.json
  set_arg --data $T/demos; set_arg --planner $T/planner-atm; set_arg --variant atm
  for r in atmp atmps1 atmps2; do [ -e $T/dims-$r.json ] || cp $T/dims-atm.json $T/dims-$r.json; done
  train atmp --head-plan-height --pseudo-labels $LAB
  train atmps1 --head-plan-height --pseudo-labels $LAB --seed 1
  train atmps2 --head-plan-height --pseudo-labels $LAB --seed 2
  evalt $T/atmp atmp; evalt $T/atmps1 atmps1; evalt $T/atmps2 atmps2; }
bcs() { bc bcp 0; bc bcps1 1; bc bcps2 2; }
case "$PART" in
  samtm) samtm ;; atm) atm ;; bc) bcs ;;
  *) samtm; atm; bcs ;;
esac
report p ps1 ps2 atmp atmps1 atmps2 bcp bcps1 bcps2
