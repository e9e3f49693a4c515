#!/bin/bash
# Session 41: the table's ATM and BC rows on probe R's setting (run_r.sh: probe Q's demos in
# /work/data/t39q, the 245 videos labelled by `ridge_labels.py --features perspective`), the
# recipes of session 38's run_table_p.sh (session 36's table), three training seeds each, the
# table's episodes (100000-100039, horizon 150):
# - ATM: the table's ATM planner (pl-atm) fine-tuned 3,000 steps on these videos (planner-atm),
#   its heads atmr, atmrs1, atmrs2;
# - BC: bcr, bcrs1, bcrs2 (probes_session36/common.sh's bc).
# Every step is skipped when its output exists. PART=atm|bc runs one part.
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
RLAB=$T/ridge-labels-persp-capped.safetensors
[ -e $RLAB ] || { echo "no $RLAB: run run_r.sh first"; exit 1; }
atm() {
  atm_setup
  planner atm $T/demos $T/sampling-grid.json
  set_arg --data $T/demos; set_arg --planner $T/planner-atm; set_arg --variant atm
  for r in atmr atmrs1 atmrs2; do [ -e $T/dims-$r.json ] || cp $T/dims-atm.json $T/dims-$r.json; done
  train atmr --head-plan-height --pseudo-labels $RLAB
  train atmrs1 --head-plan-height --pseudo-labels $RLAB --seed 1
  train atmrs2 --head-plan-height --pseudo-labels $RLAB --seed 2
  evalt $T/atmr atmr; evalt $T/atmrs1 atmrs1; evalt $T/atmrs2 atmrs2; }
bcs() { bc bcr 0 5 $RLAB; bc bcrs1 1 5 $RLAB; bc bcrs2 2 5 $RLAB; }
case "$PART" in
  atm) atm ;; bc) bcs ;;
  *) atm; bcs ;;
esac
report atmr atmrs1 atmrs2 bcr bcrs1 bcrs2
