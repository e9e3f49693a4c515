#!/bin/bash
# Session 27, probe F: pseudo-labels. An inverse model (the table's head trained on the 5
# demos' true tracks, --oracle-tracks) labels the other 242 episodes (the videos, their own
# actions never read); the table's SAMTM head then trains on the 5 demos and the 242
# pseudo-labelled videos with the planner's tracks. Development seeds 300000-300039.
export T=/work/data/t27
source "$(dirname "$0")/../probes_session26/common.sh"
train idm --oracle-tracks
train pl --pseudo-labels $T/idm
evalp pl
