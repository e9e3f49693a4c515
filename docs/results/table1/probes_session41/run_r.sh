#!/bin/bash
# Session 41, probe R: probe Q's demos (session 39's run_q.sh: /work/data/t39q, pushes in the
# last 1-3 cm of the reach, a 4-step hold over the reach point) and planner (planner-p), with
# the 245 videos labelled by `ridge_labels.py --features perspective` (each group's motion also
# over its spread, its inverse depth; three horizon sets averaged) instead of the centroid
# features: labels' MSE 0.0121 -> 0.0047 on these demos (reach 0.0205 -> 0.0078). On probe Q's
# demos the recorded actions of 247 demos give 88/120 and the old labels 45/120 (session 40),
# so the labels are where the loss is. The table's SAMTM head recipe (run_p.sh's p), seeds 0-2,
# the table's episodes; capped as the protocol's labels. Every step skips when its output exists.
#   bash docs/results/table1/probes_session41/run_r.sh        # SEEDS=0: seed 0 only
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
RLAB=$T/ridge-labels-persp-capped.safetensors
[ -e $RLAB ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $T/demos --out $RLAB --score 245 --cap-translation --features perspective \
  > $T/ridge-labels-persp-capped.log 2>&1
tail -1 $T/ridge-labels-persp-capped.log
set_arg --data $T/demos; set_arg --planner $T/planner-p
for r in r rs1 rs2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
train r --head-plan-height --pseudo-labels $RLAB
if [ "$SEEDS" = 0 ]; then evalt $T/r r; report p r; exit; fi
train rs1 --head-plan-height --pseudo-labels $RLAB --seed 1 &
evalt $T/r r; wait
train rs2 --head-plan-height --pseudo-labels $RLAB --seed 2 &
evalt $T/rs1 rs1; wait
evalt $T/rs2 rs2
report p ps1 ps2 r rs1 rs2
