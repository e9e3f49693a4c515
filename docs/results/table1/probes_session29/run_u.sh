#!/bin/bash
# Session 29, probe U (after run_t.sh): with 247 scenes instead of 5, are the head's 5-demo
# settings still right? rlbgh without the plan noise (rlbghn0: --head-plan-noise 0, 0.3 in the
# table) and with twice the steps (rlbgh6k: 6,000); development seeds, against rlbgh's 21/40.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
set_arg --head-plan-noise 0
train rlbghn0 --head-plan-height --pseudo-labels $LABELS & n0=$!
set_arg --head-plan-noise 0.3
train rlbgh6k --head-plan-height --pseudo-labels $LABELS --steps 6000; wait $n0
[ "$1" = --train-only ] && exit 0
evalp rlbghn0 & evalp rlbgh6k; wait
