#!/bin/bash
# Session 41, diagnosis (off the protocol): where probe R's heads lose their grip. Probe R's
# labels with the 242 videos' recorded translation put back (hybrid_labels.py; rotation and
# gripper stay the labels'), the same head recipe, seed 0 (rt), the table's episodes, beside r
# (the labels) and p247 (sanity 2: 247 demos' recorded actions). grip.py splits the failures.
#   bash docs/results/table1/probes_session41/run_hybrid.sh      # DATA: /work/data/t39q
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
RLAB=$T/ridge-labels-persp-capped.safetensors HLAB=$T/labels-persp-rec-translation.safetensors
[ -e $HLAB ] || ~/.cache/samtm/venv/bin/python docs/results/table1/probes_session41/hybrid_labels.py \
  $RLAB $T/demos $HLAB 0,1,2
set_arg --data $T/demos; set_arg --planner $T/planner-p
[ -e $T/dims-rt.json ] || cp $T/dims-samtm.json $T/dims-rt.json
train rt --head-plan-height --pseudo-labels $HLAB
evalt $T/rt rt
report r p247 rt
~/.cache/samtm/venv/bin/python docs/results/table1/probes_session39/grip.py $T/table-r $T/table-p247 $T/table-rt
