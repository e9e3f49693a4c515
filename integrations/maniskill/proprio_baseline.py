"""How much of the demos' actions proprio alone explains: a least-squares linear map from the
proprio at step t (and, with history, its change since step t-1) to the normalised action,
fitted on the training demos and scored on the held-out ones, in the units of the trainer's
validation action MSE (per-dimension mean/std of the training actions, std floor 0.01).

A policy whose validation MSE is no better than the history row has not shown that it uses
anything but its proprio history (the "copycat" shortcut: a delta-pose action is about the last
step's change of the TCP pose).

    proprio_baseline.py --demos DIR [--train 50] [--val 3]
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np
from safetensors.numpy import load_file


def features(proprio: np.ndarray, history: bool) -> np.ndarray:
    if not history:
        return proprio
    prev = np.concatenate([proprio[:1], proprio[:-1]])
    return np.concatenate([proprio, proprio - prev], axis=1)


def fit_and_score(train, val, history: bool) -> tuple[float, float]:
    x = np.concatenate([features(p, history) for p, _ in train])
    y = np.concatenate([a for _, a in train])
    mu, sd = x.mean(0), x.std(0) + 1e-6
    design = lambda z: np.c_[(z - mu) / sd, np.ones(len(z))]  # noqa: E731
    w = np.linalg.lstsq(design(x), y, rcond=None)[0]
    xv = np.concatenate([features(p, history) for p, _ in val])
    yv = np.concatenate([a for _, a in val])
    return float(((design(x) @ w - y) ** 2).mean()), float(((design(xv) @ w - yv) ** 2).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", required=True, help="folder of episode files (sorted by name, as the trainer does)")
    ap.add_argument("--train", type=int, default=50, help="the first N demos fit the map")
    ap.add_argument("--val", type=int, default=3, help="the next M demos score it")
    ap.add_argument("--json", default=None, help="also write the figures here")
    a = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(a.demos, "*.safetensors")))
    if len(files) < a.train + a.val:
        raise SystemExit(f"{a.demos} holds {len(files)} episodes; --train {a.train} --val {a.val} needs {a.train + a.val}")
    eps = [load_file(f) for f in files[: a.train + a.val]]
    missing = [os.path.basename(f) for f, e in zip(files, eps) if "actions" not in e]
    if missing:
        raise SystemExit(f"episodes without actions: {', '.join(missing)}")
    acts = np.concatenate([e["actions"] for e in eps[: a.train]])
    mean, std = acts.mean(0), np.maximum(acts.std(0), 0.01)
    norm = [(e["proprio"], (e["actions"] - mean) / std) for e in eps]
    train, val = norm[: a.train], norm[a.train:]
    out = {"train_demos": a.train, "val_demos": a.val,
           "mean_action_val_mse": float(np.concatenate([y for _, y in val]).__pow__(2).mean())}
    for name, history in (("proprio_now", False), ("proprio_and_last_change", True)):
        tr, va = fit_and_score(train, val, history)
        out[name] = {"train_mse": round(tr, 4), "val_mse": round(va, 4)}
    print(f"validation action MSE [normalised units], {a.train} demos fit, {a.val} held out:")
    print(f"  mean action                              {out['mean_action_val_mse']:.3f}")
    print(f"  linear in proprio at t                   {out['proprio_now']['val_mse']:.3f}")
    print(f"  linear in proprio at t and its change    {out['proprio_and_last_change']['val_mse']:.3f}")
    if a.json:
        tmp = a.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=2)
        os.replace(tmp, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
