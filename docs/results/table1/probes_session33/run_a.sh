#!/bin/bash
# Session 33, probe A: demos that show corrections (DART's remedy for compounding error). The
# rlbgh head (session 29's SAMTM: the TCP's height, ridge labels) trained on the pushed
# collection: on session 27's planner-bg as it is (pu), then on planner-bg fine-tuned 3,000
# steps on the pushed videos (pup). Dev seeds.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train pu --head-plan-height --pseudo-labels $LABELS
[ "$1" = --head-only ] && { evalp pu; exit 0; }
planner push $T/demos
set_arg --planner $T/planner-push
train pup --head-plan-height --pseudo-labels $LABELS
evalp pup
