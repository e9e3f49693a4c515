#!/bin/bash
# BC on 245 demos extended from 3,000 to 12,000 steps, evaluated on the table's episodes.
while pgrep -f "bc245x --variant bc" >/dev/null; do sleep 10; done
cd /work/main
SAMTM_SERVICE_BIN=target/release/samtm-service integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 40 --seed-start 100000 --checkpoint /work/data/t26/bc245x --out /work/data/t26/eval-bc245x --max-steps 150 --no-strip > /work/data/t26/eval-bc245x.log 2>&1
