#!/bin/bash
# Session 29, probe R: the table's SAMTM head on session 27's bg planner with pseudo-labels from
# the ridge inverse model (ridge_labels.py: labels' MSE 0.0099 against the recorded actions on
# the 245 other demos, min std 1e-2; session 27's plan-head inverse model idmbg 0.040 with the
# head's min std 0.1) instead of idmbg: rlbg; with the TCP's height: rlbgh. Dev seeds first.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train rlbg --pseudo-labels $LABELS
train rlbgh --head-plan-height --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbg & evalp rlbgh; wait
