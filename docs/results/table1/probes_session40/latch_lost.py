"""The episodes one evaluation succeeds in and another (the same checkpoint and seeds, another
gripper execution) fails, and how each of those fails in the second: never closed, never
lifted the tool (it never rises 8 cm), moved the cube (more than 2 cm) without bringing it in,
never brought the tool over the cube (its origin within 10 cm of the cube's x), or over the
cube and never down (the tool never lower than 8 cm afterwards; its least height printed).

    latch_lost.py SERVED_DIR OTHER_DIR [SERVED_DIR OTHER_DIR ...]"""
import glob
import json
import sys

import numpy as np


def episodes(folder):
    out = {}
    for f in glob.glob(folder + "/episodes/*.json"):
        j = json.load(open(f))
        out[j["seed"]] = j
    return out


def how_it_fails(j):
    t = j["trace"]
    grip = np.array(t["action"])[:, 6]
    tool, cube = np.array(t["actors"]["l_shape_tool"]), np.array(t["actors"]["cube"])
    if not (grip < 0).any():
        return "never closed"
    if tool[:, 2].max() < 0.08:
        return "never lifted"
    if np.linalg.norm(cube[-1, :2] - cube[0, :2]) > 0.02:
        return "moved the cube"
    over = np.nonzero(tool[:, 0] > cube[0, 0] - 0.10)[0]
    if not len(over):
        return "never over the cube"
    low = tool[over[0]:, 2].min()
    return "down over the cube, cube not moved" if low < 0.08 else f"over the cube, never down (least {low * 1000:.0f} mm)"


def short(folder):
    return "/".join(folder.rstrip("/").split("/")[-2:])


args = sys.argv[1:]
for served, other in zip(args[::2], args[1::2]):
    a, b = episodes(served), episodes(other)
    lost = sorted(s for s in a if s in b and a[s]["success"] and not b[s]["success"])
    won = sorted(s for s in a if s in b and not a[s]["success"] and b[s]["success"])
    print(f"{short(served)} -> {short(other)}: {len(lost)} lost, {len(won)} won")
    for s in lost:
        print(f"   {s}: {how_it_fails(b[s])}")
