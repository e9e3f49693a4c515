#!/bin/bash
# Session 26, probe D: variants of the table's SAMTM head at 5 demos, on dev seeds 300000-300039
source "$(dirname "$0")/common.sh"
for v in "st15 --head-plan-steps 15" "st3715 --head-plan-steps 3,7,15"; do
  set -- $v; train "$@"
done
evalp st15 & evalp st3715; wait
