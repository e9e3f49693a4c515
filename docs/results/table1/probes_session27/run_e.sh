#!/bin/bash
# Session 27, probe E: the table's SAMTM head at 5 demos reading only some groups of the plan
# summary (--head-plan-read-groups; SAMTM's groups: 0 gripper, 1 tool, 2 cube, 3 wrist grid),
# on the development seeds 300000-300039, as session 26's probes.
export T=/work/data/t27
source "$(dirname "$0")/../probes_session26/common.sh"
for v in "g0 --head-plan-read-groups 0" "g03 --head-plan-read-groups 0,3" \
         "g013 --head-plan-read-groups 0,1,3" "g3 --head-plan-read-groups 3"; do
  set -- $v; train "$@"
done
evalp g0 & evalp g03; wait
evalp g013 & evalp g3; wait
