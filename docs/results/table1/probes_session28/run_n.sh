#!/bin/bash
# Session 28, probe N: more than half of the table heads' grasps close in the air (the TCP 30 mm
# above the grasp height; grasp_check.py on run_l.sh's table-* folders). SAMTM's head on the bg
# planner with the TCP's height in its input (--head-plan-height), without (pbgh) and with
# (plbgh) session 27's pseudo-labels, development seeds 300000-300039 (against session 27's pbg
# 4/40 and plbg 6/40 there).
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train pbgh --head-plan-height
train plbgh --head-plan-height --pseudo-labels /work/data/t27/idmbg
[ "$1" = --train-only ] && exit 0
evalp pbgh & evalp plbgh; wait
