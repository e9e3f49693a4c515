#!/bin/bash
# Session 37: the scripted expert on the table's seeds (100000-100039) and the development
# seeds (300000-300039), with the table's collection flags and no actions stored (each solved
# seed leaves an episode file, each failed one a line in failed.jsonl; 4 min per 40 alone),
# then oracle.py's split of every table run by the expert's outcome. Skipped where done.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
S37=docs/results/table1/probes_session37
for s in 100000:oracle-table 300000:oracle-dev; do
  [ -e $T/${s#*:}/failed.jsonl ] || integrations/maniskill/collect --task PullCubeTool-v1 \
    --num 40 --seed-start ${s%:*} --max-seeds 40 --out $T/${s#*:} --grasp-offset 0.04 \
    --grasp-hold 3 --no-actions > $T/${s#*:}.log 2>&1
done
python3 $S37/oracle.py $T/oracle-table $(for r in g gs1 gs2 g12k g12ks1 g12ks2 g247 g247s1 g247s2 gw gws1 gws2 \
  atmg atmgs1 atmgs2 atmg12k atmg12ks1 atmg12ks2 atmg247 bcg bcgs1 bcgs2 bcg12k bcg247; do
  [ -e $T/table-$r/summary.json ] && echo $T/table-$r; done) > $S37/oracle_table.txt
python3 $S37/oracle.py $T/oracle-dev $(for r in g gu g12k gw; do
  [ -e $T/eval-$r/summary.json ] && echo $T/eval-$r; done) > $S37/oracle_dev.txt
cat $S37/oracle_table.txt $S37/oracle_dev.txt
