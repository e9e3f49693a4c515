#!/bin/bash
# Session 37: sanity 2's pipeline check for BC: each checkpoint served on recorded frames
# (`samtm-service demo`: the episode's observations through the client and service, the served
# action against the recorded one), for a training demo (seed 0) and a held-out one (seed 343,
# one of the 3 validation episodes), 80 steps. If BC's image path differed between training and
# serving, BC alone would show it: the plan-head policies ignore their images.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session36/common.sh"
for c in bcg247 g247 bcg g; do for s in 000000 000343; do
  echo "$c seed$s: $(target/release/samtm-service demo --checkpoint $T/$c \
    --episode $T/demos/PullCubeTool-v1_seed$s.safetensors --steps 80 2>&1 | grep 'served vs recorded')"
done; done
