#!/bin/bash
# Session 32, probe A: rlbgh (session 29's SAMTM: planner-bg, the TCP's height, ridge labels)
# with the query points drawn spread over each mask (sampling.draw = "spread") in training and
# serving; "sp" as rlbgh, "spr" also with --head-plan-relative (where the groups lie now, whose
# centroids the spread draw makes precise). Dev seeds.
source "$(dirname "$0")/common.sh"
spread_planner
set_arg --planner $T/planner-bg-spread
train rlbghsp --head-plan-height --pseudo-labels $LABELS
train rlbghspr --head-plan-height --head-plan-relative --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbghsp; evalp rlbghspr
