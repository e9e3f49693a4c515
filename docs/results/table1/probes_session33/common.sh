#!/bin/bash
# Shared by session 33's drivers: session 29's helpers (train / evalp on dev seeds / evalt on
# the table's seeds, the table's SAMTM flags in BASE) on the demos collected with lateral
# pushes during the reach (collect --pushes 2 --push-size 0.04), runs in $T.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session29/common.sh"
export T=/work/data/t33
mkdir -p $T
set_arg --data $T/demos
# The ridge inverse model's labels for the pushed collection (fitted on its first 5 demos).
LABELS=$T/ridge-labels.safetensors
[ -e $LABELS ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos $T/demos --out $LABELS --score 245 > $T/ridge-labels.log 2>&1
# Session 27's planner fine-tuning recipe (3,000 steps, warm restart at lr 5e-4) from its
# planner-bg, on DATA: planner NAME DATA.
PL=(--preset samtm-small --variant samtm --dims docs/results/table1/planner_wide_noreg.json
  --no-augment --init /work/data/t27/planner-bg --steps 3000 --batch 32 --lr 5e-4 --warmup 100
  --val-every 500 --checkpoint-every 100 --max-val-samples 256 --quiet)
planner() { name=$1 data=$2; out=$T/planner-$name
  [ -e $out/planner.safetensors ] && grep -qs "^wrote" $T/planner-$name.log && return
  args=("${PL[@]}"); [ -d $out/training ] && args+=(--resume)
  target/release/samtm-train planner --data $data --out $out "${args[@]}" > $T/planner-$name.log 2>&1 && echo wrote >> $T/planner-$name.log; }
