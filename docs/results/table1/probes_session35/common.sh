#!/bin/bash
# Shared by session 35's drivers: session 34's helpers (collect_labelled, planner, train, evalp
# on dev seeds, the table's SAMTM flags in BASE, the shipped head's policy dimensions), with
# runs in $T = /work/data/t35.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session34/common.sh"
S34=$T
export T=/work/data/t35
mkdir -p $T
[ -e $T/dims-samtm.json ] || cp $S34/dims-samtm.json $T/
# The protocol's sampling (the shipped checkpoint's: masks on the external view, the grid on
# the wrist view), for a planner fine-tuned as planner-bg was.
[ -e $T/sampling-protocol.json ] || python3 -c "
import json; json.dump(json.load(open('docs/results/table1/checkpoints/pl-samtm/config.json'))['sampling'], open('$T/sampling-protocol.json', 'w'), indent=1)"
