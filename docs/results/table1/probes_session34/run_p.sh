#!/bin/bash
# Session 34, probe P: pushes where the head fails. The shipped head brakes with 15-19 mm left
# in the plane at the end of the reach and never corrects; session 33's pushes (4 cm, 3-15 cm
# out) showed corrections only far from the tool. Here 2 pushes of 2 cm once the reach has
# 1.5-5 cm left (collect --push-range 0.015,0.05), so the demos hold states a little off the
# way where the wrist view sees the tool large, and the controller's way back from them. The
# 250 seeds collected again in /work/data/t34p, ridge labels refitted on the first 5, probe W's
# planner-wm fine-tuned 3,000 steps on the new videos (wrist masks), and probe W's two heads on
# it (pw: wm's recipe, pwr: wmr's). Dev seeds.
source "$(dirname "$0")/common.sh"
W=$T
export T=/work/data/t34p
collect_labelled --points-per-body 1024 --pushes 2 --push-size 0.02 --push-range 0.015,0.05
for i in "${!PL[@]}"; do [ "${PL[i]}" = --init ] && PL[i + 1]=$W/planner-wm; done
planner pw $T/demos docs/results/table1/probes_session34/sampling_wrist_masks.json
set_arg --planner $T/planner-pw
for r in pw pwr; do [ -e $T/dims-$r.json ] || cp $W/dims-samtm.json $T/dims-$r.json; done
train pw --head-plan-height --pseudo-labels $LABELS
train pwr --head-plan-height --head-plan-relative --pseudo-labels $LABELS
evalp pw & evalp pwr; wait
for r in pw pwr; do python3 -c "import json; s = json.load(open('$T/eval-$r/summary.json')); print('$r', s.get('successes'), s.get('episodes'))"; done
