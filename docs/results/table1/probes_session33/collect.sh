#!/bin/bash
# Session 33: 250 scripted demos with 2 lateral pushes of 4 cm during the reach (seeds as table1's 2-job collection).
cd /work/main
D=/work/data/t33/demos
C=(integrations/maniskill/collect --task PullCubeTool-v1 --out $D --pushes 2 --push-size 0.04)
"${C[@]}" --num 125 --seed-start 0 --max-seeds 192 > /work/data/t33/logs/collect-0.log 2>&1 &
"${C[@]}" --num 125 --seed-start 192 --max-seeds 192 > /work/data/t33/logs/collect-1.log 2>&1 &
wait
"${C[@]}" --num 250 > /work/data/t33/logs/collect.log 2>&1
echo done
