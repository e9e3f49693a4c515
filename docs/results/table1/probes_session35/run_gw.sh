#!/bin/bash
# Session 35, probe GW: probe G's demos (the grasp 4 cm along the handle, held 3 steps open at
# the grasp height) with session 34's wrist mask points: the two changes aimed at different
# failures (the wrist masks brought the grasp closer but the closer grasps knocked the cube,
# probe G removed the knocks), so they might add up. planner-wm (session 34) fine-tuned 3,000
# steps on probe G's demos with its sampling (planner-gw), the shipped head's recipe on it with
# the capped labels (gw). Dev seeds.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
export T=${DATA:-/work/data/t35g}
set_pl --init $S34/planner-wm
set_arg --data $T/demos
planner gw $T/demos docs/results/table1/probes_session34/sampling_wrist_masks.json
[ -e $T/dims-gw.json ] || cp $T/dims-samtm.json $T/dims-gw.json
set_arg --planner $T/planner-gw
train gw --head-plan-height --pseudo-labels $T/ridge-labels-capped.safetensors
evalp gw
python3 -c "import json; s = json.load(open('$T/eval-gw/summary.json')); print('gw', s.get('successes'), s.get('episodes'))"
