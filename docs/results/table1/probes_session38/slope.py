"""How closely each evaluation's reach follows the scene: per episode, the TCP's planar move
from reset to its first close (action[6] < 0) against the move to the demos' grasp point (the
tool's pose at reset, 4 cm along the handle: probe G's grasp), regressed over the episodes
per world axis; the slope (1: the reach follows where the tool lies) and the sd and mean of
what is left at the close. Episodes that never close are left out (their count is printed).

    slope.py EVAL_DIR...    (evaluate's --out folders, whose episodes carry traces)"""
import glob
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../../integrations/maniskill"))
from scripted import _quat_to_matrix as rotation  # noqa: E402  (w, x, y, z) -> 3x3

GRASP_OFFSET = 0.04  # m along the handle from its end (collect --grasp-offset of probe G)

for folder in sys.argv[1:]:
    need, got, episodes = [], [], 0
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        episodes += 1
        t = json.load(open(f))["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool, q = np.array(t["actors"]["l_shape_tool"]), np.array(t["actor_quats"]["l_shape_tool"])
        closing = np.nonzero(a[:, 6] < 0)[0]
        if not len(closing):
            continue
        target = tool[0] + rotation(q[0]) @ np.array([GRASP_OFFSET, 0, 0])
        need.append(target[:2] - p[0, :2])
        got.append(p[int(closing[0]), :2] - p[0, :2])
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    if len(need) < 3:
        print(f"{name}: {len(need)} of {episodes} episodes close; too few for a slope")
        continue
    need, got = np.array(need), np.array(got)
    cells = []
    for k, axis in enumerate("xy"):
        slope = np.polyfit(need[:, k], got[:, k], 1)[0]
        left = (got[:, k] - need[:, k]) * 1000
        cells.append(f"{axis}: slope {slope:.2f}, left {left.mean():+.1f} +- {left.std():.1f} mm")
    print(f"{name}: {len(need)} of {episodes} close | " + " | ".join(cells))
