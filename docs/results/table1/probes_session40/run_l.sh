#!/bin/bash
# Session 40, probe L: the table's SAMTM recipe on probe G's demos (/work/data/t35g) with its
# planner trained longer. planner-g is a 3,000-step fine-tune (10 min) that predicts 88 % of the
# gripper's mean motion on held-out videos (tool 91 %, cube 92 %); the heads' reach follows the
# tool with a slope of 0.80 across the handle (session 38), and most of the table's failures are
# closes beside the handle (44 of 56 never lift the tool). planner-gl: planner-g fine-tuned
# PLANNER_STEPS more (6,000; the same warm restart at lr 5e-4), then the same head on its
# tracks: seed 0 on the dev seeds and the table's episodes, seeds 1-2 with SEEDS=1.
# Every step is skipped when its output exists:
#   bash docs/results/table1/probes_session40/run_l.sh
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_pl --init $T/planner-g; set_pl --steps ${PLANNER_STEPS:-6000}
planner gl $T/demos /work/data/t35/sampling-protocol.json
grep "motion predicted" $T/planner-gl.log
set_arg --data $T/demos
set_arg --planner $T/planner-gl
for r in gl gls1 gls2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
train gl --head-plan-height --pseudo-labels $LAB
evalp gl & evalt $T/gl gl; wait
if [ -n "$SEEDS" ]; then
  train gls1 --head-plan-height --pseudo-labels $LAB --seed 1
  train gls2 --head-plan-height --pseudo-labels $LAB --seed 2
  evalt $T/gls1 gls1 & evalt $T/gls2 gls2; wait
fi
REPORT=dev report g gl
report g gs1 gs2 gl gls1 gls2
