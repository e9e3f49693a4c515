#!/bin/bash
# Session 32, probe C: rlbgh (session 29's SAMTM) served with other ensembling weights: the same
# weights, only config.json's ensembling decay differs (the table's m = 0.01 averages the 8
# chunks covering a step nearly evenly; m < 0 favours the newest, m = -10 takes it alone,
# m > 0 the oldest).
# Dev seeds.
source "$(dirname "$0")/common.sh"
for m in -10 -0.5 0.3; do
  out=$T/rlbghm$m
  [ -e $out/config.json ] || { mkdir -p $out; cp /work/data/t29/rlbgh/*.safetensors $out/
    python3 -c "import json,sys; c=json.load(open(sys.argv[1])); c['ensembling']['decay']=float(sys.argv[3]); json.dump(c, open(sys.argv[2], 'w'), indent=2)" \
      /work/data/t29/rlbgh/config.json $out/config.json $m; }
done
evalp rlbghm-10 & evalp rlbghm-0.5; wait
evalp rlbghm0.3
