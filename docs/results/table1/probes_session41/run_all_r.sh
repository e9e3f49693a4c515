#!/bin/bash
# Session 41's Table 1 in one resumable command (each step skipped when its output exists, so a
# stopped run continues where it stopped):
#
#   bash docs/results/table1/probes_session41/run_all_r.sh [DATA]    # DATA: /work/data/t39q
#
# 1. probe Q's 250 demos (`collect --points-per-body 1024 --grasp-offset 0.04 --grasp-hold 3
#    --pushes 2 --push-size 0.1 --push-range 0.01,0.03 --reach-hold 4`, seeds from 0; 14 min
#    with 2 collectors) and the SAMTM planner (checkpoints/pl-samtm's planner fine-tuned 3,000
#    steps on these videos with the protocol's sampling: planner-p, 10 min);
# 2. run_r.sh: the perspective ridge labels of the 245 videos, SAMTM's heads r, rs1, rs2 and
#    their evaluations on the table's episodes;
# 3. run_table_r.sh: the ATM planner (checkpoints/pl-atm's, fine-tuned 3,000 steps), ATM's
#    heads and BC's over three seeds, their evaluations;
# 4. sanity 1 on these demos (replay_check.py), sanity 2 (probes_session40/run_q247.sh: SAMTM
#    on 247 demos' recorded actions, three seeds), the rollout strips (strips_r.sh), the
#    shipped checkpoint on 10 other seeds (200000-200009) and the table (r_table.py: r_table.md,
#    r_table.json, episodes_r/, r_success.png in docs/results/table1/).
# About 3.5 hours from nothing on 2 cores. The helpers (probes_session34/common.sh) also make
# session 34's collection in /work/data/t34 and /work/data/t35's protocol sampling file.
set -e
cd "$(dirname "${BASH_SOURCE[0]}")/../../../.."
export DATA=${1:-/work/data/t39q}
S41=docs/results/table1/probes_session41
(
  source docs/results/table1/probes_session35/common.sh
  export T=$DATA
  mkdir -p $T
  [ -e $T/dims-samtm.json ] || cp $S34/dims-samtm.json $T/
  collect_labelled --points-per-body 1024 --grasp-offset 0.04 --grasp-hold 3 \
    --pushes 2 --push-size 0.1 --push-range 0.01,0.03 --reach-hold 4
  planner p $T/demos /work/data/t35/sampling-protocol.json
)
bash $S41/run_r.sh
bash $S41/run_table_r.sh
[ -s $DATA/replay.txt ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/replay_check.py \
  $DATA/demos/*.safetensors --max-error 0.01 > $DATA/replay.txt.tmp 2> $DATA/replay.err || true
[ -e $DATA/replay.txt.tmp ] && mv $DATA/replay.txt.tmp $DATA/replay.txt
echo "sanity 1: $(grep -c 'replay success True' $DATA/replay.txt) of $(grep -c '' $DATA/replay.txt) demos succeed replayed"
SEEDS=1 bash docs/results/table1/probes_session40/run_q247.sh
bash $S41/strips_r.sh
bash $S41/rerun_r.sh
T=$DATA ~/.cache/samtm/venv/bin/python $S41/r_table.py
