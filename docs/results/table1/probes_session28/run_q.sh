#!/bin/bash
# Session 28, job Q (resumable; run it again to continue): ATM's planner from scratch on the
# re-collected demos (the wrist background tracked), with the table's planner settings
# (table1.py's planner stage: planner_wide_noreg.json, no regularisers, batch 32, lr 5e-4,
# 15,000 steps; session 23's run of it took 53 min on both cores). Started at the end of
# session 28; the next session resumes it.
cd /work/main
out=/work/data/t28/planner-atm-scratch
args=(--data /work/data/t27x/demos --out $out --variant atm --preset samtm-small --steps 15000
  --batch 32 --lr 5e-4 --warmup 100 --val-every 500 --checkpoint-every 100 --max-val-samples 256
  --quiet --dims docs/results/table1/planner_wide_noreg.json --no-augment)
[ -e $out/training/latest ] && args+=(--resume)
grep -qs "^wrote" $out.log && exit 0
RUST_LOG=samtm_train=info target/release/samtm-train planner "${args[@]}" >> $out.log 2>&1 && echo wrote >> $out.log
