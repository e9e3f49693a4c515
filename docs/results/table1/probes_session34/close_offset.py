"""Per evaluation: the TCP's planar offset from the grasp point (brake.py's G, in the tool's
frame of the world) at the first step the head closes the gripper (action[6] < 0): its median,
the share of episodes closing within 10 mm, and the successes among those and among the rest.

    close_offset.py EVAL_DIR..."""
import glob
import json
import sys

import numpy as np

G = np.array([0.0189, 0.0003])
for folder in sys.argv[1:]:
    offs, wins = [], []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        wins.append(bool(j["success"]))
        t = j["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool = np.array(t["actors"]["l_shape_tool"])
        closing = np.nonzero(a[:, 6] < 0)[0]
        c = int(closing[0]) if len(closing) else len(a) - 1
        offs.append(np.linalg.norm((p[c, :2] - tool[c, :2] - G) * 1000))
    offs, wins = np.array(offs), np.array(wins)
    near = offs <= 10
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    print(f"{name:18s} success {wins.sum()}/{len(offs)}; planar offset at the close p50 {np.median(offs):4.1f} mm, "
          f"within 10 mm {near.sum()} episodes (success {wins[near].sum()}), farther {(~near).sum()} "
          f"(success {wins[~near].sum()})")
