#!/bin/bash
# Session 28, probe M (after run_l.sh): ATM's head on the fixed wrist ground truth reaches for
# the tool (median distance to the grasp point at step 20: 42-60 mm on the table's episodes,
# against 167 mm on the old planner) but closes 23-25 mm too high and 57-74 mm off in xy. Two
# changes on the development seeds 300000-300039, against atmbg there:
# - atmbgh: the head reads the TCP's height (--head-plan-height; x and y stay hidden);
# - atmbgpl: pseudo-labels as session 27's plbg: an inverse model on ATM's true grid tracks
#   (--oracle-tracks, 6,000 steps, no plan noise) labels the other 242 demos' steps.
source "$(dirname "$0")/common.sh"
set_arg --planner $T/planner-atm-bg
set_arg --variant atm
for s in atmbgh idmatmbg atmbgpl; do cp $D/policies/dims-atm-w2-nodrop.json $T/dims-$s.json; done
train atmbgh --head-plan-height
set_arg --head-plan-noise 0
train idmatmbg --oracle-tracks --steps 6000
set_arg --head-plan-noise 0.3
train atmbgpl --pseudo-labels $T/idmatmbg
evalp atmbg & evalp atmbgh & evalp atmbgpl; wait
