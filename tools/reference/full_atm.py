#!/usr/bin/env python3
"""Full-size ATM check, Python side (driven by check_full_atm.sh).

  full_atm.py write --out DIR    random full-size ATM weights as official .ckpt files
                                 (DIR/planner.ckpt in bf16, DIR/policy.ckpt f32 with int64
                                 num_batches_tracked, the aliased proprio key and its own f32
                                 track.* copy) and the reference io: DIR/io.safetensors
  full_atm.py verify --dir DIR   the reference loads the converted DIR/ckpt and reproduces DIR/io

The outputs are computed with the planner's weights rounded to bf16 (what the planner file holds
and what the converter must pick over the policy file's own track.* copy).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from samtm_ref import ATM_BC_POLICY, ATM_PLANNER, ATM_POLICY, TrackPolicy, double_grid  # noqa: E402
from samtm_ref.checkpoint import load_checkpoint  # noqa: E402
from samtm_ref.init import balance_head_, calibrate_batchnorm_, randomize_  # noqa: E402
from samtm_ref.rollout import calibrate_outputs_, policy_outputs  # noqa: E402

ALIAS = "extra_encoder.proprio_mlp.0."


def inputs(gen, dims, steps, batch):
    io = {}
    for v in range(dims.num_views):
        io[f"images_v{v}"] = torch.randint(0, 256, (steps, batch, 3, dims.image_size, dims.image_size), generator=gen).float()
    for v in range(dims.num_views):
        io[f"points_v{v}"] = double_grid(dims.num_points).expand(batch, -1, -1).contiguous()
    for g, d in enumerate(dims.proprio_dims):
        io[f"proprio_{g}"] = torch.randn(steps, batch, d, generator=gen)
    io["task"] = torch.randn(batch, dims.task_dim, generator=gen)
    return io


def write(out: Path, steps: int, batch: int, seed: int, variant: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    dims = ATM_BC_POLICY if variant == "bc" else ATM_POLICY
    model = TrackPolicy(dims, ATM_PLANNER)
    randomize_(model, gen)
    io = inputs(gen, dims, steps, batch)
    calibrate_batchnorm_(model.image_encoders, [io[f"images_v{v}"].flatten(0, 1) for v in range(dims.num_views)], gen)
    balance_head_(model)
    model.eval()
    calibrate_outputs_(model, io)

    policy_sd = dict(model.state_dict())  # f32 track.* as trained, int64 BN counters
    last = f"extra_encoder.encoders.{len(dims.proprio_dims) - 1}.0."
    for p in ("weight", "bias"):
        policy_sd[ALIAS + p] = policy_sd[last + p]  # the same tensor, as in the official module
    planner_sd = {k: v.to(torch.bfloat16) for k, v in model.track.state_dict().items()}
    torch.save(policy_sd, out / "policy.ckpt")
    torch.save(planner_sd, out / "planner.ckpt")

    rounded = {k: v.to(torch.float32) for k, v in planner_sd.items()}
    model.track.load_state_dict(rounded)
    io.update(policy_outputs(model, io))
    save_file(io, str(out / "io.safetensors"))
    acts = io["actions"]
    print(
        f"wrote {out}: {steps} steps, batch {batch}, variant {variant}; "
        f"tracks std {io['tracks_v0'].std():.3f}, actions std {acts.std():.3f}, |a|>=1 {(acts.abs() >= 1).float().mean():.0%}"
    )


def verify(d: Path) -> int:
    _cfg, _planner, policy = load_checkpoint(d / "ckpt")
    io = load_file(str(d / "io.safetensors"))
    got = policy_outputs(policy, {k: v for k, v in io.items() if not k.startswith(("tracks_", "actions"))})
    worst = max((got[k] - io[k]).abs().max().item() for k in got)
    print(f"reference on the converted checkpoint: max abs diff {worst:.3g}")
    return 0 if worst < 1e-5 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("--out", type=Path, required=True)
    w.add_argument("--steps", type=int, default=12, help="> window (10), so the history is truncated")
    w.add_argument("--batch", type=int, default=1)
    w.add_argument("--seed", type=int, default=7)
    w.add_argument("--variant", choices=("atm", "bc"), default="atm")
    v = sub.add_parser("verify")
    v.add_argument("--dir", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(2)
    if args.cmd == "write":
        write(args.out, args.steps, args.batch, args.seed, args.variant)
        return 0
    return verify(args.dir)


if __name__ == "__main__":
    sys.exit(main())
