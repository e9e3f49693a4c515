#!/bin/bash
# Shared by session 32's drivers: session 29's helpers and ridge labels (train / evalp on dev
# seeds / evalt on the table's seeds, the table's SAMTM flags in BASE), runs in $T.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session29/common.sh"
export T=/work/data/t32
mkdir -p $T
# Session 27's planner-bg with the spread draw of query points (sampling.draw = "spread"): the
# same weights, only config.json's sampling differs.
spread_planner() {
  [ -e $T/planner-bg-spread/config.json ] && return
  mkdir -p $T/planner-bg-spread
  cp /work/data/t27/planner-bg/planner.safetensors $T/planner-bg-spread/
  python3 -c "import json,sys; c=json.load(open(sys.argv[1])); c['sampling']['draw']='spread'; json.dump(c, open(sys.argv[2], 'w'), indent=2)" \
    /work/data/t27/planner-bg/config.json $T/planner-bg-spread/config.json
}
