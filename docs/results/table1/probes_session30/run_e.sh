#!/bin/bash
# Session 30, probe E (dev seeds): more plan noise in training than the table's 0.3 (session
# 29: none 16/40, 0.3 21/40): rlbghn5 0.5, rlbghn8 0.8. Else as rlbgh.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
set_arg --head-plan-noise 0.5
train rlbghn5 --head-plan-height --pseudo-labels $LABELS
set_arg --head-plan-noise 0.8
train rlbghn8 --head-plan-height --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbghn5 & evalp rlbghn8; wait
