#!/usr/bin/env python3
"""ACT compute in LeRobot (PyTorch, CPU): writes a LeRobot-default ACT policy (dim_model 512,
4 encoder + 1 decoder layers, chunk 100, ResNet-18) with N cameras at H x W via
make_act_parity.build (LeRobot's save_pretrained), then times LeRobot's inference path on one
observation: preprocessor -> predict_action_chunk -> postprocessor, batch 1. Prints one JSON
line; samtm-bench act times samtm's candle ACT on the same folder and inputs.

    bench_act.py --out DIR --cameras N [--height 480 --width 640 --iters 5 --warmup 1 --threads 2]
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_act_parity import ACT, STATE, VIS, build, observation  # noqa: E402
from lerobot.configs.types import NormalizationMode  # noqa: E402

NAMES = ["top", "wrist", "side", "front", "left", "right"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cams = {NAMES[i]: (args.height, args.width) for i in range(args.cameras)}
    norm = {VIS: NormalizationMode.MEAN_STD, STATE: NormalizationMode.MEAN_STD, ACT: NormalizationMode.MEAN_STD}
    spec = (cams, 14, 14, dict(n_action_steps=100), norm)
    name = f"act_{args.cameras}cam_{args.height}x{args.width}"
    policy, pre, post, images, state = build(name, spec, args.out, 1, False, 11)
    obs = observation(cams, images, state, 0)
    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.iters):
            t0 = time.perf_counter()
            post(policy.predict_action_chunk(pre(obs)))
            if i >= args.warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    params = sum(p.numel() for p in policy.parameters())
    print(json.dumps({"dir": str(args.out / name), "params": params, "threads": args.threads,
                      "torch": torch.__version__, "p50_ms": statistics.median(times),
                      "min_ms": min(times), "times_ms": times}))


if __name__ == "__main__":
    main()
