#!/bin/bash
# Session 38, probe PF: probe P's SAMTM head (run_p.sh) with the finger widths shown to it
# (the table's recipe hides them, `--hide-proprio-group 1`, because in the demos the widths
# follow the gripper command a step later and a policy can copy them). On probe P's demos the
# never-lifted episodes half-close the fingers over the handle and reopen after a close
# (half_close.py): a head that sees whether its fingers are open or have closed on the handle
# might hold them. Seed 0, dev seeds and the table's episodes.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t38p}
set_arg --data $T/demos
set_arg --planner $T/planner-p
for ((i = 0; i < ${#BASE[@]}; i++)); do  # drop --hide-proprio-group 1 from the table's flags
  [ "${BASE[i]}" = --hide-proprio-group ] && { unset 'BASE[i]' 'BASE[i+1]'; }
done
BASE=("${BASE[@]}")
[ -e $T/dims-pf.json ] || cp $T/dims-samtm.json $T/dims-pf.json
train pf --head-plan-height --pseudo-labels $T/ridge-labels-capped.safetensors
evalp pf & evalt $T/pf pf; wait
REPORT=dev report pf
report pf
