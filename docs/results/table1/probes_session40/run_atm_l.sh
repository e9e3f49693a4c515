#!/bin/bash
# Session 40: ATM's row with probe L's planner budget (run_l.sh): the table's ATM planner on
# probe G's demos (planner-atm, 3,000 steps from pl-atm) fine-tuned PLANNER_STEPS more (6,000;
# the same warm restart at lr 5e-4) as planner-atml, ATM's head recipe on its tracks (session
# 35's run_atm_g.sh) over three training seeds (atmgl, atmgls1, atmgls2), the table's
# episodes. Every step is skipped when its output exists:
#   bash docs/results/table1/probes_session40/run_atm_l.sh
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t35g}
atm_setup
set_pl --init $T/planner-atm; set_pl --steps ${PLANNER_STEPS:-6000}
planner atml $T/demos $T/sampling-grid.json
grep "motion predicted" $T/planner-atml.log
set_arg --data $T/demos
set_arg --planner $T/planner-atml
set_arg --variant atm
for r in atmgl atmgls1 atmgls2; do [ -e $T/dims-$r.json ] || cp $T/dims-atm.json $T/dims-$r.json; done
LAB=$T/ridge-labels-capped.safetensors
train atmgl --head-plan-height --pseudo-labels $LAB
train atmgls1 --head-plan-height --pseudo-labels $LAB --seed 1
train atmgls2 --head-plan-height --pseudo-labels $LAB --seed 2
evalt $T/atmgl atmgl & evalt $T/atmgls1 atmgls1; wait
evalt $T/atmgls2 atmgls2
report atmg atmgs1 atmgs2 atmgl atmgls1 atmgls2
