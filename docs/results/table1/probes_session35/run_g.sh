#!/bin/bash
# Session 35, probe G: demos that grasp the tool 4 cm along its handle instead of 2 cm, and hold
# 3 steps open at the grasp height before the close. Session 34's and probe C's near grasps
# that fail knock the cube when the TCP closed less than ~12 mm along the handle from its end
# (the demos: 19 mm): the tool then hangs 55-84 degrees in the fingers (the successes: 26-50)
# and its far end sweeps the cube (grasp_frame.py). Grasping at 40 mm gives the head's +-10 mm
# error along the handle a margin (the centre of mass is at 125 mm; 5-9 cm puts the hook pose
# out of the arm's reach for far cubes). The hold: base's not-lifted failures close 34-40 mm
# above the tool's centre, where the descent and the close fall on the same steps.
# The 250 scripted demos again (1,024 points per body), ridge labels (capped, probe C), the
# planner fine-tuned 3,000 steps from planner-bg with the protocol's sampling (planner-g), the
# shipped head's recipe on it (g). Dev seeds.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
export T=${DATA:-/work/data/t35g}
mkdir -p $T
[ -e $T/dims-samtm.json ] || cp $S34/dims-samtm.json $T/
collect_labelled --points-per-body 1024 --grasp-offset 0.04 --grasp-hold 3
CAPPED=$T/ridge-labels-capped.safetensors
[ -e $CAPPED ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $T/demos --out $CAPPED --score 245 --cap-translation > $T/ridge-labels-capped.log 2>&1
planner g $T/demos /work/data/t35/sampling-protocol.json
for r in g gu; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
set_arg --planner $T/planner-g
train g --head-plan-height --pseudo-labels $CAPPED
train gu --head-plan-height --pseudo-labels $LABELS
evalp g & evalp gu; wait
for r in g gu; do python3 -c "import json; s = json.load(open('$T/eval-$r/summary.json')); print('$r', s.get('successes'), s.get('episodes'))"; done
