#!/bin/bash
# Shared by session 36's drivers: session 35's helpers (train, evalt, set_arg, BASE), runs in
# $T = $DATA (default /work/data/t35g, probe G's demos), and BC with the table's BC flags
# (session 29's rlbc, probes_session29/run_t.sh: tracks zeroed, its image encoder trained, 9 min
# per seed alone) with its dimensions and unused planner stub from the table's BC checkpoint
# (checkpoints/pl-bc; BC never runs the planner).
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t35g}
LAB=$T/ridge-labels-capped.safetensors
BC=docs/results/table1/checkpoints/pl-bc
[ -e $T/dims-bc.json ] || python3 -c "
import json; json.dump(json.load(open('$BC/config.json'))['policy'], open('$T/dims-bc.json', 'w'), indent=1)"
bc() {  # bc NAME SEED [DEMOS LABELS]: train (or resume) BC, then evaluate it on the table's
  # episodes; LABELS none: no pseudo-labels (every training episode's recorded actions);
  # BC_STEPS: training steps (3,000)
  grep -qs "^wrote checkpoint" $T/policy-$1.log || target/release/samtm-train policy \
    --data $T/demos --planner $BC --out $T/$1 --variant bc \
    --demos ${3:-5} --val-episodes 3 --dims $T/dims-bc.json --steps ${BC_STEPS:-3000} \
    --batch 16 --window 2 --lr 0.002 --warmup 50 --val-every 250 --checkpoint-every 50 \
    --max-val-windows 256 --quiet --hide-proprio-group 1 --min-action-std 0.1 --head-proprio \
    --head-track-norm --no-augment $([ "$4" = none ] || echo --pseudo-labels ${4:-$LAB}) --seed $2 \
    $([ -d $T/$1/training ] && echo --resume) > $T/policy-$1.log 2>&1
  evalt $T/$1 $1; }
