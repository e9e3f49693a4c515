#!/bin/bash
# Shared by session 34's drivers: session 29's helpers (train / evalp on dev seeds / evalt on
# the table's seeds, the table's SAMTM flags in BASE), on the 250 scripted demos collected
# again (the same seeds and controller as /work/data/t27x), runs in $T. The data of earlier
# sessions is gone from this machine, so the collection, the ridge labels and the policy dims
# are made here again; planner-bg is the shipped checkpoint's planner until session 36 (checkpoints/pl-samtm).
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session29/common.sh"
# collect_labelled FLAGS...: the 250 demos into $T/demos with collect's FLAGS (2 collectors on
# seed ranges, then one to fill up), and the ridge labels fitted on the first 5 ($LABELS); each
# step skipped when its output exists; BASE's data set to them.
collect_labelled() {
  mkdir -p $T/logs
  local C=(integrations/maniskill/collect --task PullCubeTool-v1 --out $T/demos "$@")
  if [ ! -e $T/logs/collected ]; then
    "${C[@]}" --num 125 --seed-start 0 --max-seeds 192 > $T/logs/collect-0.log 2>&1 &
    "${C[@]}" --num 125 --seed-start 192 --max-seeds 192 > $T/logs/collect-1.log 2>&1 &
    wait
    "${C[@]}" --num 250 > $T/logs/collect.log 2>&1 && touch $T/logs/collected
  fi
  set_arg --data $T/demos
  LABELS=$T/ridge-labels.safetensors
  [ -e $LABELS ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
    --demos $T/demos --out $LABELS --score 245 > $T/ridge-labels.log 2>&1
}
export T=/work/data/t34
# 1,024 tracked surface points per body: with the default 256, only 5-31 % of the wrist view's
# tool pixels have a tracked tool point within the 3 px a query's ground truth is matched from
# once the tool fills the view (1,024: 19-75 %; wrist_coverage.py, wrist_coverage_*.txt).
collect_labelled --points-per-body 1024
# The shipped head's policy dimensions (session 29's rlbgh) with the head's flags off (BASE and
# the run's flags set them; the plan groups follow the planner's sampling).
[ -e $T/dims-samtm.json ] || python3 -c "
import json; p = json.load(open('docs/results/table1/checkpoints/pl-samtm/config.json'))['policy']
p.update(head_plan=False, head_plan_groups=[], head_plan_height=False,
         head_plan_without_change=False, head_plan_noise=0.0)
json.dump(p, open('$T/dims-samtm.json', 'w'), indent=1)"
# Session 27's planner fine-tuning recipe (3,000 steps, warm restart at lr 5e-4) from
# planner-bg, on DATA with SAMPLING: planner NAME DATA SAMPLING.
PL=(--preset samtm-small --variant samtm --dims docs/results/table1/planner_wide_noreg.json
  --no-augment --init docs/results/table1/checkpoints/pl-samtm --steps 3000 --batch 32 --lr 5e-4 --warmup 100
  --val-every 500 --checkpoint-every 100 --max-val-samples 256 --quiet)
set_pl() { set_flag PL "$@"; }  # set_pl KEY VALUE: in PL, the planner recipe's flags
planner() { name=$1 data=$2 sampling=$3; out=$T/planner-$name
  [ -e $out/planner.safetensors ] && grep -qs "^wrote" $T/planner-$name.log && return
  args=("${PL[@]}" --sampling $sampling); [ -d $out/training ] && args+=(--resume)
  target/release/samtm-train planner --data $data --out $out "${args[@]}" > $T/planner-$name.log 2>&1 && echo wrote >> $T/planner-$name.log; }
