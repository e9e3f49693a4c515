#!/bin/bash
# Session 37: the table's three rows again with 4x the policy's training steps (12,000 instead of
# 3,000, for all three methods; everything else as run_table_g.sh and run_atm_g.sh: probe G's
# demos in $T, the capped labels, planner-g / planner-atm, three training seeds, the table's
# episodes 100000-100039, horizon 150). SAMTM's seed 0 is run_steps.sh's g12k.
# BC_ONLY=1 runs BC's three seeds (36 min of training each alone; seeds 1 and 2 side by side,
# about 70 min), HEADS_ONLY=1 SAMTM's and ATM's.
# Every step skipped when its output exists; a stopped training resumes.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
set_arg --data $T/demos
heads() {
  set_arg --planner $T/planner-g; set_arg --variant samtm
  for r in g12k g12ks1 g12ks2; do [ -e $T/dims-$r.json ] || cp $T/dims-samtm.json $T/dims-$r.json; done
  train g12k --head-plan-height --pseudo-labels $LAB --steps 12000
  train g12ks1 --head-plan-height --pseudo-labels $LAB --steps 12000 --seed 1
  train g12ks2 --head-plan-height --pseudo-labels $LAB --steps 12000 --seed 2
  set_arg --planner $T/planner-atm; set_arg --variant atm
  for r in atmg12k atmg12ks1 atmg12ks2; do [ -e $T/dims-$r.json ] || cp $T/dims-atm.json $T/dims-$r.json; done
  train atmg12k --head-plan-height --pseudo-labels $LAB --steps 12000
  train atmg12ks1 --head-plan-height --pseudo-labels $LAB --steps 12000 --seed 1
  train atmg12ks2 --head-plan-height --pseudo-labels $LAB --steps 12000 --seed 2
  evalt $T/g12k g12k & evalt $T/atmg12k atmg12k; wait
  evalt $T/g12ks1 g12ks1 & evalt $T/atmg12ks1 atmg12ks1; wait
  evalt $T/g12ks2 g12ks2 & evalt $T/atmg12ks2 atmg12ks2; wait; }
bcs() { BC_STEPS=12000; bc bcg12k 0; bc bcg12ks1 1 & bc bcg12ks2 2; wait; }
if [ -n "$BC_ONLY" ]; then bcs
elif [ -n "$HEADS_ONLY" ]; then heads
else heads & bcs; wait; fi
report g12k g12ks1 g12ks2 atmg12k atmg12ks1 atmg12ks2 bcg12k bcg12ks1 bcg12ks2
