#!/bin/bash
# Session 35: ATM's row on probe G's demos, as the table's ATM row is run (session 29's
# rlatmh: the same head flags and labels as SAMTM's): the table's ATM planner (pl-atm, the grid
# on both views) fine-tuned 3,000 steps on probe G's demos (planner-atm), ATM's head with the
# capped ridge labels over three training seeds (atmg, atmgs1, atmgs2), the table's episodes.
# --train-only stops before the evaluations.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
export T=${DATA:-/work/data/t35g}
atm_setup
planner atm $T/demos $T/sampling-grid.json
set_arg --data $T/demos
set_arg --planner $T/planner-atm
set_arg --variant atm
for r in atmg atmgs1 atmgs2; do [ -e $T/dims-$r.json ] || cp $T/dims-atm.json $T/dims-$r.json; done
LAB=$T/ridge-labels-capped.safetensors
train atmg --head-plan-height --pseudo-labels $LAB
train atmgs1 --head-plan-height --pseudo-labels $LAB --seed 1
train atmgs2 --head-plan-height --pseudo-labels $LAB --seed 2
[ "$1" = --train-only ] && exit 0
evalt $T/atmg atmg & evalt $T/atmgs1 atmgs1; wait
evalt $T/atmgs2 atmgs2
report atmg atmgs1 atmgs2
