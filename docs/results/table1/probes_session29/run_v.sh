#!/bin/bash
# Session 29, probe V: ATM's head with the same flags as the SAMTM row of run_t.sh (rlbgh:
# the TCP's height read, --head-plan-height), on session 28's ATM planner and the ridge
# labels: rlatmh, three training seeds, the table's seeds (run_t.sh's rlatm is without it).
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t28/planner-atm-bg
set_arg --variant atm
for r in rlatmh rlatmhs1 rlatmhs2; do cp $D/policies/dims-atm-w2-nodrop.json $T/dims-$r.json; done
train rlatmh --head-plan-height --pseudo-labels $LABELS
[ "$1" = --first ] && exit 0
train rlatmhs1 --head-plan-height --pseudo-labels $LABELS --seed 1 & s1=$!
train rlatmhs2 --head-plan-height --pseudo-labels $LABELS --seed 2; wait $s1
[ "$1" = --train-only ] && exit 0
evalt $T/rlatmh rlatmh & evalt $T/rlatmhs1 rlatmhs1 & evalt $T/rlatmhs2 rlatmhs2; wait
