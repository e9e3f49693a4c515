#!/bin/bash
# Session 28, probe L (after run_k.sh): the table's heads on planners that saw the fixed wrist
# ground truth, on the table's own episodes (seeds 100000-100039, horizon 150), three training
# seeds each, as the table's rows: ATM on run_k.sh's planner (atmbg*), SAMTM on session 27's
# planner-bg (pbg, its seed 0, is session 27's run). BC has no tracks, so its row (0/120) stands.
source "$(dirname "$0")/common.sh"
set_arg --planner $T/planner-atm-bg
set_arg --variant atm
for s in "" s1 s2; do cp $D/policies/dims-atm-w2-nodrop.json $T/dims-atmbg$s.json; done
train atmbg & train atmbgs1 --seed 1; wait; train atmbgs2 --seed 2
set_arg --planner /work/data/t27/planner-bg
set_arg --variant samtm
train pbgs1 --seed 1 & train pbgs2 --seed 2; wait
evalt $T/atmbg atmbg & evalt $T/atmbgs1 atmbgs1 & evalt $T/atmbgs2 atmbgs2; wait
evalt /work/data/t27/pbg pbg & evalt $T/pbgs1 pbgs1 & evalt $T/pbgs2 pbgs2; wait
