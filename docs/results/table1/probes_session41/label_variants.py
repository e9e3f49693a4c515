"""How well inverse models label the videos' actions, by feature set and phase (session 41).

Fits each variant on the first 5 episodes of DEMOS (ridge_labels.py's fit, ridge 1e-3, no cap)
and scores its labels against the other episodes' recorded actions, normalised by the 5 demos'
std as samtm-train normalises: all 7 dims, the translation per axis, the gripper, and the
translation's MSE by phase: the reach (before the recorded close; "push" marks the reach's
steps from a translation jump of more than 0.3 between two steps, i.e. a scripted push, and
the 3 after) and everything after the close. The "oracle" row reads the TCP's true
displacements (proprio[:3], which a video does not give) instead of the tracks: how much of the
error is the 2-D -> 3-D estimate and how much the controller's dynamics.

    label_variants.py DEMOS    # e.g. /work/data/t39q/demos
"""
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../../integrations/maniskill"))
import ridge_labels as rl  # noqa: E402


def oracle(ep):
    p = ep["proprio"]
    return np.concatenate([rl.change(p[:, :3], h) for h in rl.HORIZONS] + [p[:, 3:]], 1).astype(np.float64)


def phases(actions):
    """Per step: 0 reach, 1 push (in the reach), 2 after the close."""
    closed = actions[:, 6] < 0
    close = int(np.argmax(closed)) if closed.any() else len(actions)
    ph = np.where(np.arange(len(actions)) < close, 0, 2)
    jump = np.r_[0, np.linalg.norm(np.diff(actions[:, :3], axis=0), axis=1)]
    for t in np.nonzero((jump > 0.3) & (ph == 0))[0]:
        ph[t:min(t + 4, close)] = 1
    return ph


def load_small(path):
    """rl.load_episode with each view's points of a class replaced by two with the same
    centroid and spread (all that rl.group_features reads): 250 episodes fit in memory."""
    ep = rl.load_episode(path)
    for view in (rl.EXT, rl.WRIST):
        cls, pts = ep[f"tracks/{view}/class"], ep[f"tracks/{view}/points"]
        proxy, labels = [], []
        for c in np.unique(cls):
            p = pts[:, cls == c]
            m = p.mean(1)
            s = np.sqrt(((p - m[:, None]) ** 2).sum(-1).mean(1))
            off = np.stack([s, np.zeros_like(s)], -1)
            proxy += [m - off, m + off]
            labels += [c, c]
        ep[f"tracks/{view}/points"] = np.stack(proxy, 1)
        ep[f"tracks/{view}/class"] = np.array(labels, np.uint8)
    return ep


def main():
    files = sorted(glob.glob(os.path.join(sys.argv[1], "*.safetensors")))
    eps = [load_small(f) for f in files]
    demos, others = eps[:5], eps[5:]
    std = rl.action_stats(np.concatenate([d["actions"] for d in demos]))[1]
    variants = {
        "centroid (ridge_labels.py's default)": rl.fit(demos, 1e-3, kind="centroid")[0],
        "oracle: the TCP's true displacements": rl.fit_views(demos, 1e-3, [oracle])[0],
        "perspective, horizons -1 1 2 3 7 15 only": rl.fit_views(
            demos, 1e-3, [lambda ep: rl.features(ep, perspective=True)])[0],
        "perspective (--features perspective)": rl.fit(demos, 1e-3, kind="perspective")[0],
    }
    print(f"{sys.argv[1]}: fitted on 5, scored on {len(others)} episodes (normalised MSE)")
    print("| labels | all 7 | x | y | z | gripper | reach | push | after the close |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, label in variants.items():
        err, by = [], {0: [], 1: [], 2: []}
        for ep in others:
            e = ((label(ep) - ep["actions"]) / std) ** 2
            err.append(e)
            ph = phases(ep["actions"])
            for k in by:
                by[k].append(e[ph == k, :3])
        e = np.concatenate(err).mean(0)
        ph = [np.concatenate(by[k]).mean() for k in (0, 1, 2)]
        print(f"| {name} | {e.mean():.4f} | {e[0]:.4f} | {e[1]:.4f} | {e[2]:.4f} | {e[6]:.4f} | "
              + " | ".join(f"{v:.4f}" for v in ph) + " |")


if __name__ == "__main__":
    main()
