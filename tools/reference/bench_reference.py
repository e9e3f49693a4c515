#!/usr/bin/env python3
"""Times the PyTorch reference (eval, no grad, batch 1 by default, 2 threads): the planner on all
views as one batch (as ATM's act() does), the policy step after the planner (spatial + temporal
with a full history window + head), and the full control step (both).

  bench_reference.py --ckpt DIR            weights and dims from a samtm checkpoint directory
  bench_reference.py --preset atm|atm-bc   random weights at the ATM dimensions

Prints one JSON object per stage on stdout:
  {"preset": ..., "stage": "planner"|"policy"|"step", "impl": "pytorch", "p50_ms": ..., "p99_ms": ...}
`samtm-bench infer` runs this next to candle on the same weights.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from samtm_ref import ATM_BC_POLICY, ATM_PLANNER, ATM_POLICY, TrackPolicy, double_grid  # noqa: E402
from samtm_ref.checkpoint import load_checkpoint  # noqa: E402

PRESETS = {"atm": ATM_POLICY, "atm-bc": ATM_BC_POLICY}


def query_points(n: int, batch: int, gen: torch.Generator) -> torch.Tensor:
    try:
        pts = double_grid(n)
    except ValueError:
        pts = torch.rand(n, 2, generator=gen)
    return pts.expand(batch, -1, -1).contiguous()


def percentile(sorted_ms: list[float], q: float) -> float:
    i = min(len(sorted_ms) - 1, max(0, round(q / 100 * (len(sorted_ms) - 1))))
    return sorted_ms[i]


def time_it(fn, warmup: int, iters: int) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    ms.sort()
    return percentile(ms, 50), percentile(ms, 99)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", type=Path, help="samtm checkpoint directory")
    src.add_argument("--preset", choices=sorted(PRESETS), help="random weights at these dimensions")
    ap.add_argument("--name", help="preset name to report (default: config.json's preset, or --preset)")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--stages", default="planner,policy,step")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    if args.ckpt is not None:
        cfg, _planner, model = load_checkpoint(args.ckpt)
        name = args.name or cfg.get("preset", args.ckpt.name)
    else:
        model = TrackPolicy(PRESETS[args.preset], ATM_PLANNER).eval()
        name = args.name or args.preset
    d, b = model.dims, args.batch
    gen = torch.Generator().manual_seed(0)
    images = [torch.randint(0, 256, (b, 3, d.image_size, d.image_size), generator=gen).float() for _ in range(d.num_views)]
    points = [query_points(d.num_points, b, gen) for _ in range(d.num_views)]
    proprio = [torch.randn(b, g, generator=gen) for g in d.proprio_dims]
    task = torch.randn(b, d.task_dim, generator=gen)

    with torch.inference_mode():
        tracks = model.predict_tracks(images, points, task)
        history = model.empty_history(b)
        for _ in range(d.window - 1):  # steady state: the step sees a full window
            _, history = model.policy_step(images, tracks, proprio, task, history)
        stages = {
            "planner": lambda: model.predict_tracks(images, points, task),
            "policy": lambda: model.policy_step(images, tracks, proprio, task, history),
            "step": lambda: model.policy_step(images, model.predict_tracks(images, points, task), proprio, task, history),
        }
        for stage in args.stages.split(","):
            if stage not in stages:
                print(f"bench_reference: unknown stage {stage!r}", file=sys.stderr)
                return 2
            p50, p99 = time_it(stages[stage], args.warmup, args.iters)
            row = {"preset": name, "stage": stage, "impl": "pytorch", "p50_ms": round(p50, 3), "p99_ms": round(p99, 3)}
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
