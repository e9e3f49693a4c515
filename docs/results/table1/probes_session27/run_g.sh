#!/bin/bash
# Session 27, probe G: inverse models (--oracle-tracks, the 5 demos' true tracks) with other
# head settings, scored by their validation on the 3 held-out demos (true tracks -> actions);
# the best labels the videos for a second pseudo-labelled policy (pl2, evaluated as pl).
export T=/work/data/t27
source "$(dirname "$0")/../probes_session26/common.sh"
# BASE without the plan noise (an inverse model reads true tracks).
CLEAN=(); skip=0
for a in "${BASE[@]}"; do
  if [ $skip = 1 ]; then skip=0; continue; fi
  [ "$a" = --head-plan-noise ] && { skip=1; continue; }
  CLEAN+=("$a")
done
BASE=("${CLEAN[@]}")
train idm0 --oracle-tracks
train idm0g013 --oracle-tracks --head-plan-read-groups 0,1,3
train idm0s6 --oracle-tracks --steps 6000
# The 6,000-step inverse model (the lowest validation) labels the videos for pl2.
train pl2 --pseudo-labels $T/idm0s6
evalp pl2
