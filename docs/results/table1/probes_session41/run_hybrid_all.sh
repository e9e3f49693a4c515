#!/bin/bash
# Session 41, diagnosis (off the protocol), after run_hybrid_s1.sh: every label dim replaced by
# the recorded action (ra, ras1: seeds 0 and 1), through the same --demos 5 --pseudo-labels
# path as r. Against p247 (sanity 2: the same actions as --demos 247) it separates what the
# labels cost from what the 5-demo path costs apart from them (e.g. normalisation statistics
# from 5 demos instead of 247).
#   bash docs/results/table1/probes_session41/run_hybrid_all.sh      # DATA: /work/data/t39q
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
ALAB=$T/labels-recorded.safetensors
[ -e $ALAB ] || ~/.cache/samtm/venv/bin/python docs/results/table1/probes_session41/hybrid_labels.py \
  $T/ridge-labels-persp-capped.safetensors $T/demos $ALAB 0,1,2,3,4,5,6
set_arg --data $T/demos; set_arg --planner $T/planner-p
for run in ra ras1; do [ -e $T/dims-$run.json ] || cp $T/dims-samtm.json $T/dims-$run.json; done
train ra --head-plan-height --pseudo-labels $ALAB &
train ras1 --head-plan-height --pseudo-labels $ALAB --seed 1; wait
evalt $T/ra ra & evalt $T/ras1 ras1; wait
report r rs1 rt rts1 p247 p247s1 ra ras1
# Training seed 2 as well (ras2, against p247s2 and rs2).
[ -e $T/dims-ras2.json ] || cp $T/dims-samtm.json $T/dims-ras2.json
train ras2 --head-plan-height --pseudo-labels $ALAB --seed 2
evalt $T/ras2 ras2
report rs2 p247s2 ras2
