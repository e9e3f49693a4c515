#!/bin/bash
# Session 41, diagnosis (off the protocol), after run_hybrid.sh and run_hybrid_phase.sh: the
# same two hybrids with training seed 1 (rts1: the recorded translation on all steps; rtrs1: in
# the reach only), beside rs1 (the perspective labels, 23/40) and p247s1 (sanity 2, 35/40).
#   bash docs/results/table1/probes_session41/run_hybrid_s1.sh      # DATA: /work/data/t39q
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_arg --data $T/demos; set_arg --planner $T/planner-p
for run in rts1 rtrs1; do [ -e $T/dims-$run.json ] || cp $T/dims-samtm.json $T/dims-$run.json; done
train rts1 --head-plan-height --pseudo-labels $T/labels-persp-rec-translation.safetensors --seed 1 &
train rtrs1 --head-plan-height --pseudo-labels $T/labels-persp-rec-translation-reach.safetensors --seed 1; wait
evalt $T/rts1 rts1 & evalt $T/rtrs1 rtrs1; wait
report rs1 p247s1 rts1 rtrs1
~/.cache/samtm/venv/bin/python docs/results/table1/probes_session39/grip.py $T/table-rs1 $T/table-rts1 $T/table-rtrs1
