#!/bin/bash
# Session 39, probe Q: probe P's demos (pushes in the last 1-3 cm of the reach) with the gripper
# held 4 steps over the reach point, still centring, before it descends (`--reach-hold 4`).
# On probe P's demos SAMTM's reach is precise, and the fingers half close (46-48 mm, under the
# 50 mm handle) before the close in most never-lifted episodes: the ensembled gripper command
# sinks to +0.05..+0.4 while the head corrects over the handle, where the demos' close comes a
# varying 5-10 steps later (the correction's length), inside the 8-step chunk. With the hold,
# the close comes at least 4 + descent + 3 steps after a correction ends, outside a chunk made
# during it. Everything else is probe P's (run_p.sh: the planner and the table's SAMTM head
# recipe on these demos; run_table_p.sh's samtm part: seeds 1-2 on the table's episodes).
#
#   bash docs/results/table1/probes_session39/run_q.sh        # DATA: /work/data/t39q
export DATA=${DATA:-/work/data/t39q} COLLECT_EXTRA="--reach-hold 4"
D=$(dirname "${BASH_SOURCE[0]}")/../probes_session38
bash $D/run_p.sh
[ "$SEED0_ONLY" = 1 ] || PART=samtm bash $D/run_table_p.sh
