#!/bin/bash
# Session 29, probe S: the ceiling of the pseudo-label path: the same head on the bg planner
# trained on 245 demos' recorded actions (--demos 245: what perfect labels would give; not the
# table's protocol), dev seeds. Session 25's SAMTM-245 on the old planner: 20/40 (table seeds).
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
set_arg --demos 245
train true245bg
[ "$1" = --train-only ] && exit 0
evalp true245bg
