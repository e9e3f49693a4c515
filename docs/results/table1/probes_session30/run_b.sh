#!/bin/bash
# Session 30, probe B (dev seeds): is rlbgh's head the limit? rlbghp: the head reads every
# point's planned displacement instead of the group summary (no --head-plan-summary; 2,048
# plan inputs, for 247 scenes now rather than 5); rlbghw: a head twice as wide (head_hidden
# 512). Both with the TCP's height and the ridge labels, as rlbgh.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
DIMS=$D/policies/dims-samtm-w2-nodrop.json
python3 -c "import json,sys; d=json.load(open('$DIMS')); d.pop('head_plan_groups'); json.dump(d,open('$T/dims-rlbghp.json','w'),indent=1)"
python3 -c "import json,sys; d=json.load(open('$DIMS')); d['head_hidden']=512; json.dump(d,open('$T/dims-rlbghw.json','w'),indent=1)"
full=("${BASE[@]}")
BASE=(); for a in "${full[@]}"; do [ "$a" = --head-plan-summary ] || BASE+=("$a"); done
train rlbghp --head-plan-height --pseudo-labels $LABELS
BASE=("${full[@]}")
train rlbghw --head-plan-height --pseudo-labels $LABELS
[ "$1" = --train-only ] && exit 0
evalp rlbghp & evalp rlbghw; wait
