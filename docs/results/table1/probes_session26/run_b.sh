#!/bin/bash
# Session 26, probe B: variants of the table's SAMTM head at 5 demos, on dev seeds 300000-300039
source "$(dirname "$0")/common.sh"
for v in "h64" "h1024" "wd05 --weight-decay 0.05" "s1000 --steps 1000"; do
  set -- $v; train "$@"
done
evalp h64 & evalp h1024; wait
evalp wd05 & evalp s1000; wait
