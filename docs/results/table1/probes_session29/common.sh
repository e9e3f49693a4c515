#!/bin/bash
# Shared by session 29's drivers: session 28's helpers (the table's SAMTM flags in BASE on the
# re-collected demos, train / evalp on dev seeds / evalt on the table's seeds), runs in $T.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session28/common.sh"
export T=/work/data/t29
mkdir -p $T
# The ridge inverse model's labels for the 245 videos (ridge_labels.py, fitted on the 5 demos).
LABELS=$T/ridge-labels.safetensors
[ -e $LABELS ] || ~/.cache/samtm/venv/bin/python integrations/maniskill/ridge_labels.py \
  --demos /work/data/t27x/demos --out $LABELS --score 245 > $T/ridge-labels.log 2>&1
