#!/bin/bash
# Session 36's Table 1 in one resumable command (each step skipped when its output exists, so a
# stopped run continues where it stopped):
#
#   bash docs/results/table1/probes_session36/run_all.sh [DATA]    # DATA: /work/data/t35g
#
# 1. run_g.sh: the 250 demos (`collect --grasp-offset 0.04 --grasp-hold 3 --points-per-body
#    1024`, seeds from 0), the ridge labels (capped), the SAMTM planner (planner-bg, i.e.
#    checkpoints/pl-samtm's planner, fine-tuned 3,000 steps: planner-g), SAMTM's seed-0 head
#    (g) and its dev-seed evaluation;
# 2. run_atm_g.sh: the ATM planner (checkpoints/pl-atm's, fine-tuned 3,000 steps) and ATM's
#    heads over three seeds, evaluated on the table's episodes;
# 3. run_table_g.sh: SAMTM's seeds 1 and 2, BC's three seeds, their evaluations;
# 4. the GW row (off the protocol) where session 34's planner-wm is there: run_gw.sh, run_gwt.sh;
# 5. sanity 1 on these demos (replay_check.py), the rollout strips (strips.sh) and the table
#    (g_table.py: g_table.md/.json, episodes_g/, g_success.png in docs/results/table1/);
# 6. the data-efficiency curve (run_curve_g.sh, run_curve_bc_g.sh, curve_g.py);
# 7. session 37: sanity 2 on these demos (probes_session37/run_sanity2_g.sh, tables.py s2g,
#    served_vs_recorded.sh) and the scripted expert on the table's seeds (run_oracle.sh).
# About 4 hours from nothing on 2 cores for steps 1-5, 2 more for the curve, 45 min for step 7.
# (Session 37's 12,000-step table, run_table_12k.sh, is not part of it.)
# The helpers they source (probes_session34/common.sh) also make session 34's collection in
# /work/data/t34 (13 min with 2 collectors) and a folder /work/data/t35 for the protocol's
# sampling file; session 34's planner-wm (GW only) comes from probes_session34/run_w.sh.
set -e
cd "$(dirname "${BASH_SOURCE[0]}")/../../../.."
export DATA=${1:-/work/data/t35g}
S35=docs/results/table1/probes_session35
S36=docs/results/table1/probes_session36
bash $S35/run_g.sh
bash $S35/run_atm_g.sh
bash $S36/run_table_g.sh
if [ -e /work/data/t34/planner-wm/planner.safetensors ]; then bash $S35/run_gw.sh; bash $S35/run_gwt.sh
else echo "GW row skipped: /work/data/t34/planner-wm is not there (probes_session34/run_w.sh)"; fi
[ -s $DATA/replay.txt ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/replay_check.py \
  $DATA/demos/*.safetensors --max-error 0.01 > $DATA/replay.txt.tmp 2> $DATA/replay.err || true
[ -e $DATA/replay.txt.tmp ] && mv $DATA/replay.txt.tmp $DATA/replay.txt
echo "sanity 1: $(grep -c 'replay success True' $DATA/replay.txt) of $(grep -c '' $DATA/replay.txt) demos succeed replayed"
bash $S36/strips.sh
T=$DATA ~/.cache/samtm/venv/bin/python $S36/g_table.py
bash $S36/run_curve_g.sh
bash $S36/run_curve_bc_g.sh
T=$DATA ~/.cache/samtm/venv/bin/python $S36/curve_g.py
S37=docs/results/table1/probes_session37
bash $S37/run_sanity2_g.sh
T=$DATA ~/.cache/samtm/venv/bin/python $S37/tables.py s2g
bash $S37/served_vs_recorded.sh > $S37/served_vs_recorded.txt
bash $S37/run_oracle.sh
