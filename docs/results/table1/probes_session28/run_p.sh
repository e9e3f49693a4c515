#!/bin/bash
# Session 28, probe P: half the episodes stall with a finger on the tool's handle, the TCP a
# median 35 mm off across it (+-15 mm clears it). The ensembling lag is one suspect: at the
# checkpoints' m = 0.01 the executed action averages the last 8 chunks almost evenly, so the
# reach corrects late. plbgh evaluated with the newest chunks weighted more (m = -0.3: the
# newest 8x the oldest; m = -1: about 1,100x), dev seeds, no retraining.
source "$(dirname "$0")/common.sh"
for m in -0.3 -1; do
  [ -e $T/eval-plbgh-m$m/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 40 --seed-start 300000 \
    --checkpoint $T/plbgh --decay=$m --out $T/eval-plbgh-m$m --max-steps 150 --no-strip \
    > $T/eval-plbgh-m$m.log 2>&1 &
done
wait
