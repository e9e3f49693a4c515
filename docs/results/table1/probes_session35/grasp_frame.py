"""Per episode, where the TCP closed on the tool in the tool's own frame (x along the handle
from its end, y across it, z up from its centre; at the first close, action[6] < 0), and how
far the tool then tilts in the fingers while lifted (its body z axis from the world's; traces
with the actors' orientations, session 35 on), with the outcome: S success, K the cube moved
and not towards the robot (knocked), - lifted without moving the cube, n never lifted. Then,
per outcome, the medians, and the share of successes by the grasp's place along the handle.

    grasp_frame.py EVAL_DIR..."""
import glob
import json
import sys

import numpy as np


def rotation(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


for folder in sys.argv[1:]:
    rows = []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        t = j["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool, cube = np.array(t["actors"]["l_shape_tool"]), np.array(t["actors"]["cube"])
        q = np.array(t["actor_quats"]["l_shape_tool"])
        closing = np.nonzero(a[:, 6] < 0)[0]
        if not len(closing):
            rows.append((j["seed"], "n", None, float("nan")))
            continue
        c = int(closing[0])
        local = rotation(q[c]).T @ (p[c, :3] - tool[c]) * 1000
        w, x, y, _z = q.T
        tilt = np.degrees(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1, 1)))
        up = tool[:, 2] > 0.1
        moved = np.linalg.norm(cube[:, :2] - cube[0, :2], axis=1).max() > 0.02
        pulled = cube[-1, 0] < cube[0, 0] - 0.02
        tag = "S" if j["success"] else ("n" if not up.any() else ("K" if moved and not pulled else "-"))
        rows.append((j["seed"], tag, local, float(tilt[up].max()) if up.any() else float("nan")))
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    print(f"{name}: {sum(r[1] == 'S' for r in rows)}/{len(rows)}")
    for seed, tag, local, tilt in sorted(rows, key=lambda r: (r[2][0] if r[2] is not None else -1e9)):
        where = "no close" if local is None else "x %4.0f y %4.0f z %4.0f mm" % tuple(local)
        print(f"  {seed} {tag}  {where}  tilt lifted {tilt:.0f} deg")
    for tag in "SK-n":
        sel = [r for r in rows if r[1] == tag and r[2] is not None]
        if sel:
            xyz = np.median([r[2] for r in sel], 0)
            tilts = [r[3] for r in sel if not np.isnan(r[3])]
            tilt = f", tilt {np.median(tilts):.0f} deg" if tilts else ""
            print(f"  {tag}: {len(sel)}, median x {xyz[0]:.0f} y {xyz[1]:.0f} z {xyz[2]:.0f} mm{tilt}")
    across = np.array([abs(r[2][1]) for r in rows if r[2] is not None])
    print(f"  across the handle at the close: |y| p50 {np.median(across):.0f} mm, within 8 mm "
          f"{(across <= 8).sum()} of {len(rows)}")
    closed = [r for r in rows if r[2] is not None and abs(r[2][2]) < 20]  # closed at the handle's height
    for lo, hi in [(-1e9, 12), (12, 1e9)]:
        sel = [r for r in closed if lo <= r[2][0] < hi]
        if sel:
            print(f"  closed at the handle's height, x in [{max(lo, -999):.0f}, {min(hi, 999):.0f}) mm: "
                  f"{sum(r[1] == 'S' for r in sel)}/{len(sel)} succeed")
