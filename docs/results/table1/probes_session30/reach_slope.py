"""How far each evaluation's reach follows the scene: per episode, the TCP's move in x and y
from reset to its first close (or step 20 without one) against the move it needed (to the
demos' grasp point: the tool's position at reset + (18.9, 0.3) mm, tab.py's), the slope of the
one on the other over the 40 episodes (1: the reach follows the tool; 0: the same move in every
scene), and the offset left at the close (mean +- sd).

    python reach_slope.py /work/data/t29/table-rlbgh /work/data/t30/eval-rlbghr ...
    python reach_slope.py --air /work/data/t29/table-rlbgh   # also every close in the air

With --air, each episode whose first close is "in the air" (TCP >= 45 mm, tab.py's rule): the
step, the TCP's height then and the lowest before it, and the xy offset from the grasp point.
"""
import glob, json, sys
import numpy as np

GRASP_OFFSET = np.array([0.0189, 0.0003])

air = "--air" in sys.argv
for folder in [a for a in sys.argv[1:] if a != "--air"]:
    needed, moved, left = [], [], []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        t = json.load(open(f))["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool = np.array(t["actors"]["l_shape_tool"])
        closes = a[:, -1] < 0
        c = int(np.argmax(closes)) if closes.any() else min(20, len(p) - 1)
        needed.append(tool[0, :2] + GRASP_OFFSET - p[0, :2])
        moved.append(p[c, :2] - p[0, :2])
        left.append(p[c, :2] - tool[c, :2] - GRASP_OFFSET)
        if air and closes.any() and p[c, 2] >= 0.045:
            off = left[-1] * 1000
            print(f"  {f[-11:-5]}: close at step {c}, z {p[c, 2] * 1000:.1f} mm (lowest before "
                  f"{p[:c + 1, 2].min() * 1000:.1f}), off ({off[0]:+.1f}, {off[1]:+.1f}) mm")
    needed, moved, left = (np.array(v) * 1000 for v in (needed, moved, left))
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    for k, axis in enumerate("xy"):
        slope = np.polyfit(needed[:, k], moved[:, k], 1)[0]
        print(f"{name:22s} {axis}: needed {needed[:, k].mean():+6.1f} +- {needed[:, k].std():4.1f} mm, "
              f"moved {moved[:, k].mean():+6.1f} +- {moved[:, k].std():4.1f}, slope {slope:+.2f}, "
              f"left at the close {left[:, k].mean():+5.1f} +- {left[:, k].std():4.1f}")
