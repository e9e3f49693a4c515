#!/bin/bash
# Session 27, probe I (after run_h.sh): the table's SAMTM head at 5 demos on each fine-tuned
# planner (bg: the wrist background tracked; old: the control), dev seeds 300000-300039.
export T=/work/data/t27
source "$(dirname "$0")/../probes_session26/common.sh"
with() {  # BASE with another data folder and planner
  local data=$1 planner=$2 out=() i
  for ((i = 0; i < ${#BASE[@]}; i++)); do
    case ${BASE[i]} in
      --data) out+=(--data "$data"); i=$((i + 1)) ;;
      --planner) out+=(--planner "$planner"); i=$((i + 1)) ;;
      *) out+=("${BASE[i]}") ;;
    esac
  done
  BASE=("${out[@]}")
}
ORIG=("${BASE[@]}")
with /work/data/t27x/demos $T/planner-bg; train pbg
BASE=("${ORIG[@]}"); with /work/data/t25/demos $T/planner-old; train pold
evalp pbg & evalp pold; wait
