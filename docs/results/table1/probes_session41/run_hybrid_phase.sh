#!/bin/bash
# Session 41, diagnosis (off the protocol), after run_hybrid.sh: which phase's translation
# labels cost the grip. Probe R's labels with the recorded translation put back only in the
# reach (before the recorded first close: rtr) or only from the close on (rta), seed 0, the
# table's episodes, beside r, rt (all steps) and p247.
#   bash docs/results/table1/probes_session41/run_hybrid_phase.sh      # DATA: /work/data/t39q
export DATA=${DATA:-/work/data/t39q}
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
RLAB=$T/ridge-labels-persp-capped.safetensors
set_arg --data $T/demos; set_arg --planner $T/planner-p
for ph in reach after; do
  run=rt${ph:0:1} lab=$T/labels-persp-rec-translation-$ph.safetensors
  [ -e $lab ] || ~/.cache/samtm/venv/bin/python docs/results/table1/probes_session41/hybrid_labels.py \
    $RLAB $T/demos $lab 0,1,2 $ph
  [ -e $T/dims-$run.json ] || cp $T/dims-samtm.json $T/dims-$run.json
  train $run --head-plan-height --pseudo-labels $lab
done
evalt $T/rtr rtr & evalt $T/rta rta; wait
report r p247 rt rtr rta
~/.cache/samtm/venv/bin/python docs/results/table1/probes_session39/grip.py $T/table-r $T/table-rt $T/table-rtr $T/table-rta
