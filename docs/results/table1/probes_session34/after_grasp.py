"""Per evaluation, the episodes whose first close (action[6] < 0) lands within 10 mm of the
grasp point (close_offset.py's rule): how far each got after it. Phases read off the trace:
lifted (the tool rose more than 3 cm above its start), cube moved (more than 2 cm in the
plane), and of those whether it ended nearer the robot (pulled: its x fell by more than 2 cm;
the pull is along -x) or not (knocked: moved sideways or away, by the tool's way behind it).

    after_grasp.py EVAL_DIR..."""
import glob
import json
import sys

import numpy as np

G = np.array([0.0189, 0.0003])
for folder in sys.argv[1:]:
    counts = {"near": 0, "success": 0, "not lifted": 0, "lifted, cube still": 0, "cube pulled short": 0,
              "cube knocked": 0}
    close_z = {"success": [], "fail": []}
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
        counts["near"] += 1
        close_z["success" if j["success"] else "fail"].append(p[c, 2] - tool[c, 2])
        if j["success"]:
            counts["success"] += 1
        elif (tool[:, 2] - tool[0, 2]).max() < 0.03:
            counts["not lifted"] += 1
        elif np.linalg.norm(cube[:, :2] - cube[0, :2], axis=1).max() < 0.02:
            counts["lifted, cube still"] += 1
        elif cube[-1, 0] < cube[0, 0] - 0.02:
            counts["cube pulled short"] += 1
        else:
            counts["cube knocked"] += 1
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    dz = {k: f"{np.median(v) * 1000:.0f} mm" if v else "-" for k, v in close_z.items()}
    print(f"{name:18s} {counts}; TCP above the tool at the close (p50): success {dz['success']}, failure {dz['fail']}")
