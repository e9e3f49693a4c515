#!/bin/bash
# Session 34, probe W: mask query points on the wrist view as well (sampling_wrist_masks.json:
# the external view's quotas, 16 gripper / 8 tool / 8 cube, on both views; a class missing from
# a view gets grid points in its slots, so each slot group keeps its class). planner-bg
# fine-tuned 3,000 steps with that sampling (planner-wm); on it the shipped head's recipe
# (rlbgh: the plan summary per group, the TCP's height, ridge pseudo-labels) with the six groups
# it now has (wm), and the same with each mask group's centroid relative to its view's gripper
# group (wmr: on the wrist view, where the tool lies from the fingers). The control: the same
# head on planner-bg as shipped, with the wrist grid (base, session 29's rlbgh on this
# collection). Dev seeds.
source "$(dirname "$0")/common.sh"
planner wm $T/demos docs/results/table1/probes_session34/sampling_wrist_masks.json
for r in base wm wmr; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
set_arg --planner docs/results/table1/checkpoints/pl-samtm
train base --head-plan-height --pseudo-labels $LABELS
set_arg --planner $T/planner-wm
train wm --head-plan-height --pseudo-labels $LABELS
train wmr --head-plan-height --head-plan-relative --pseudo-labels $LABELS
evalp base & evalp wm; wait
evalp wmr
for r in base wm wmr; do python3 -c "import json; s = json.load(open('$T/eval-$r/summary.json')); print('$r', s.get('successes'), s.get('episodes'))"; done
