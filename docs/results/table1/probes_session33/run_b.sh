#!/bin/bash
# Session 33, probe B: demos whose reach is level first, then straight down (collect
# --level-reach), so that the TCP's height no longer tells how far the reach has come in the
# plane: the 250 seeds collected again (2 collectors), ridge labels refitted on the first 5,
# planner-bg fine-tuned 3,000 steps on the new videos, the rlbgh head on it (lv). Dev seeds.
source "$(dirname "$0")/common.sh"
export T=/work/data/t33l
mkdir -p $T/logs
C=(integrations/maniskill/collect --task PullCubeTool-v1 --out $T/demos --level-reach)
if [ ! -e $T/logs/collected ]; then
  "${C[@]}" --num 125 --seed-start 0 --max-seeds 192 > $T/logs/collect-0.log 2>&1 &
  "${C[@]}" --num 125 --seed-start 192 --max-seeds 192 > $T/logs/collect-1.log 2>&1 &
  wait
  "${C[@]}" --num 250 > $T/logs/collect.log 2>&1 && touch $T/logs/collected
fi
set_arg --data $T/demos
LABELS=$T/ridge-labels.safetensors
[ -e $LABELS ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $T/demos --out $LABELS --score 245 > $T/ridge-labels.log 2>&1
planner level $T/demos
set_arg --planner $T/planner-level
train lv --head-plan-height --pseudo-labels $LABELS
evalp lv
