"""Pseudo-labels for action-free videos from a linear inverse model of their tracks.

    ridge_labels.py --demos DIR --out FILE [--num-demos 5] [--ridge 1e-3] [--score N]
                    [--cap-translation] [--features centroid|perspective]

Fits one ridge regression on the first `--num-demos` episodes of DIR (by file name: the
action-labelled demos of Table 1) from what the tracks show of the TCP's next move to the
recorded action, and writes the action it infers for every step of every other episode
into FILE, for `samtm-train policy --pseudo-labels FILE` (the other episodes' recorded
actions are never read, except by `--score`, a diagnosis).

Features per step t (the episodes' tracks of all their tracked points, as a point tracker on
the videos would give; the groups are segmentation classes: gripper, tool and cube on the
external camera, the table on the wrist camera, whose motion is the camera's own): each group's
centroid displacement and spread change from t-1 to t and from t to t+h for h in 1, 2, 3, 7,
15, the displacements times the centroid's image position (the image Jacobian changes across
the image) and the centroid itself; plus the proprio without the TCP position (orientation and
fingers, what a video's robot state gives; the rotation and gripper commands follow them).

With `--features perspective` (session 41), each group's displacements and spread change also
divided by its spread, and three fits averaged, each on one set of horizons (PERSPECTIVE_HORIZONS):
a group's image motion for a given move shrinks with its depth, and its spread is its inverse
depth, so motion / spread is the move in the world (up to the camera's constant), which the
bilinear terms above only approximate. On probe Q's demos (pushed reaches) the labels' MSE
falls from 0.0121 to 0.0047 (reach 0.0205 -> 0.0078), on probe G's from 0.0085 to 0.0036.

With `--cap-translation`, a label's translation (the first 3 values) is scaled down where its
norm exceeds the largest in the fitted demos: the scripted controller caps its step there, and
a labelled move faster than any demo's teaches the policy a faster transport than the demos'.

FILE: safetensors, one F32 (T, 7) tensor per labelled episode named by its file stem, and the
metadata `fitted_on` (JSON list of the demos' stems) that samtm-train checks against its own
demos. Written atomically (a temporary file renamed).
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

EXT, WRIST = "base_camera", "hand_camera"
# The wrist view's table points only: its gripper, tool and cube points add nothing (the
# fingers stand still in that view; idm_probe.py, session 29).
GROUPS = [(EXT, 1), (EXT, 2), (EXT, 3), (WRIST, 0)]
HORIZONS = [-1, 1, 2, 3, 7, 15]
# `--features perspective`: one fit per set, their labels averaged (their errors differ by phase).
PERSPECTIVE_HORIZONS = [HORIZONS, [-2, -1, 1, 2, 3, 5, 7, 15], [-1, 1, 2, 3]]
FEATURES = ("centroid", "perspective")
TCP_POSITION = 3  # proprio[:3] is the TCP's world position, which videos do not give


def load_episode(path):
    """The tensors the features and the fit read (not the images): proprio, tracks, and the
    actions where the file has them."""
    with safe_open(path, "np") as f:
        keys = [k for k in f.keys() if k in ("actions", "proprio") or k.startswith("tracks/")]
        return {k: f.get_tensor(k) for k in keys}


def change(x, h):
    """Per step t, x's change over horizon h: x[t + h] - x[t] for h > 0, x[t] - x[t + h] for
    h < 0, the indices clamped to the episode."""
    steps = len(x)
    a = np.clip(np.arange(steps) + min(h, 0), 0, steps - 1)
    b = np.clip(np.arange(steps) + max(h, 0), 0, steps - 1)
    return x[b] - x[a]


def group_features(ep, view, cls, horizons=HORIZONS, with_position=True, perspective=False):
    """(T, F) per-step motion features of one group of tracked points; with `perspective`, the
    motion also divided by the group's spread (its inverse depth)."""
    pts = ep[f"tracks/{view}/points"]
    pts = pts[:, ep[f"tracks/{view}/class"] == cls]
    steps = len(pts)
    if pts.shape[1] == 0:
        return np.zeros((steps, 0), np.float32)
    centre = pts.mean(1)
    spread = np.sqrt(((pts - centre[:, None]) ** 2).sum(-1).mean(1))
    out = []
    for h in horizons:
        d = change(centre, h)
        grow = change(spread, h)[:, None]
        out += [d, grow]
        if with_position:
            out += [d * centre[:, :1], d * centre[:, 1:]]
        if perspective:
            inv = 1.0 / np.maximum(spread, 1e-4)[:, None]
            out += [d * inv, grow * inv]
    if with_position:
        out.append(centre)
    return np.concatenate(out, 1)


def features(ep, groups=GROUPS, horizons=HORIZONS, with_position=True, proprio=True,
             perspective=False):
    f = [group_features(ep, v, c, horizons, with_position, perspective) for v, c in groups]
    if proprio:
        f.append(ep["proprio"][:, TCP_POSITION:])
    return np.concatenate(f, 1).astype(np.float64)


class Ridge:
    """Standardised inputs, an unpenalised bias, targets in the demos' normalised units."""

    def __init__(self, x, y, ridge):
        self.mu, self.sd = x.mean(0), x.std(0) + 1e-6
        a = self._design(x)
        reg = ridge * len(a) * np.eye(a.shape[1])
        reg[-1, -1] = 0.0
        self.w = np.linalg.solve(a.T @ a + reg, a.T @ y)

    def _design(self, x):
        return np.concatenate([(x - self.mu) / self.sd, np.ones((len(x), 1))], 1)

    def __call__(self, x):
        return self._design(x) @ self.w


def action_stats(actions):
    """Mean and std per action dim (std at least 1e-2, as samtm-train's `min_action_std`)."""
    return actions.mean(0), np.maximum(actions.std(0), 1e-2)


def cap_translation(actions, cap):
    """`actions` with each row's translation (its first 3 values) scaled to norm <= `cap`."""
    norm = np.linalg.norm(actions[:, :3], axis=1, keepdims=True)
    out = actions.copy()
    out[:, :3] *= np.minimum(1.0, cap / np.maximum(norm, 1e-12))
    return out


def fit(demos, ridge, cap=False, kind="centroid"):
    """The labeller fitted on `demos` (`kind`: one of FEATURES) and the actions' (mean, std)."""
    if kind not in FEATURES:
        raise ValueError(f"features {kind!r}: expected one of {', '.join(FEATURES)}")
    if kind == "perspective":
        views = [lambda ep, h=h: features(ep, horizons=h, perspective=True) for h in PERSPECTIVE_HORIZONS]
    else:
        views = [features]
    return fit_views(demos, ridge, views, cap)


def fit_views(demos, ridge, views, cap=False):
    """One ridge per feature function in `views` (episode -> (T, F)) fitted on `demos`, their
    labels averaged, and the actions' (mean, std)."""
    acts = np.concatenate([d["actions"] for d in demos])
    mean, std = action_stats(acts)
    models = [(f, Ridge(np.concatenate([f(d) for d in demos]), (acts - mean) / std, ridge)) for f in views]
    top = float(np.linalg.norm(acts[:, :3], axis=1).max())

    def label(ep):
        a = np.mean([m(f(ep)) for f, m in models], 0) * std + mean
        a = np.clip(a, -1.0, 1.0)  # the controller's action range
        return (cap_translation(a, top) if cap else a).astype(np.float32)

    return label, (mean, std)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", required=True, help="the episodes folder (sorted by file name)")
    ap.add_argument("--out", required=True, help="the labels file to write (.safetensors)")
    ap.add_argument("--num-demos", type=int, default=5, help="action-labelled demos to fit on")
    ap.add_argument("--ridge", type=float, default=1e-3)
    ap.add_argument("--score", type=int, default=0,
                    help="diagnosis: MSE of the labels against the first N other episodes' "
                         "recorded actions, in the demos' normalised units")
    ap.add_argument("--cap-translation", action="store_true",
                    help="scale a label's translation down to the largest norm in the fitted demos")
    ap.add_argument("--features", choices=FEATURES, default="centroid",
                    help="centroid: the groups' motion (sessions 29-40); perspective: also the "
                         "motion over each group's spread, three horizon sets averaged")
    args = ap.parse_args()
    files = sorted(glob.glob(os.path.join(args.demos, "*.safetensors")))
    if len(files) <= args.num_demos:
        raise SystemExit(f"{args.demos}: {len(files)} episodes, need more than {args.num_demos}")
    stem = lambda f: os.path.basename(f)[: -len(".safetensors")]
    demos = [load_episode(f) for f in files[: args.num_demos]]
    label, (mean, std) = fit(demos, args.ridge, args.cap_translation, args.features)
    out, se, n = {}, np.zeros(7), 0
    for i, f in enumerate(files[args.num_demos:]):
        ep = load_episode(f)
        out[stem(f)] = label(ep)
        if i < args.score and "actions" in ep:
            se += (((out[stem(f)] - ep["actions"]) / std) ** 2).sum(0)
            n += len(ep["actions"])
        print(f"\rlabelled {i + 1}/{len(files) - args.num_demos}", end="", flush=True)
    print()
    meta = {"fitted_on": json.dumps([stem(f) for f in files[: args.num_demos]]),
            "labeller": f"ridge_labels.py ridge={args.ridge} features={args.features}"
                        f"{' cap-translation' if args.cap_translation else ''}"}
    tmp = args.out + ".tmp"
    save_file(out, tmp, metadata=meta)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}: {len(out)} episodes")
    if n:
        per = se / n
        print(f"labels' MSE against the recorded actions (normalised, {args.score} episodes): "
              f"{per.mean():.4f}; per dim " + " ".join(f"{v:.4f}" for v in per))


if __name__ == "__main__":
    main()
