#!/bin/bash
# Session 35: probe GW's head over three training seeds (gw, gws1, gws2) on the table's
# episodes (seeds 100000-100039, horizon 150), as the table's rows are run; after run_gw.sh.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
export T=${DATA:-/work/data/t35g}
set_arg --data $T/demos
set_arg --planner $T/planner-gw
for r in gws1 gws2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
train gws1 --head-plan-height --pseudo-labels $T/ridge-labels-capped.safetensors --seed 1
train gws2 --head-plan-height --pseudo-labels $T/ridge-labels-capped.safetensors --seed 2
[ "$1" = --train-only ] && exit 0
evalt $T/gw gw & evalt $T/gws1 gws1; wait
evalt $T/gws2 gws2
report gw gws1 gws2
