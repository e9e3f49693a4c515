#!/bin/bash
# Session 28, probe K: ATM's planner on the fixed wrist ground truth. ATM's wrist grid is its
# only view in which much moves (its external grid is mostly table), and before session 27 the
# ground truth kept that view's background still, so ATM's planner was taught that almost
# nothing moves where ATM looks. The table's ATM planner (15,000 steps on the old ground truth)
# fine-tuned 3,000 more steps on the re-collected demos (a warm restart at lr 5e-4, as run_h.sh
# did for SAMTM's), both threads.
cd /work/main
T=/work/data/t28
out=$T/planner-atm-bg
[ -e $out/planner.safetensors ] && grep -qs "^wrote" $T/planner-atm-bg.log && exit 0
args=(--preset samtm-small --variant atm --dims docs/results/table1/planner_wide_noreg.json
  --no-augment --init /work/data/t25/planners/atm --steps 3000 --batch 32 --lr 5e-4 --warmup 100
  --val-every 500 --checkpoint-every 100 --max-val-samples 256 --quiet)
[ -d $out/training ] && args+=(--resume)
target/release/samtm-train planner --data /work/data/t27x/demos --out $out "${args[@]}" \
  > $T/planner-atm-bg.log 2>&1 && echo wrote >> $T/planner-atm-bg.log
