#!/bin/bash
# Session 36: BC's points of the data-efficiency curve on probe G's demos (run_curve_g.sh has
# SAMTM's and ATM's): the table's BC flags at 10, 25 and 50 action-labelled demos with the
# labels refitted on those N (run_curve_g.sh makes them), seed 0, the table's episodes. Two
# trainings in parallel, then their evaluations; each step skipped when its output exists and a
# stopped training resumed.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
bc bcgn10 0 10 $T/ridge-labels-capped-n10.safetensors & bc bcgn25 0 25 $T/ridge-labels-capped-n25.safetensors; wait
bc bcgn50 0 50 $T/ridge-labels-capped-n50.safetensors
report bcg bcgn10 bcgn25 bcgn50
