#!/bin/bash
# Session 36: rollout strips for g_table.md (single-episode reruns on the table's seeds of one
# success and one failure per method, seeds from the table's per-episode records), copied into
# docs/results/table1/ as rollout_g_{method}_{success,failure}.png. A rerun's outcome is checked
# against the table's record of that episode and reported when it differs.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t35g}
strip g 100000 samtm g; strip g 100002 samtm g
strip atmgs1 100000 atm g; strip atmgs1 100001 atm g
strip bcgs1 100026 bc g; strip bcgs1 100000 bc g
