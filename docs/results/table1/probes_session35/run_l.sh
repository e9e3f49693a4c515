#!/bin/bash
# Session 35, probe L: demos with a higher lift (0.3 m instead of 0.2) between the grasp and the
# move behind the cube. Session 34's near grasps failed by knocking the cube with the held tool
# while the TCP was still 20-23 cm above the table (knock.py): the tool hangs from the grasp
# and its far end sweeps the cube on the way to the hook pose. 10 cm more clearance there is
# the lever. The 250 seeds again with --lift 0.3 (1,024 points per body as in session 34), the
# ridge labels refitted, two planners fine-tuned 3,000 steps from planner-bg as session 34's:
# with the wrist masks (planner-wml, probe W's sampling) and with the protocol's sampling
# (planner-bl); on each the shipped head's recipe (wl, bl). Dev seeds.
source "$(dirname "$0")/common.sh"
collect_labelled --points-per-body 1024 --lift 0.3
planner wml $T/demos docs/results/table1/probes_session34/sampling_wrist_masks.json
for r in wl bl; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
set_arg --planner $T/planner-wml
train wl --head-plan-height --pseudo-labels $LABELS
evalp wl & planner bl $T/demos $T/sampling-protocol.json; wait
set_arg --planner $T/planner-bl
train bl --head-plan-height --pseudo-labels $LABELS
evalp bl
for r in wl bl; do python3 -c "import json; s = json.load(open('$T/eval-$r/summary.json')); print('$r', s.get('successes'), s.get('episodes'))"; done
