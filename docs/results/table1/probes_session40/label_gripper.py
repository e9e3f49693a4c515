"""How the ridge labels' gripper command compares with the recorded one around the close, per
data folder: over the labelled episodes (the recorded actions read only for this diagnosis),
the label's mean and mean |error| over the 40 steps from the recorded close on (the recorded
command is -1 there), the share of those steps labelled above -0.5, and the label's mean over
the 10 steps before the close (recorded +1).

    label_gripper.py DATA_DIR...    (each with demos/ and ridge-labels-capped.safetensors)"""
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

for data in sys.argv[1:]:
    labels = load_file(f"{data}/ridge-labels-capped.safetensors")
    rows = []
    for stem, label in sorted(labels.items()):
        with safe_open(f"{data}/demos/{stem}.safetensors", "np") as f:
            recorded = f.get_tensor("actions")[:, 6]
        closing = np.nonzero(recorded < 0)[0]
        if not len(closing):
            continue
        c = int(closing[0])
        after, before = label[c:c + 40, 6], label[max(0, c - 10):c, 6]
        rows.append((after.mean(), np.abs(after - recorded[c:c + 40]).mean(), (after > -0.5).mean(), before.mean()))
    r = np.array(rows).mean(0)
    print(f"{data}: {len(rows)} episodes; after the close: label mean {r[0]:+.2f}, |error| {r[1]:.2f}, "
          f"share above -0.5 {r[2]:.3f}; the 10 steps before: label mean {r[3]:+.2f}")
