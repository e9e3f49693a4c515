"""How well linear inverse models label the videos' actions from their true tracks (session 29).

The pseudo-label path of session 27 uses the table's plan head, trained with --oracle-tracks on
the 5 demos, as the inverse model: its labels' MSE against the recorded actions is 0.040 on the
242 other episodes (normalised units, all 7 action dims). This fits ridge regressions on the
same 5 demos (integrations/maniskill/ridge_labels.py's features, in variants) and scores
their labels on all the other episodes with the same normalisation.

usage: idm_probe.py --demos DIR
"""
import argparse, glob, os, sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "../../../../integrations/maniskill"))
import ridge_labels as rl  # noqa: E402

ALL = 255  # a proxy class: every tracked point of a view
ALL_GROUPS = rl.GROUPS + [(rl.WRIST, 1), (rl.WRIST, 2), (rl.WRIST, 3)]
VARIANTS = {
    "ridge_labels.py (external groups + wrist table, h -1 1 2 3 7 15, bilinear, proprio)": {},
    "+ the wrist view's gripper, tool, cube": dict(groups=ALL_GROUPS),
    "h -1 1 2 3": dict(horizons=[-1, 1, 2, 3]),
    "no bilinear terms": dict(with_position=False),
    "no proprio": dict(proprio=False),
    "no masks: the wrist view's points, all together": dict(groups=[(rl.WRIST, ALL)]),
    "no masks: every point of each view": dict(groups=[(rl.EXT, ALL), (rl.WRIST, ALL)]),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", required=True)
    ap.add_argument("--num", type=int, default=250)
    args = ap.parse_args()
    files = sorted(glob.glob(f"{args.demos}/*.safetensors"))[: args.num]
    eps = []
    for i, f in enumerate(files):
        e = rl.load_episode(f)
        # Keep the centroid inputs small: per view only the class ids and the points' mean per
        # class are needed, so reduce the points to one per class now.
        for view in (rl.EXT, rl.WRIST):
            cls = e[f"tracks/{view}/class"]
            keep = np.unique(cls)
            pts = e[f"tracks/{view}/points"]
            # centroid and spread are all group_features reads: store a 2-point proxy per
            # class with the same centroid and spread (centre +- spread along x)
            proxy, pc = [], []
            for c in keep:
                p = pts[:, cls == c]
                m = p.mean(1)
                s = np.sqrt(((p - m[:, None]) ** 2).sum(-1).mean(1))
                off = np.stack([s, np.zeros_like(s)], -1)
                proxy += [m - off, m + off]
                pc += [c, c]
            # and class ALL: every point of the view
            m = pts.mean(1)
            s = np.sqrt(((pts - m[:, None]) ** 2).sum(-1).mean(1))
            off = np.stack([s, np.zeros_like(s)], -1)
            proxy += [m - off, m + off]
            pc += [ALL, ALL]
            e[f"tracks/{view}/points"] = np.stack(proxy, 1)
            e[f"tracks/{view}/class"] = np.array(pc, np.uint8)
        eps.append(e)
        print(f"\rread {i + 1}/{len(files)}", end="", flush=True, file=sys.stderr)
    print(file=sys.stderr)
    demos, others = eps[:5], eps[5:]
    acts = np.concatenate([d["actions"] for d in demos])
    mean, std = rl.action_stats(acts)
    lo, hi = -1.0, 1.0  # as ridge_labels.py: the controller's action range
    yt = np.concatenate([(e["actions"] - mean) / std for e in others])
    print(f"fit on the first 5 of {len(eps)} demos, scored on the other {len(others)}")
    print("| features | ridge | labels' MSE (7 dims) | x | y | z | rx | ry | rz | gripper | worst 5 % of episodes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, kw in VARIANTS.items():
        xf = np.concatenate([rl.features(d, **kw) for d in demos])
        xo = [rl.features(e, **kw) for e in others]
        for ridge in [1e-3, 1e-2, 1e-1, 1.0]:
            model = rl.Ridge(xf, (acts - mean) / std, ridge)
            preds = [(np.clip(model(x) * std + mean, lo, hi) - mean) / std for x in xo]
            p = np.concatenate(preds)
            per = ((p - yt) ** 2).mean(0)
            ep_mse = np.array([((q - (e["actions"] - mean) / std) ** 2).mean() for q, e in zip(preds, others)])
            worst = np.sort(ep_mse)[-max(1, len(ep_mse) // 20):].mean()
            print(f"| {name} | {ridge:g} | {per.mean():.4f} | " + " | ".join(f"{v:.3f}" for v in per) + f" | {worst:.3f} |", flush=True)


if __name__ == "__main__":
    main()
