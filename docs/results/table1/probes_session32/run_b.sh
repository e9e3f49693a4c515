#!/bin/bash
# Session 32, probe B: rlbghsp (probe A's spread draw, otherwise rlbgh) over the table's three
# training seeds, each on the table's seeds 100000-100039 (session 29's rlbgh: 12, 12, 17 of 40).
source "$(dirname "$0")/common.sh"
spread_planner
set_arg --planner $T/planner-bg-spread
train rlbghsp --head-plan-height --pseudo-labels $LABELS
train rlbghsps1 --head-plan-height --pseudo-labels $LABELS --seed 1
train rlbghsps2 --head-plan-height --pseudo-labels $LABELS --seed 2
evals=()
for r in rlbghsp rlbghsps1 rlbghsps2; do evalt $T/$r $r & evals+=($!); done
wait "${evals[@]}"
