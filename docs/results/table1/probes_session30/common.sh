#!/bin/bash
# Shared by session 30's drivers: session 29's helpers and ridge labels (train / evalp on dev
# seeds / evalt on the table's seeds, the table's SAMTM flags in BASE), runs in $T.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session29/common.sh"
export T=/work/data/t30
mkdir -p $T
