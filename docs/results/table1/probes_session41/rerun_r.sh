#!/bin/bash
# Session 41: the shipped default (assets/checkpoint: SAMTM's seed 0 of session 41's table, r)
# on 10 seeds outside the table's (200000-200009, horizon 150), with its Wilson interval; it
# says so when assets/checkpoint is not (yet) r's files. Skipped when its summary exists.
#   bash docs/results/table1/probes_session41/rerun_r.sh      # DATA: /work/data/t39q
T=${DATA:-/work/data/t39q}
for f in policy.safetensors planner.safetensors; do
  cmp -s assets/checkpoint/$f $T/r/$f || echo "note: assets/checkpoint/$f is not $T/r/$f"
done
out=$T/rerun-shipped
[ -e $out/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
  integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 10 --seed-start 200000 \
  --checkpoint assets/checkpoint --out $out --max-steps 150 --no-strip > $out.log 2>&1
python3 -c "
import json, sys; sys.path.insert(0, 'integrations/maniskill/eval')
from wilson import wilson_interval
s = json.load(open('$out/summary.json')); k, n = s['successes'], s['episodes']
lo, hi = wilson_interval(k, n); print(f'shipped checkpoint on seeds 200000-200009: {k}/{n} = {k / n:.2f} [{lo:.2f}, {hi:.2f}]')"
# How hard these 10 seeds are: the scripted expert (the table's collection flags without the
# pushes, no actions stored; each solved seed leaves an episode file, each failed one a line in
# failed.jsonl) and sanity 2's head on the same demos (p247: 247 demos' recorded actions).
[ -e $T/oracle-rerun/failed.jsonl ] || integrations/maniskill/collect --task PullCubeTool-v1 \
  --num 10 --seed-start 200000 --max-seeds 10 --out $T/oracle-rerun --points-per-body 1024 \
  --grasp-offset 0.04 --grasp-hold 3 --reach-hold 4 --no-actions > $T/oracle-rerun.log 2>&1
echo "scripted expert on seeds 200000-200009: $(ls $T/oracle-rerun/*.safetensors 2>/dev/null | wc -l)/10 solved"
[ -e $T/rerun-p247/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
  integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 10 --seed-start 200000 \
  --checkpoint $T/p247 --out $T/rerun-p247 --max-steps 150 --no-strip > $T/rerun-p247.log 2>&1
python3 -c "
import json; s = json.load(open('$T/rerun-p247/summary.json'))
print(f'sanity 2 head p247 on seeds 200000-200009: {s[\"successes\"]}/{s[\"episodes\"]}')"
