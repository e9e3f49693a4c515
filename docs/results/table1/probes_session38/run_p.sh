#!/bin/bash
# Session 38, probe P: probe G's demos with corrections where the heads' reaches fail. On
# the table's episodes SAMTM's never-lifted episodes (13 of 40, seed 0) close with a finger on
# the handle, 20-47 mm off across it, after a reach that follows the tool's position with a
# slope of 0.80 in y (probes_session38/slope.py); the demos never show the gripper off its way
# near the tool, so neither the planner nor the head has seen a correction there. Session 33's
# pushes (3-15 cm before the reach point, at the controller's speed cap) did not help; here
# two pushes of ~25-30 mm (`--push-size 0.1` over 2 steps, the controller pushing back) come in
# the last 1-3 cm of the reach, 5 cm above the grasp, where the wrist camera sees the handle,
# and the controller centres the gripper before it descends (demos about 8 steps longer).
# Everything else is probe G's: 250 demos, capped ridge labels, the SAMTM planner fine-tuned
# 3,000 steps from pl-samtm with the protocol's sampling (planner-p), the table's SAMTM head
# recipe (p); evaluated on the dev seeds and the table's episodes.
#
#   bash docs/results/table1/probes_session38/run_p.sh        # DATA: /work/data/t38p
# COLLECT_EXTRA adds collect flags (session 39's probe Q: --reach-hold); PUSH_FLAGS replaces the
# pushes' flags (session 40's probe H: empty, no pushes).
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t38p}
mkdir -p $T
[ -e $T/dims-samtm.json ] || cp $S34/dims-samtm.json $T/
collect_labelled --points-per-body 1024 --grasp-offset 0.04 --grasp-hold 3 \
  ${PUSH_FLAGS---pushes 2 --push-size 0.1 --push-range 0.01,0.03} $COLLECT_EXTRA
CAPPED=$T/ridge-labels-capped.safetensors
[ -e $CAPPED ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $T/demos --out $CAPPED --score 245 --cap-translation > $T/ridge-labels-capped.log 2>&1
planner p $T/demos /work/data/t35/sampling-protocol.json
[ -e $T/dims-p.json ] || cp $T/dims-samtm.json $T/dims-p.json
set_arg --planner $T/planner-p
train p --head-plan-height --pseudo-labels $CAPPED
evalp p & evalt $T/p p; wait
REPORT=dev report p
report p
