"""Where the near grasps fail after the close (session 34's after_grasp.py rule: the first
close within 10 mm of the grasp point, the cube moved by more than 2 cm and not pulled towards
the robot): the step the cube first moves by more than 5 mm, the TCP's height then, and, where
the trace holds the actors' orientations (evaluations from session 35 on), how far the held
tool is tilted from lying flat (the angle of its body z axis from the world's), at the knock and
at most while it is lifted, for the knocked episodes and for the near grasps that succeed.

    knock.py EVAL_DIR..."""
import glob
import json
import sys

import numpy as np

G = np.array([0.0189, 0.0003])  # the demos' TCP offset from the tool's origin at the grasp (m)


def tilt_deg(q) -> np.ndarray:
    """Angle of each quaternion's (w, x, y, z) body z axis from the world z axis."""
    q = np.asarray(q, np.float64)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.degrees(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1, 1)))


for folder in sys.argv[1:]:
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    knocked, held_ok = [], []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        t = j["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool, cube = np.array(t["actors"]["l_shape_tool"]), np.array(t["actors"]["cube"])
        closing = np.nonzero(a[:, 6] < 0)[0]
        if not len(closing):
            continue
        c = int(closing[0])
        if np.linalg.norm((p[c, :2] - tool[c, :2] - G) * 1000) > 10:
            continue
        tilt = tilt_deg(t["actor_quats"]["l_shape_tool"]) if "actor_quats" in t else None
        up = np.nonzero(tool[:, 2] > 0.1)[0]
        max_tilt = float(tilt[up].max()) if tilt is not None and len(up) else float("nan")
        moved = np.linalg.norm(cube[:, :2] - cube[0, :2], axis=1)
        if j["success"]:
            held_ok.append(max_tilt)
            continue
        if moved.max() < 0.02 or cube[-1, 0] < cube[0, 0] - 0.02:
            continue
        k = int(np.nonzero(moved > 0.005)[0][0])
        knocked.append((j["seed"], c, k, p[k, 2] * 1000, tilt[k] if tilt is not None else float("nan"), max_tilt))
    print(f"{name}: {len(knocked)} knocked")
    for seed, c, k, z, tk, tm in knocked:
        tilt = "" if np.isnan(tk) else f"; tool tilt there {tk:.0f} deg, at most {tm:.0f} deg while lifted"
        print(f"  seed {seed}: close at step {c}, cube moves at {k} with the TCP {z:.0f} mm up{tilt}")
    if held_ok and not np.all(np.isnan(held_ok)):
        print(f"  near grasps that succeed ({len(held_ok)}): tool tilt while lifted, at most: "
              f"p50 {np.nanmedian(held_ok):.0f} deg, max {np.nanmax(held_ok):.0f} deg")
