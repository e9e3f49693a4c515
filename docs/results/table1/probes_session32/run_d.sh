#!/bin/bash
# Session 32, probe D: rlbgh (session 29's SAMTM) with action chunks of 4 and 16 instead of 8
# (the policy dims' "chunk"; the ensembling as the table's, m = 0.01, period 1). Dev seeds.
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
for k in 4 16; do
  [ -e $T/dims-rlbghk$k.json ] || python3 -c "import json,sys; c=json.load(open(sys.argv[1])); c['chunk']=int(sys.argv[3]); json.dump(c, open(sys.argv[2], 'w'), indent=1)" \
    /work/data/t25/policies/dims-samtm-w2-nodrop.json $T/dims-rlbghk$k.json $k
  train rlbghk$k --head-plan-height --pseudo-labels $LABELS
done
evalp rlbghk4 & evalp rlbghk16; wait
