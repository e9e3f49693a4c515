#!/bin/bash
# Session 30, probe A: rlbgh (session 29's SAMTM: planner-bg, the TCP's height, ridge labels)
# with --head-plan-relative: the head also reads where the tool's and the cube's points lie
# now relative to the gripper's on the external view (4 values). Dev seeds, then the table's.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train rlbghr --head-plan-height --head-plan-relative --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbghr & evalt $T/rlbghr rlbghr; wait
