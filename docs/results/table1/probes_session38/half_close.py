"""Per never-lifted episode (the tool never above 10 cm), how far the fingers had closed
before the first close command (action[6] < 0): the narrowest finger opening (both fingers, mm)
while the command was still positive, and the lowest positive command there; beside it the
same for the successes. A command between +1 (open) and -1 (closed), which temporal ensembling
gives while the head's chunks disagree, narrows the fingers: under about 50 mm they no longer
pass either side of the 5 cm handle.

    half_close.py EVAL_DIR..."""
import glob
import json
import sys

import numpy as np

for folder in sys.argv[1:]:
    rows = {"n": [], "S": []}
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        j = json.load(open(f))
        t = j["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool = np.array(t["actors"]["l_shape_tool"])
        tag = "S" if j["success"] else ("n" if not (tool[:, 2] > 0.1).any() else None)
        if tag is None:
            continue
        closing = np.nonzero(a[:, 6] < 0)[0]
        end = int(closing[0]) if len(closing) else len(a)
        if end == 0:
            continue
        opening = 2000 * p[:end, 7:9].mean(1)  # both fingers, mm
        rows[tag].append((j["seed"], opening.min(), a[:end, 6].min()))
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    for tag, label in (("n", "never lifted"), ("S", "successes")):
        r = rows[tag]
        if not r:
            continue
        o = np.array([x[1] for x in r])
        c = np.array([x[2] for x in r])
        print(f"{name} {label}: {len(r)}; fingers before the close p50 {np.median(o):.0f} mm "
              f"(under 50 mm: {(o < 50).sum()}), lowest positive command p50 {np.median(c):.2f}")
