#!/bin/bash
# Session 30, probe F (dev seeds): is the planner the limit? planner-bg (session 27: the table's
# SAMTM planner fine-tuned 3,000 steps on the re-collected videos) continued to 6,000 steps
# (a warm restart of its cosine schedule, every other stored argument its own), in a copy;
# then rlbgh's head on it (rlbgh6p) and the dev seeds. Resumable: rerun to continue.
source "$(dirname "$0")/common.sh"
P=$T/planner-bg6k
[ -d $P ] || cp -r /work/data/t27/planner-bg $P
grep -qs "^planner: 6000 steps" $T/planner-bg6k.log || target/release/samtm-train planner \
  --data /work/data/t27x/demos --out $P --preset samtm-small --variant samtm --resume \
  --extend-to 6000 --quiet >> $T/planner-bg6k.log 2>&1
set_arg --planner $P
train rlbgh6p --head-plan-height --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbgh6p
