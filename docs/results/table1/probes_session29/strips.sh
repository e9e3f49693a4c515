#!/bin/bash
# Session 29: rollout strips for the pseudo-label table (single-episode reruns of one success
# and one failure per method, seeds from episodes_pl/), copied into docs/results/table1/ as
# rollout_pl_{method}_{success,failure}.png.
source "$(dirname "$0")/common.sh"
strip rlbgh 100004 samtm pl; strip rlbgh 100000 samtm pl
strip rlatmh 100000 atm pl; strip rlatmh 100001 atm pl
strip rlbc 100000 bc pl
