#!/bin/bash
# Session 28, probe O (after run_n.sh): plbgh (pseudo-labels, bg planner, the TCP's height in
# the head) with training seeds 0, 1, 2 on the table's episodes (seeds 100000-100039), against
# session 27's plbg there (11/120).
source "$(dirname "$0")/common.sh"
set_arg --planner /work/data/t27/planner-bg
train plbghs1 --head-plan-height --pseudo-labels /work/data/t27/idmbg --seed 1 &
train plbghs2 --head-plan-height --pseudo-labels /work/data/t27/idmbg --seed 2; wait
evalt $T/plbgh plbgh & evalt $T/plbghs1 plbghs1 & evalt $T/plbghs2 plbghs2; wait
