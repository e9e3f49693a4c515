#!/usr/bin/env python3
"""Writes the golden fixtures of FIXTURES.md to models/tests/fixtures/<case>/ (deterministic).

Usage: make_fixtures.py [--out DIR] [--check]   (--check: regenerate to a temp dir and compare)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from samtm_ref import PlannerDims, PolicyDims, TrackPlanner, TrackPolicy, double_grid  # noqa: E402
from samtm_ref.config import to_dict  # noqa: E402
from samtm_ref.export import export_state_dict  # noqa: E402
from samtm_ref.init import balance_head_, calibrate_batchnorm_, randomize_, scale_output_  # noqa: E402
from samtm_ref.rollout import TRACK_RMS, calibrate_outputs_, policy_outputs  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO / "models" / "tests" / "fixtures"
BATCH = 2
STEPS = 4

PLANNER_CASE = PlannerDims(
    image_size=64, patch_size=16, num_points=8, horizon=16, track_patch=4,
    width=64, depth=2, heads=4, head_dim=16, mlp_dim=256, task_dim=32,
)
# The planner inside the policy cases is smaller still, to keep each case well under 2 MB.
POLICY_PLANNER = PlannerDims(
    image_size=48, patch_size=16, num_points=8, horizon=16, track_patch=4,
    width=32, depth=2, heads=2, head_dim=16, mlp_dim=64, task_dim=32,
)
POLICY_BASE = dict(
    image_size=48, num_views=2, num_points=8, horizon=16, patch_mid_channels=8,
    spatial_width=32, spatial_depth=2, spatial_heads=2, spatial_head_dim=16, spatial_mlp_dim=64,
    shared_point_dims=8, spatial_out_dim=16, temporal_width=16, temporal_depth=2, temporal_heads=2,
    temporal_head_dim=8, temporal_mlp_dim=32, window=3, head_hidden=64, action_dim=7, chunk=1,
    proprio_dims=(7, 2), task_dim=32, zero_tracks=False, language_token=False,
)
POLICY_CASES = {
    "policy_atm": dict(seed=2, policy=dict(), grid_points=True),
    "policy_bc": dict(seed=3, policy=dict(zero_tracks=True, language_token=True), grid_points=True),
    "policy_chunk": dict(seed=4, policy=dict(chunk=4), grid_points=False),
}


def images(gen, *shape):
    return torch.randint(0, 256, shape, generator=gen).to(torch.float32)


def planner_case(gen):
    d = PLANNER_CASE
    model = TrackPlanner(d)
    randomize_(model, gen)
    model.eval()
    inputs = {
        "image": images(gen, BATCH, 3, d.image_size, d.image_size),
        "points": torch.rand(BATCH, d.num_points, 2, generator=gen),
        "task": torch.randn(BATCH, d.task_dim, generator=gen),
    }
    with torch.no_grad():
        scale_output_(model.track_decoder, model(inputs["image"], inputs["points"], inputs["task"])[0], TRACK_RMS)
        tracks, recon = model(inputs["image"], inputs["points"], inputs["task"])
    spec = {"case": "planner", "planner": to_dict(d)}
    return export_state_dict(model), {**inputs, "tracks": tracks, "recon": recon}, spec


def policy_case(name, gen):
    cfg = POLICY_CASES[name]
    d = PolicyDims(**{**POLICY_BASE, **cfg["policy"]})
    model = TrackPolicy(d, POLICY_PLANNER)
    randomize_(model, gen)
    v, g = d.num_views, len(d.proprio_dims)
    io = {}
    for i in range(v):
        io[f"images_v{i}"] = images(gen, STEPS, BATCH, 3, d.image_size, d.image_size)
    for i in range(v):
        pts = double_grid(d.num_points).expand(BATCH, -1, -1) if cfg["grid_points"] else torch.rand(
            BATCH, d.num_points, 2, generator=gen
        )
        io[f"points_v{i}"] = pts.contiguous()
    for j, dim in enumerate(d.proprio_dims):
        io[f"proprio_{j}"] = torch.randn(STEPS, BATCH, dim, generator=gen)
    io["task"] = torch.randn(BATCH, d.task_dim, generator=gen)
    calibrate_batchnorm_(model.image_encoders, [io[f"images_v{i}"].flatten(0, 1) for i in range(v)], gen)
    balance_head_(model)
    model.eval()
    calibrate_outputs_(model, io)

    io.update(policy_outputs(model, io))
    spec = {"case": name, "planner": to_dict(POLICY_PLANNER), "policy": to_dict(d)}
    return export_state_dict(model), io, spec


def write_case(out_root: Path, name: str, weights, io, spec) -> None:
    out_root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out_root))
    try:
        save_file(weights, str(tmp / "weights.safetensors"))
        save_file({k: t.contiguous() for k, t in io.items()}, str(tmp / "io.safetensors"))
        (tmp / "spec.json").write_text(json.dumps(spec, indent=2) + "\n")
        final = out_root / name
        if final.exists():
            old = out_root / f".{name}.old"
            shutil.rmtree(old, ignore_errors=True)
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def summary(name, io) -> str:
    keys = ["tracks", "recon"] if name == "planner" else ["tracks_v0", "actions", "actions_window"]
    parts = []
    for k in keys:
        t = io[k]
        sat = (t.abs() >= 1.0).float().mean().item()
        parts.append(f"{k} {tuple(t.shape)} std {t.std():.3f} |x|>=1 {sat:.0%}")
    return f"{name}: " + "; ".join(parts)


def build_all():
    torch.manual_seed(0)
    cases = {"planner": planner_case(torch.Generator().manual_seed(1))}
    for name, cfg in POLICY_CASES.items():
        cases[name] = policy_case(name, torch.Generator().manual_seed(cfg["seed"]))
    return cases


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--check", action="store_true", help="compare a fresh build with the files in --out")
    args = ap.parse_args()
    torch.set_num_threads(2)
    cases = build_all()
    if args.check:
        bad = 0
        for name, (weights, io, _spec) in cases.items():
            for fname, fresh in (("weights.safetensors", weights), ("io.safetensors", io)):
                stored = load_file(str(args.out / name / fname))
                if set(stored) != set(fresh):
                    print(f"{name}/{fname}: key sets differ")
                    bad += 1
                    continue
                diff = max((stored[k] - fresh[k]).abs().max().item() for k in fresh)
                if diff > 1e-5:
                    print(f"{name}/{fname}: max abs diff {diff:.3g}")
                    bad += 1
        print("fixtures match" if not bad else f"{bad} fixture files differ")
        return 1 if bad else 0
    for name, (weights, io, spec) in cases.items():
        write_case(args.out, name, weights, io, spec)
        size = sum(f.stat().st_size for f in (args.out / name).iterdir())
        print(f"{summary(name, io)}; {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
