"""How much of the action's x, y, z the true tracks' group summaries carry (session 27).

Per frame t and group of tracked points (a class on one view): the centroid's displacement
and the spread's change from t to t+h, h in 1, 3, 7, 15 (the plan summary the head reads, on
the recorded ground-truth tracks instead of a planner's). A ridge regression from them to the
action's translation (dx, dy, dz) is fitted on the first 5 demos (the table's) and on demos
8-39, and scored (R^2) on the rest of the first N demos. The actions follow the TCP's next
position change with a correlation of 0.98-0.996, so what the summaries miss is what they do
not show of the TCP's motion.

usage: observability.py --demos DIR [--num 60]
"""
import argparse, glob
import numpy as np
from safetensors.numpy import load_file

HORIZONS = [1, 3, 7, 15]
CLASSES = {1: "gripper", 2: "tool", 3: "cube"}


def features(ep, groups):
    steps = len(ep["actions"])
    out = []
    for view, cls in groups:
        pts = ep[f"tracks/{view}/points"]
        if cls is not None:
            pts = pts[:, ep[f"tracks/{view}/class"] == cls]
        centre = pts.mean(1)
        spread = np.sqrt(((pts - centre[:, None]) ** 2).sum(-1).mean(1))
        for h in HORIZONS:
            later = np.minimum(np.arange(steps) + h, steps - 1)
            out += [centre[later] - centre, (spread[later] - spread)[:, None]]
    return np.concatenate(out, 1), ep["actions"][:, :3]


def r2(x_fit, y_fit, x_test, y_test, ridge):
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-6
    ym, ys = y_fit.mean(0), y_fit.std(0)
    a, b = (x_fit - mu) / sd, (x_test - mu) / sd
    w = np.linalg.solve(a.T @ a + ridge * len(a) * np.eye(a.shape[1]), a.T @ ((y_fit - ym) / ys))
    pred = b @ w * ys + ym
    return 1 - ((pred - y_test) ** 2).sum(0) / ((y_test - y_test.mean(0)) ** 2).sum(0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", required=True)
    ap.add_argument("--num", type=int, default=60)
    args = ap.parse_args()
    eps = [load_file(f) for f in sorted(glob.glob(f"{args.demos}/*.safetensors"))[: args.num]]
    ext, wrist = "base_camera", "hand_camera"
    sets = {
        "external gripper": [(ext, 1)],
        "external gripper, tool, cube": [(ext, 1), (ext, 2), (ext, 3)],
        "wrist view, all tracked points": [(wrist, None)],
        "wrist view, table points only (class 0; demos collected since session 27)": [(wrist, 0)],
        "external gripper + wrist view": [(ext, 1), (wrist, None)],
        "all of the above": [(ext, 1), (ext, 2), (ext, 3), (wrist, None)],
    }
    acts = np.concatenate([e["actions"][:-1, :3] for e in eps])
    moves = np.concatenate([np.diff(e["proprio"][:, :3], axis=0) for e in eps])
    corr = [np.corrcoef(acts[:, i], moves[:, i])[0, 1] for i in range(3)]
    print(f"{len(eps)} demos; corr(action, next TCP move) x/y/z: " + " ".join(f"{c:.3f}" for c in corr))
    print("| groups (true tracks) | R^2 x / y / z, fitted on 5 demos | fitted on 32 demos |")
    print("|---|---|---|")
    for name, groups in sets.items():
        if any(cls == 0 and not (eps[0][f"tracks/{view}/class"] == 0).any() for view, cls in groups):
            continue  # demos collected before the background was tracked
        xs, ys = zip(*(features(e, groups) for e in eps))
        test_x, test_y = np.concatenate(xs[40:]), np.concatenate(ys[40:])
        five = r2(np.concatenate(xs[:5]), np.concatenate(ys[:5]), test_x, test_y, 1e-2)
        many = r2(np.concatenate(xs[8:40]), np.concatenate(ys[8:40]), test_x, test_y, 1e-4)
        fmt = lambda v: " / ".join(f"{x:.3f}" for x in v)
        print(f"| {name} | {fmt(five)} | {fmt(many)} |")


if __name__ == "__main__":
    main()
