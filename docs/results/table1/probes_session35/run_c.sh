#!/bin/bash
# Session 35, probe C: the ridge pseudo-labels capped at the fitted demos' largest move. The
# scripted controller caps its step at 0.5 (normalised), but 10 % of the ridge labels move
# faster (p90 0.537, max 0.84 on /work/data/t34), so the heads transport the held tool faster
# than any demo (up to 0.69 in closed loop) and the tool swings further in the grasp (62-75
# deg tilt against the demos' 41-46, knock.py). Session 34's collection and planners; the
# shipped head's recipe on planner-bg (basec) and on planner-wm (wmc) with
# `ridge_labels.py --cap-translation`. Dev seeds.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session34/common.sh"
S34=$T
export T=/work/data/t35c
mkdir -p $T
LABELS=$T/ridge-labels-capped.safetensors
[ -e $LABELS ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $S34/demos --out $LABELS --score 245 --cap-translation > $T/ridge-labels.log 2>&1
for r in basec wmc; do [ -e $T/dims-$r.json ] || cp $S34/dims-samtm.json $T/dims-$r.json; done
set_arg --planner docs/results/table1/checkpoints/pl-samtm
train basec --head-plan-height --pseudo-labels $LABELS
evalp basec &
set_arg --planner $S34/planner-wm
train wmc --head-plan-height --pseudo-labels $LABELS
wait; evalp wmc
for r in basec wmc; do python3 -c "import json; s = json.load(open('$T/eval-$r/summary.json')); print('$r', s.get('successes'), s.get('episodes'))"; done
