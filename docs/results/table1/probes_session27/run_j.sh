#!/bin/bash
# Session 27, probe J: the inverse model (--oracle-tracks, 6,000 steps, no plan noise: probe
# G's idm0s6) on the re-collected demos, whose wrist background is tracked, scored on the
# held-out demos' true tracks as idm0s6 was; then pseudo-labels from it for the table's head on
# the bg planner (plbg), dev seeds 300000-300039.
export T=/work/data/t27
source "$(dirname "$0")/../probes_session26/common.sh"
set_arg() {  # set_arg KEY VALUE: BASE with KEY's value replaced
  local i
  for ((i = 0; i < ${#BASE[@]}; i++)); do
    [ "${BASE[i]}" = "$1" ] && BASE[i + 1]=$2
  done
}
set_arg --data /work/data/t27x/demos
set_arg --planner $T/planner-bg
set_arg --head-plan-noise 0
train idmbg --oracle-tracks --steps 6000
set_arg --head-plan-noise 0.3
train plbg --pseudo-labels $T/idmbg
evalp plbg
# Two more training seeds of plbg (its spread, as session 26's h1024s1/s2).
train plbgs1 --pseudo-labels $T/idmbg --seed 1 & train plbgs2 --pseudo-labels $T/idmbg --seed 2; wait
evalp plbgs1 & evalp plbgs2; wait
