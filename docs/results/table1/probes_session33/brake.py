"""Per evaluation: where the head brakes its lateral command (the first step after the peak
where |a_xy| falls under half its peak) - the step, the TCP's height then, and the planar
offset from the grasp point then; their spread over the 40 episodes."""
import glob, json, sys
import numpy as np
G = np.array([0.0189, 0.0003])
for folder in sys.argv[1:]:
    steps, heights, offs, dists = [], [], [], []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        t = json.load(open(f))["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool = np.array(t["actors"]["l_shape_tool"])
        v = np.linalg.norm(a[:30, :2], axis=1)
        k = int(np.argmax(v))
        b = k + int(np.argmax(v[k:] < v[k] / 2)) if (v[k:] < v[k] / 2).any() else len(v) - 1
        steps.append(b); heights.append(p[b, 2] * 1000)
        off = (p[b, :2] - tool[b, :2] - G) * 1000
        offs.append(np.linalg.norm(off))
        dists.append(np.linalg.norm((p[0, :2] - tool[0, :2] - G) * 1000))
    steps, heights, offs, dists = map(np.array, (steps, heights, offs, dists))
    name = "/".join(folder.rstrip("/").split("/")[-2:])
    print(f"{name:18s} brake at step {steps.mean():4.1f} +- {steps.std():3.1f}, height {heights.mean():5.1f} +- {heights.std():4.1f} mm, "
          f"planar offset left {np.median(offs):4.1f} mm (p50), corr(step, start distance) {np.corrcoef(steps, dists)[0, 1]:+.2f}")
