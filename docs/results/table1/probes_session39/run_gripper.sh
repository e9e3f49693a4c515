#!/bin/bash
# Session 39: SAMTM heads evaluated with other gripper executions (`evaluate --gripper`,
# eval/gripper.py): probe Q's heads (run_q.sh, /work/data/t39q) and the table's heads on probe G's
# demos (/work/data/t35g: g, gs1, gs2). Every run is skipped when its summary exists.
#   bash docs/results/table1/probes_session39/run_gripper.sh
Q=${DATA:-/work/data/t39q} G=/work/data/t35g
ev() {  # ev CKPT OUT SEED_START [evaluate flags...]: 40 episodes, horizon 150
  local ck=$1 out=$2 start=$3; shift 3
  [ -e $out/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service integrations/maniskill/evaluate \
    --task PullCubeTool-v1 --episodes 40 --seed-start $start --checkpoint $ck --out $out --max-steps 150 \
    --no-strip "$@" > $out.log 2>&1; }
# The table's episodes (100000-100039): by the command's sign, and latched at -0.5 / +0.5.
for r in p ps1 ps2; do ev $Q/$r $Q/tableb-$r 100000 --gripper binary; done
ev $Q/p $Q/tablel-p 100000 --gripper latch
ev $G/g $G/tablel-g 100000 --gripper latch
# The dev seeds (300000-300039): a latch that closes on a smaller dip (-0.2) and opens at +0.5,
# against the served command's eval-p / eval-g.
ev $Q/p $Q/evall2-p 300000 --gripper latch --latch=-0.2,0.5 &
ev $G/g $G/evall2-g 300000 --gripper latch --latch=-0.2,0.5; wait
# That latch on the table's episodes, probe Q's three seeds (dev: Q 29/40 against 26, G 18 against 18).
ev $Q/p $Q/tablel2-p 100000 --gripper latch --latch=-0.2,0.5 &
ev $Q/ps1 $Q/tablel2-ps1 100000 --gripper latch --latch=-0.2,0.5 &
ev $Q/ps2 $Q/tablel2-ps2 100000 --gripper latch --latch=-0.2,0.5; wait
# And on the table's own heads (probe G's demos, seeds 0-2).
ev $G/g $G/tablel2-g 100000 --gripper latch --latch=-0.2,0.5 &
ev $G/gs1 $G/tablel2-gs1 100000 --gripper latch --latch=-0.2,0.5 &
ev $G/gs2 $G/tablel2-gs2 100000 --gripper latch --latch=-0.2,0.5; wait
for d in $Q/table-p $Q/table-ps1 $Q/table-ps2 $Q/tableb-p $Q/tableb-ps1 $Q/tableb-ps2 $Q/tablel-p \
    $Q/tablel2-p $Q/tablel2-ps1 $Q/tablel2-ps2 $G/tablel2-g $G/tablel2-gs1 $G/tablel2-gs2 $G/table-g $G/tablel-g $Q/eval-p $Q/evall2-p \
    $G/eval-g $G/evall2-g; do
  python3 -c "import json; s = json.load(open('$d/summary.json')); print('$d', s['successes'], s['episodes'])" 2>/dev/null || echo "$d not run"
done
