#!/bin/bash
# Session 30, probe D: BC's row of the pseudo-labelled table over three training seeds, as
# SAMTM's and ATM's (session 29's rlbc was seed 0 alone): rlbcs1, rlbcs2 with rlbc's flags
# (the table's BC flags and the ridge labels; each trains its image encoder, about 30 min
# alone), then the table's seeds.
source "$(dirname "$0")/common.sh"
P29=/work/data/t29
bc() {  # bc NAME SEED
  grep -qs "^wrote checkpoint" $T/policy-$1.log || target/release/samtm-train policy \
    --data /work/data/t27x/demos --planner $D/planners/bc-stub --out $T/$1 --variant bc \
    --demos 5 --val-episodes 3 --dims $D/policies/dims-bc-stub-w2-nodrop.json --steps 3000 \
    --batch 16 --window 2 --lr 0.002 --warmup 50 --val-every 250 --checkpoint-every 50 \
    --max-val-windows 256 --quiet --hide-proprio-group 1 --min-action-std 0.1 --head-proprio \
    --head-track-norm --no-augment --pseudo-labels $P29/ridge-labels.safetensors \
    --seed $2 > $T/policy-$1.log 2>&1; }
bc rlbcs1 1 & bc rlbcs2 2; wait
evalt $T/rlbcs1 rlbcs1 & evalt $T/rlbcs2 rlbcs2; wait
