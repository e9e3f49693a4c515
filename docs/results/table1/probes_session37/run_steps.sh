#!/bin/bash
# Session 37: the table's SAMTM head (g: planner-g, the capped labels, seed 0) trained 4x longer
# (12,000 steps instead of 3,000; its validation error still fell at 3,000), on the development
# seeds (300000-300039, horizon 150; g there: 18/40). Each step skipped when its output exists.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_arg --data $T/demos
set_arg --planner $T/planner-g; set_arg --variant samtm
[ -e $T/dims-g12k.json ] || cp $T/dims-samtm.json $T/dims-g12k.json
train g12k --head-plan-height --pseudo-labels $LAB --steps 12000
evalp g12k
python3 -c "import json; s = json.load(open('$T/eval-g12k/summary.json')); print('dev g12k', s.get('successes'), s.get('episodes'))"
