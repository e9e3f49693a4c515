#!/bin/bash
# Session 36: the data-efficiency curve on probe G's demos (results.md, "Table 1 (session 36)"):
# SAMTM and ATM with the table's recipe at 10, 25 and 50 action-labelled demos (the first N
# of the 250; the ridge labels refitted on those N, capped, for the other videos), seed 0, the
# table's episodes; the 5-demo points are the table's seed-0 rows (g, atmg). BC's points
# (9 min of training each alone) are not run here. Each step skipped when its output exists.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t35g}
set_arg --data $T/demos
for n in 10 25 50; do
  lab=$T/ridge-labels-capped-n$n.safetensors
  [ -e $lab ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
    --demos $T/demos --out $lab --num-demos $n --cap-translation > $T/ridge-labels-capped-n$n.log 2>&1
  set_arg --demos $n
  set_arg --planner $T/planner-g; set_arg --variant samtm
  [ -e $T/dims-gn$n.json ] || cp $T/dims-samtm.json $T/dims-gn$n.json
  train gn$n --head-plan-height --pseudo-labels $lab
  set_arg --planner $T/planner-atm; set_arg --variant atm
  [ -e $T/dims-atmgn$n.json ] || cp $T/dims-atm.json $T/dims-atmgn$n.json
  train atmgn$n --head-plan-height --pseudo-labels $lab
done
[ "$1" = --train-only ] && exit 0
evalt $T/gn10 gn10 & evalt $T/atmgn10 atmgn10; wait
evalt $T/gn25 gn25 & evalt $T/atmgn25 atmgn25; wait
evalt $T/gn50 gn50 & evalt $T/atmgn50 atmgn50; wait
report g gn10 gn25 gn50 atmg atmgn10 atmgn25 atmgn50
