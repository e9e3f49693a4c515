"""Which objects ATM's fixed grid of query points lands on, in recorded episodes.

    grid_coverage.py --demos DIR [--num N] [--points 32] [--json OUT]

ATM queries the same "double grid" on every frame (samtm-sampler's `grid.rs`: 4x4 points on
linspace(0.05, 0.85) and 4x4 on linspace(0.15, 0.95) for 32). A grid point carries an object's
motion only when it lies on the object at the query frame. For each view and class of the
episodes' segmentation this prints the mean number of grid points on the class per frame and
the share of frames with at least one, over all frames and split at the first gripper close
(the last action value below 0): before it the arm reaches, after it the tool and the cube
move. SAMTM's mask sampling puts a fixed quota on each class instead (16 gripper, 8 tool,
8 cube on PullCubeTool's external view), whatever the class's size in the image.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from grasp_check import close_step  # noqa: E402  (the first step whose gripper command is < 0)


def double_grid(n: int) -> np.ndarray:
    """(n, 2) normalised (x, y) points in the order of samtm-sampler's `double_grid`."""
    g = 1
    while 2 * g * g < n:
        g += 1
    out = []
    for i in range(n):
        lo, hi = (0.05, 0.85) if i < g * g else (0.15, 0.95)
        j = i % (g * g)
        at = (lambda k: lo + (hi - lo) * k / (g - 1)) if g > 1 else (lambda k: lo)
        out.append((at(j // g), at(j % g)))
    return np.asarray(out, np.float64)


def grid_labels(seg: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(T, n) class label under each grid point of each frame of a (T, H, W) label map."""
    _, h, w = seg.shape
    px = np.clip((points[:, 0] * w).astype(int), 0, w - 1)
    py = np.clip((points[:, 1] * h).astype(int), 0, h - 1)
    return seg[:, py, px]


def coverage(files: list[str], n_points: int) -> dict:
    """Per view and class: grid points on the class per frame and frames with at least one,
    over all frames, before the first close and from it on."""
    import samtm_episode

    points = double_grid(n_points)
    acc: dict = {}
    for path in files:
        meta, tensors = samtm_episode.read_episode(path)
        classes = {c["label"]: c["name"] for c in meta["classes"]}
        actions = tensors.get("actions")  # absent in action-free episodes: no phase split
        close = close_step(actions) if actions is not None else None
        for view in meta["views"]:
            labels = grid_labels(tensors[f"obs/{view['name']}/seg"], points)
            t = labels.shape[0]
            split = {"all": slice(0, t)}
            if close is not None:
                split["before close"] = slice(0, close)
                split["after close"] = slice(close, t)
            for phase, sl in split.items():
                part = labels[sl]
                for label, name in classes.items():
                    on = (part == label).sum(axis=1)
                    a = acc.setdefault(view["name"], {}).setdefault(phase, {}).setdefault(
                        name, {"frames": 0, "points": 0, "frames_with_one": 0})
                    a["frames"] += int(on.size)
                    a["points"] += int(on.sum())
                    a["frames_with_one"] += int((on > 0).sum())
    for phases in acc.values():
        for classes in phases.values():
            for a in classes.values():
                f = max(a["frames"], 1)
                a["points_per_frame"] = a["points"] / f
                a["share_of_frames_with_one"] = a["frames_with_one"] / f
    return acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", required=True, help="folder of samtm episode files")
    ap.add_argument("--num", type=int, default=0, help="the first N files only (0: all)")
    ap.add_argument("--points", type=int, default=32, help="grid points per view (ATM: 32)")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    files = sorted(glob.glob(os.path.join(args.demos, "*.safetensors")))
    if args.num:
        files = files[: args.num]
    if not files:
        sys.exit(f"grid_coverage: no episode files (*.safetensors) in {args.demos}")
    acc = coverage(files, args.points)
    print(f"{len(files)} episodes, {args.points} grid points per view")
    print("view          phase          class      points/frame  frames with >= 1")
    for view, phases in acc.items():
        for phase, classes in phases.items():
            for name, a in classes.items():
                print(f"{view:<13} {phase:<14} {name:<10} {a['points_per_frame']:12.2f}"
                      f"  {100 * a['share_of_frames_with_one']:5.1f} %")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"episodes": len(files), "points": args.points, "coverage": acc}, f, indent=1)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
