#!/bin/bash
# Session 40: is probe Q's loose grip in its labels? Probe Q's SAMTM head (session 39's run_q.sh:
# /work/data/t39q, planner-p, the table's SAMTM head recipe) trained on the recorded actions of
# 247 of its 250 demos instead of 5 demos and the ridge labels of the others (sanity 2's setting,
# probes_session37/run_sanity2_g.sh), seed 0, the table's episodes. Q's ridge labels miss the
# gripper's recorded command by 0.0032 (normalised MSE; probe G's 0.0018); if the head on the
# recorded actions holds the grip, the labels loosen it.
#   bash docs/results/table1/probes_session40/run_q247.sh
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_arg --data $T/demos
set_arg --demos 247
set_arg --planner $T/planner-p
[ -e $T/dims-p247.json ] || cp $T/dims-samtm.json $T/dims-p247.json
train p247 --head-plan-height
evalt $T/p247 p247
report p p247
# Training seeds 1 and 2 with SEEDS=1.
if [ -n "$SEEDS" ]; then
  for r in p247s1 p247s2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
  train p247s1 --head-plan-height --seed 1
  train p247s2 --head-plan-height --seed 2
  evalt $T/p247s1 p247s1 & evalt $T/p247s2 p247s2; wait
  report p247s1 p247s2
fi
