#!/bin/bash
# Session 37: sanity step 2 on probe G's demos (the table's demos, $T = /work/data/t35g): the
# three methods with the table's recipes (planners, flags, steps, dims, seed 0) trained on the
# recorded actions of 247 of the 250 demos (the 3 others validate; no pseudo-labels left), the
# table's episodes (100000-100039, horizon 150); SAMTM also with training seeds 1 and 2 (g247s1,
# g247s2), where the protocol's head stands with every demo's actions. Each step skipped when
# its output exists.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_arg --data $T/demos
set_arg --demos 247
set_arg --planner $T/planner-g; set_arg --variant samtm
[ -e $T/dims-g247.json ] || cp $T/dims-samtm.json $T/dims-g247.json
for r in g247s1 g247s2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
train g247 --head-plan-height
train g247s1 --head-plan-height --seed 1
train g247s2 --head-plan-height --seed 2
set_arg --planner $T/planner-atm; set_arg --variant atm
[ -e $T/dims-atmg247.json ] || cp $T/dims-atm.json $T/dims-atmg247.json
train atmg247 --head-plan-height
bc bcg247 0 247 none &
evalt $T/g247 g247; evalt $T/atmg247 atmg247; wait
evalt $T/g247s1 g247s1 & evalt $T/g247s2 g247s2; wait
report g g247 g247s1 g247s2 atmg atmg247 bcg bcg247
