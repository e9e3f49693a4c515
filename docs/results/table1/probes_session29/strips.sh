#!/bin/bash
# Session 29: rollout strips for the pseudo-label table (single-episode reruns of one success
# and one failure per method, seeds from episodes_pl/), copied into docs/results/table1/ as
# rollout_pl_{method}_{success,failure}.png.
source "$(dirname "$0")/common.sh"
strip() {  # strip RUN SEED METHOD
  out=$T/strip-$1-$2
  [ -e $out/summary.json ] || SAMTM_SERVICE_BIN=target/release/samtm-service \
    integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 1 --seed-start $2 \
    --checkpoint $T/$1 --out $out --max-steps 150 > $out.log 2>&1
  for k in success failure; do
    [ -e $out/rollout_$k.png ] && cp $out/rollout_$k.png docs/results/table1/rollout_pl_${3}_$k.png
  done
}
strip rlbgh 100004 samtm; strip rlbgh 100000 samtm
strip rlatmh 100000 atm; strip rlatmh 100001 atm
strip rlbc 100000 bc
