"""Sanity step 2 between the state check and the vision policies: is what SAMTM's query points
say about the scene enough to clone the demos?

`state_policy_check.py` shows that a small MLP given the TCP pose, its last change and the true
tool and cube poses clones the 50 scripted demos (11-12 of 20 episodes). This check gives the
same MLP, instead of the true poses, what the SAMTM policy gets from its query points: points
sampled at random inside the simulator's segmentation masks of the external camera (the same
quotas as the table's SAMTM sampling: 16 gripper, 8 tool, 8 cube), in normalised image
coordinates, drawn afresh at every frame. `--points summary` replaces the raw points by their
per-class mean and covariance (an order-free summary); `--points raw` keeps them in the random
order the policy sees. Closed loop renders the external camera at every step.

A success here says the points carry what the reach needs and a failing SAMTM policy fails at
extracting it; a failure says the representation itself loses it.

    points_policy_check.py --demos DIR [--points raw|summary] [--train 50] [--episodes 20]
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import samtm_episode  # noqa: E402
import scene  # noqa: E402
from state_policy_check import fit_mlp, write_json  # noqa: E402

TASK = "PullCubeTool-v1"
VIEW = "base_camera"
QUOTAS = [(1, 16), (2, 8), (3, 8)]  # (class label, points): gripper, tool, cube
SIZE = 128.0


def sample_points(seg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(32, 2) points in (x, y) / 128, `QUOTAS` per class; a class missing from the mask gives
    points at (-1, -1) (the policy's redistribution is not modelled; it is rare on this view)."""
    out = []
    for label, n in QUOTAS:
        rows, cols = np.nonzero(seg == label)
        if len(rows) == 0:
            out.append(np.full((n, 2), -1.0, np.float32))
            continue
        pick = rng.integers(0, len(rows), n)
        out.append(np.stack([(cols[pick] + 0.5) / SIZE, (rows[pick] + 0.5) / SIZE], 1).astype(np.float32))
    return np.concatenate(out)


def point_features(points: np.ndarray, mode: str) -> np.ndarray:
    if mode == "raw":
        return points.reshape(-1)
    parts, start = [], 0
    for _, n in QUOTAS:
        p = points[start:start + n]
        start += n
        c = np.cov(p.T) if n > 1 else np.zeros((2, 2))
        parts.append(np.concatenate([p.mean(0), [c[0, 0] * 100, c[1, 1] * 100, c[0, 1] * 100]]))
    return np.concatenate(parts).astype(np.float32)


def features(proprio, prev, points, mode) -> np.ndarray:
    return np.concatenate([proprio[:7], (proprio[:7] - prev[:7]) * 10, point_features(points, mode)]).astype(np.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", required=True, help="folder of action-labelled episode files")
    ap.add_argument("--points", choices=["raw", "summary"], default="raw")
    ap.add_argument("--train", type=int, default=50)
    ap.add_argument("--val", type=int, default=3)
    ap.add_argument("--samplings", type=int, default=8, help="point samplings per training frame")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=100_000)
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--min-std", type=float, default=0.1)
    ap.add_argument("--raw-points", action="store_true",
                    help="feed the point coordinates unstandardised (0..1), as the policy's head gets its tracks; "
                         "proprio features stay standardised")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    files = sorted(glob.glob(os.path.join(a.demos, "*.safetensors")))[: a.train + a.val]
    xs, ys = [], []
    for path in files:
        _, t = samtm_episode.read_episode(path)
        proprio, actions, seg = t["proprio"], t["actions"], t[f"obs/{VIEW}/seg"]
        rows_x, rows_y = [], []
        for i in range(len(actions)):
            for _ in range(a.samplings):
                rows_x.append(features(proprio[i], proprio[max(i - 1, 0)], sample_points(seg[i], rng), a.points))
                rows_y.append(actions[i])
        xs.append(np.stack(rows_x))
        ys.append(np.stack(rows_y).astype(np.float32))
    x_tr, y_tr = np.concatenate(xs[: a.train]), np.concatenate(ys[: a.train])
    x_va, y_va = np.concatenate(xs[a.train:]), np.concatenate(ys[a.train:])
    xm, xsd = x_tr.mean(0), np.maximum(x_tr.std(0), 1e-3)
    if a.raw_points:
        xm[14:], xsd[14:] = 0.0, 1.0  # after the 7 pose and 7 velocity features
    ym, ysd = y_tr.mean(0), np.maximum(y_tr.std(0), a.min_std)
    norm_x = lambda v: torch.tensor((v - xm) / xsd)  # noqa: E731
    X, Y = norm_x(x_tr), torch.tensor((y_tr - ym) / ysd)
    Xv, Yv = norm_x(x_va), torch.tensor((y_va - ym) / ysd)
    net, val, mean_val, _, secs = fit_mlp(X, Y, Xv, Yv, a.steps, a.batch)
    print(f"trained {a.steps} x {a.batch} in {secs:.0f} s on {len(X) // a.samplings} frames: "
          f"validation MSE {val:.4f} (mean action {mean_val:.4f})", flush=True)

    env = scene.make_env(TASK, "pd_ee_delta_pose", render=True)
    u = env.unwrapped
    import collect

    results = []
    for k in range(a.episodes):
        seed = a.seed_start + k
        env.reset(seed=seed)
        lut = scene.label_lut(env, scene.load_task(TASK))
        prev = collect.proprio_of(u)
        success_step = None
        for t in range(a.horizon):
            obs = u.get_obs()
            ids = obs["sensor_data"][VIEW]["segmentation"][0, ..., 0].cpu().numpy().astype(np.int64)
            seg = lut[np.clip(ids, 0, len(lut) - 1)]
            p = collect.proprio_of(u)
            x = features(p, prev, sample_points(seg, rng), a.points)
            prev = p
            with torch.no_grad():
                y = net(norm_x(x[None]))[0].numpy() * ysd + ym
            env.step(np.clip(y, -1, 1).astype(np.float32))
            if bool(np.asarray(u.evaluate()["success"].cpu()).reshape(-1)[0]):
                success_step = t + 1
                break
        results.append({"seed": seed, "success": success_step is not None, "steps": success_step})
        print(f"seed {seed}: {'success at step ' + str(success_step) if success_step else 'failure'}", flush=True)
    n_ok = sum(r["success"] for r in results)
    summary = {"demos": a.train, "points": a.points, "steps": a.steps, "batch": a.batch, "validation_mse": val,
               "mean_action_mse": mean_val, "success": n_ok, "episodes": a.episodes, "horizon": a.horizon,
               "episodes_detail": results}
    print(f"points policy ({a.points}, {a.train} demos): {n_ok}/{a.episodes} successes at horizon {a.horizon}")
    if a.json:
        write_json(a.json, summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
