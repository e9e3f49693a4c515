#!/bin/bash
# Session 27, probe H: the wrist view's background ground truth. The table's SAMTM planner
# (15,000 steps on the old ground truth, whose wrist background stood still) fine-tuned 3,000
# more steps (a warm restart at lr 5e-4, session 18's recipe) on the re-collected demos, whose
# wrist view tracks the table (bg), and, as the control, on the old demos (old): one thread
# each, side by side. Then the table's SAMTM head at 5 demos on each, dev seeds 300000-300039.
cd /work/main
T=/work/data/t27
PL=(--preset samtm-small --variant samtm --dims docs/results/table1/planner_wide_noreg.json
  --no-augment --init /work/data/t25/planners/samtm --steps 3000 --batch 32 --lr 5e-4 --warmup 100
  --val-every 500 --checkpoint-every 100 --max-val-samples 256 --quiet)
planner() { name=$1 data=$2; out=$T/planner-$name
  [ -e $out/planner.safetensors ] && grep -qs "^wrote" $T/planner-$name.log && return
  args=("${PL[@]}"); [ -d $out/training ] && args+=(--resume)
  RAYON_NUM_THREADS=1 target/release/samtm-train planner --data $data --out $out "${args[@]}" > $T/planner-$name.log 2>&1 && echo wrote >> $T/planner-$name.log; }
planner bg /work/data/t27x/demos & planner old /work/data/t25/demos; wait
