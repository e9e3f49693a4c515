#!/bin/bash
# Session 26, probe C: the 1,024-wide head of probe B with training seeds 1 and 2, on dev seeds 300000-300039
source "$(dirname "$0")/common.sh"
for v in "h1024s1 --seed 1" "h1024s2 --seed 2"; do
  set -- $v; train "$@"
done
evalp h1024s1 & evalp h1024s2; wait
