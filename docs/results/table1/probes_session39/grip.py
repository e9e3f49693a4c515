"""How firmly the gripper holds after its first close, per evaluation: for the episodes that
close (an executed command < 0), split into successes, failures that hold the handle (the
fingers more than 30 mm apart 8 steps after the close: the 50 mm handle between them) and
failures that missed it, the p50 over episodes of the executed gripper command averaged over
5-step bins after the first close (-1 is the firmest grip), and of the held tool's tilt from
upright in the same bins (degrees).

    grip.py EVAL_DIR..."""
import glob
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../../integrations/maniskill"))
from scripted import _quat_to_matrix  # noqa: E402  (w, x, y, z) -> 3x3, as slope.py uses it

BINS = 8  # 8 bins of 5 steps: the 40 steps after the close
HELD_MM = 30.0


def tilt_deg(quats):
    """Per pose, the angle of the body's z axis from the world's (its rotation's zz entry)."""
    return np.degrees(np.arccos(np.clip([_quat_to_matrix(np.asarray(q, float))[2, 2] for q in quats], -1, 1)))


def binned(values, start):
    return [values[start + 5 * i: start + 5 * i + 5].mean() if start + 5 * i + 5 <= len(values)
            else np.nan for i in range(BINS)]


for folder in sys.argv[1:]:
    rows = {"successes": [], "failures holding": [], "failures missed": []}
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        grip = np.array(j["trace"]["action"])[:, 6]
        closing = np.nonzero(grip < 0)[0]
        if len(closing):
            c = int(closing[0])
            tilt = tilt_deg(j["trace"]["actor_quats"]["l_shape_tool"])
            fingers = np.array(j["trace"]["proprio"])[:, 7:9].sum(1) * 1000
            held = fingers[min(c + 8, len(fingers) - 1)] > HELD_MM
            kind = "successes" if j["success"] else "failures holding" if held else "failures missed"
            rows[kind].append(binned(grip, c) + binned(tilt, c))
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    for kind, r in rows.items():
        if not r:
            continue
        m = np.nanmedian(np.array(r), 0)
        print(f"{name} {kind} ({len(r)}): command per 5 steps "
              f"{' '.join(f'{v:+.2f}' for v in m[:BINS])} | tilt {' '.join(f'{v:.0f}' for v in m[BINS:])}")
