#!/bin/bash
# Shared by run_a.sh .. run_d.sh (session 26): the table's SAMTM policy flags at 5 demos, a
# train step (skipped when its log says it finished) and a 40-episode evaluation on the
# development seeds 300000-300039 (disjoint from collection 0-335 and the table's 100000-100039).
cd "$(dirname "${BASH_SOURCE[0]}")/../../../.."  # the repository root
D=/work/data/t25
T=${T:-/work/data/t26}  # session 27 sets its own
BASE=(--data $D/demos --planner $D/planners/samtm --variant samtm --demos 5 --val-episodes 3
  --batch 16 --window 2 --lr 0.002
  --warmup 50 --val-every 250 --checkpoint-every 50 --max-val-windows 256 --quiet
  --hide-proprio-group 1 --min-action-std 0.1 --head-proprio --head-track-norm --head-plan
  --head-plan-summary --head-plan-without-change --head-plan-noise 0.3 --no-augment)
train() { name=$1; shift; out=$T/$name; dims=(--dims $D/policies/dims-samtm-w2-nodrop.json); [ -e $T/dims-$name.json ] && dims=(--dims $T/dims-$name.json)
  grep -qs "^wrote checkpoint" $T/policy-$name.log || target/release/samtm-train policy "${BASE[@]}" "${dims[@]}" $(echo "$@" | grep -q -- --steps || echo --steps 3000) --out $out "$@" > $T/policy-$name.log 2>&1
  tail -1 $T/policy-$name.log | head -c 300; echo; grep "validation" $T/policy-$name.log | tail -1; }
evalp() { name=$1
  [ -e $T/eval-$name/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 40 --seed-start 300000 --checkpoint $T/$name --out $T/eval-$name --max-steps 150 --no-strip > $T/eval-$name.log 2>&1; }
