#!/bin/bash
# Session 29, probe T (after run_r.sh): the ridge labels on the table's seeds for all three
# methods, the same labels for each (the labeller reads the videos' tracks of the simulator's
# masks, the same for every method; what differs is the policy's input, as in the table):
# SAMTM with the TCP's height (rlbgh, dev 18/31 at the time of writing) over three training
# seeds; ATM's table head on session 28's planner on the fixed ground truth (rlatm); BC with
# the table's BC flags (rlbc; trains its image encoder: about 30 min).
source "$(dirname "$0")/common.sh"
P28=/work/data/t28
bc() {  # BC with the table's flags (table1.py's policy stage for variant bc) and the labels
  grep -qs "^wrote checkpoint" $T/policy-rlbc.log || target/release/samtm-train policy \
    --data /work/data/t27x/demos --planner $D/planners/bc-stub --out $T/rlbc --variant bc \
    --demos 5 --val-episodes 3 --dims $D/policies/dims-bc-stub-w2-nodrop.json --steps 3000 \
    --batch 16 --window 2 --lr 0.002 --warmup 50 --val-every 250 --checkpoint-every 50 \
    --max-val-windows 256 --quiet --hide-proprio-group 1 --min-action-std 0.1 --head-proprio \
    --head-track-norm --no-augment --pseudo-labels $LABELS > $T/policy-rlbc.log 2>&1; }
bc & bc_pid=$!
set_arg --planner /work/data/t27/planner-bg
train rlbghs1 --head-plan-height --pseudo-labels $LABELS --seed 1 & s1=$!
train rlbghs2 --head-plan-height --pseudo-labels $LABELS --seed 2; wait $s1
set_arg --planner $P28/planner-atm-bg
set_arg --variant atm
cp $D/policies/dims-atm-w2-nodrop.json $T/dims-rlatm.json
train rlatm --pseudo-labels $LABELS & atm=$!
evals=()
for r in rlbgh rlbghs1 rlbghs2; do evalt $T/$r $r & evals+=($!); done
wait "${evals[@]}" $atm
evalt $T/rlatm rlatm & atm_eval=$!
wait $bc_pid
evalt $T/rlbc rlbc
wait $atm_eval
