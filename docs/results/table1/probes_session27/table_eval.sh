#!/bin/bash
# Session 27: the three plbg seeds on the table's episodes (seeds 100000-100039, horizon 150).
cd /work/main
for s in plbg plbgs1 plbgs2; do
  [ -e /work/data/t27/table-$s/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 40 --seed-start 100000 \
    --checkpoint /work/data/t27/$s --out /work/data/t27/table-$s --max-steps 150 --no-strip \
    > /work/data/t27/table-$s.log 2>&1 &
done
wait
