#!/bin/bash
# Session 30, probe C (dev seeds): the head reads where the tool and the cube lie relative to
# the gripper (--head-plan-relative) and less of the plan, so that it cannot follow the plan's
# gripper motion alone: rlbghrg3 reads of the plan only the wrist grid's summary (group 3),
# rlbghrg03 the gripper's and the wrist grid's (groups 0, 3). Else as rlbgh.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train rlbghrg3 --head-plan-height --head-plan-relative --head-plan-read-groups 3 --pseudo-labels $LABELS
train rlbghrg03 --head-plan-height --head-plan-relative --head-plan-read-groups 0,3 --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbghrg3 & evalp rlbghrg03; wait
