"""PyTorch baseline for `samtm-train bench`: training samples per second of the reference
planner and policy (tools/reference/samtm_ref), same dimensions, batch and loss as the candle run.

Prints one JSON line per network on stdout, nothing else:
{"net": "planner"|"policy", "impl": "pytorch", "samples_per_s": .., "step_ms": .., "batch": ..}
A policy sample is one window step (B x W per batch), as in samtm-train. The policy's tracks are
given (samtm-train caches the frozen planner's tracks), so only the policy is trained here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools" / "reference"))
from samtm_ref.config import planner_from_dict, policy_from_dict  # noqa: E402
from samtm_ref.planner import TrackPlanner  # noqa: E402
from samtm_ref.policy import TrackPolicy  # noqa: E402


def timed(step, warmup: int, iters: int) -> float:
    for _ in range(warmup):
        step()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    return (time.perf_counter() - t0) / iters


def planner_bench(pd, raw, batch, warmup, iters):
    net = TrackPlanner(pd, dropout=raw.get("dropout", 0.2), mask_ratio=raw.get("mask_ratio", 0.5))
    net.train()
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4, weight_decay=1e-4)
    s, p = pd.image_size // pd.patch_size, pd.patch_size
    image = torch.rand(batch, 3, pd.image_size, pd.image_size) * 255
    points = torch.rand(batch, pd.num_points, 2)
    task = torch.zeros(batch, pd.task_dim)
    target = torch.rand(batch, pd.horizon, pd.num_points, 2)
    x = (image / 255.0 - 0.5) / 0.5
    patches = x.reshape(batch, 3, s, p, s, p).permute(0, 2, 4, 3, 5, 1).reshape(batch, s * s, p * p * 3)

    def step():
        tracks, recon = net(image, points, task)
        loss = 10 * torch.nn.functional.mse_loss(tracks, target) + torch.nn.functional.mse_loss(recon, patches)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()

    return timed(step, warmup, iters)


def policy_bench(pd, qd, batch, window, warmup, iters):
    net = TrackPolicy(qd, pd)
    net.train()
    params = [p for n, p in net.named_parameters() if p.requires_grad and not n.startswith("track.")]
    opt = torch.optim.AdamW(params, lr=5e-4, weight_decay=1e-4)
    b, w, v = batch, window, qd.num_views
    images = [torch.rand(b * w, 3, qd.image_size, qd.image_size) * 255 for _ in range(v)]
    tracks = torch.rand(b * w, v, qd.horizon, qd.num_points, 2)
    proprio = [torch.randn(b * w, d) for d in qd.proprio_dims]
    task = torch.zeros(b * w, qd.task_dim)
    target = torch.randn(b, w, qd.chunk, qd.action_dim)

    def step():
        guided = net._guided_tracks(tracks)
        sp = net.spatial(images, guided, task)
        tok = net.step_tokens(sp, proprio, task)
        cls = net.temporal(tok.reshape(b, w, *tok.shape[1:]))
        out = net.head(cls, guided.reshape(b, w, *guided.shape[1:]))
        loss = torch.nn.functional.mse_loss(out, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 100.0)
        opt.step()

    return timed(step, warmup, iters)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--planner", required=True, help="PlannerConfig JSON")
    ap.add_argument("--policy", required=True, help="PolicyConfig JSON")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--policy-batch", type=int, default=4)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    raw_p = json.loads(a.planner)
    raw_q = json.loads(a.policy)
    pd = planner_from_dict(raw_p)
    qd = policy_from_dict(raw_q)
    t = planner_bench(pd, raw_p, a.batch, a.warmup, a.iters)
    print(json.dumps({"net": "planner", "impl": "pytorch", "samples_per_s": a.batch / t, "step_ms": t * 1e3, "batch": a.batch}))
    t = policy_bench(pd, qd, a.policy_batch, a.window, a.warmup, a.iters)
    n = a.policy_batch * a.window
    print(json.dumps({"net": "policy", "impl": "pytorch", "samples_per_s": n / t, "step_ms": t * 1e3, "batch": n}))


if __name__ == "__main__":
    main()
