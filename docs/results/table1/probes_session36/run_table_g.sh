#!/bin/bash
# Session 36: the table's three rows on probe G's demos (session 35: `collect --grasp-offset 0.04
# --grasp-hold 3 --points-per-body 1024`, seeds 0-347, in $T = /work/data/t35g), on the
# protocol's sampling, three training seeds each, the table's episodes (100000-100039,
# horizon 150):
# - SAMTM: planner-g (planner-bg fine-tuned on these videos with the protocol's sampling: masks
#   on the external view, the grid on the wrist view), the shipped head's recipe with the capped
#   ridge labels (g from run_g.sh, gs1, gs2 here).
# - ATM: run_atm_g.sh (atmg, atmgs1, atmgs2), already run in session 35.
# - BC: the table's BC flags with the same capped labels (common.sh's bc: bcg, bcgs1, bcgs2).
# Every step is skipped when its output exists; BC_ONLY=1 or SAMTM_ONLY=1 runs one half.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
samtm() {
  set_arg --data $T/demos
  set_arg --planner $T/planner-g
  for r in gs1 gs2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
  train gs1 --head-plan-height --pseudo-labels $LAB --seed 1
  train gs2 --head-plan-height --pseudo-labels $LAB --seed 2
  evalt $T/g g; evalt $T/gs1 gs1; evalt $T/gs2 gs2; }
if [ -n "$BC_ONLY" ]; then bc bcg 0 & bc bcgs1 1; wait; bc bcgs2 2
elif [ -n "$SAMTM_ONLY" ]; then samtm
else samtm & bc bcg 0 & bc bcgs1 1; wait; bc bcgs2 2; fi
report g gs1 gs2 bcg bcgs1 bcgs2
