#!/bin/bash
# Session 40, probe H: probe G's demos with the gripper held 4 steps over the reach point before
# the descent (`--reach-hold 4`), without probe P's and Q's pushes. On the table's episodes
# most of probe G's SAMTM failures (44 of 56, seeds 0-2) close with a finger on the handle: the
# head reaches along a straight diagonal, already descending, and in 27 of the 44 brakes late
# across the handle and overshoots it in y (the rest stop short); both land on the handle 34-35
# mm up and close there (reach_overshoot.py -> reach_overshoot_g.txt). The demos reach the point
# 5 cm above the grasp within 1 cm and descend at once; a hold there gives a late brake steps to
# come back before the descent. Probe Q had
# the hold with pushes and a precise reach, and a gripper that hesitated; here the timing of
# the close is as deterministic as probe G's. Everything else is probe P's drivers (run_p.sh,
# run_table_p.sh's samtm part: planner, the table's SAMTM head recipe, seeds 0-2, dev and the
# table's episodes). Session 40 ran seed 0 only (SEED0_ONLY=1 stops there).
#
#   bash docs/results/table1/probes_session40/run_h.sh        # DATA: /work/data/t40h
export DATA=${DATA:-/work/data/t40h} COLLECT_EXTRA="--reach-hold 4" PUSH_FLAGS=""
D=$(dirname "${BASH_SOURCE[0]}")/../probes_session38
bash $D/run_p.sh
[ "$SEED0_ONLY" = 1 ] || PART=samtm bash $D/run_table_p.sh
