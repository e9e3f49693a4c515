"""How the reach ends, per evaluation: the TCP's offset from the demos' grasp point (the tool's
pose at reset, 4 cm along the handle: probe G's grasp) over the 12 steps before the first close
(action[6] < 0) and the close itself, p50 over the episodes of each outcome: successes, failures
that never lift the tool (it never rises 8 cm) and the other failures. "overshoot" counts the
episodes whose |y| offset at the close is more than 10 mm above its least value in those 12
steps: the reach passed the handle and did not come back.

    reach_overshoot.py EVAL_DIR...    (evaluate's --out folders, whose episodes carry traces)"""
import glob
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../../integrations/maniskill"))
from scripted import _quat_to_matrix as rotation  # noqa: E402  (w, x, y, z) -> 3x3

GRASP_OFFSET = 0.04  # m along the handle from its end (collect --grasp-offset of probe G)
BEFORE = 12
LIFTED_M = 0.08

for folder in sys.argv[1:]:
    kinds = {"successes": [], "never lifted": [], "other failures": []}
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        t = j["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool, q = np.array(t["actors"]["l_shape_tool"]), np.array(t["actor_quats"]["l_shape_tool"])
        closing = np.nonzero(a[:, 6] < 0)[0]
        if not len(closing) or closing[0] < BEFORE:
            continue
        c = int(closing[0])
        target = tool[0] + rotation(q[0]) @ np.array([GRASP_OFFSET, 0, 0])
        offset = (p[c - BEFORE: c + 1, :3] - target) * 1000
        kind = "successes" if j["success"] else "never lifted" if tool[:, 2].max() < LIFTED_M else "other failures"
        kinds[kind].append(offset)
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    for kind, rows in kinds.items():
        if not rows:
            continue
        r = np.array(rows)
        over = int((np.abs(r[:, -1, 1]) > np.abs(r[:, :, 1]).min(1) + 10).sum())
        print(f"{name} {kind}: {len(r)} closing, overshoot in y {over}")
        for label, v in (("|y|", np.abs(r[:, :, 1])), ("|x|", np.abs(r[:, :, 0])), (" z ", r[:, :, 2])):
            print(f"   {label} mm, steps -{BEFORE}..0: " + " ".join(f"{x:.0f}" for x in np.median(v, 0)))
