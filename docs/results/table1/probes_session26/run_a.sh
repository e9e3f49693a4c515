#!/bin/bash
# Session 26, probe A: variants of the table's SAMTM head at 5 demos, on dev seeds 300000-300039
source "$(dirname "$0")/common.sh"
for v in "base" "linear --head-linear" "samp4 --track-samplings 4" "height --head-plan-height"; do
  set -- $v; train "$@"
done
evalp base & evalp linear; wait
evalp samp4 & evalp height; wait
