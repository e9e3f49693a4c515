#!/bin/bash
# Session 29, probe W (after probes_session28/run_q.sh): ATM's head as rlatmh (TCP height, the
# ridge labels) on ATM's planner trained from scratch on the re-collected videos (15,000 steps,
# the table's planner settings) instead of the fine-tuned planner-atm-bg; table seeds, seed 0.
# Resumable: the training is skipped once done, and evaluate resumes its episodes.
source "$(dirname "$0")/common.sh"
grep -qs "^wrote" /work/data/t28/planner-atm-scratch.log || { echo "the planner is not done"; exit 1; }
set_arg --planner /work/data/t28/planner-atm-scratch
set_arg --variant atm
cp $D/policies/dims-atm-w2-nodrop.json $T/dims-rlatmsh.json
train rlatmsh --head-plan-height --pseudo-labels $LABELS
evalt $T/rlatmsh rlatmsh
