"""Per-step latency of the Python client against a running samtm-service.

    python bench_client.py --service NAME [--steps 2000] [--domain D]

Payload: the ManiSkill set-up (2 views 128x128 RGB + class labels + 9 proprio). Prints, per wait
mode, the client round trip, the service's own receive-to-send time (`timings_us.total`) and the
difference (transport + Python cost), p50/p99/max in microseconds.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import samtm


def pct(a) -> dict:
    a = np.asarray(a, np.float64)
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--service", default="default")
    p.add_argument("--domain", default=None)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--proprio", type=int, default=9)
    p.add_argument("--period", type=int, default=0, help="query period override (0: checkpoint's)")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    s = args.size
    images = {v: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for v in ("base_camera", "hand_camera")}
    seg = {v: np.zeros((s, s), np.uint8) for v in images}
    for m in seg.values():
        m[10:40, 10:40], m[50:80, 50:80], m[90:120, 10:40] = 1, 2, 3
    proprio = np.zeros(args.proprio, np.float32)
    for wait in ("poll", "block"):
        with samtm.Client(args.service, timeout=10.0, domain=args.domain, wait=wait) as c:
            lat, svc = [], []
            for t in range(args.steps + 50):
                r = c.step(images, seg, proprio, episode_start=(t % 200 == 0), period=args.period)
                if t >= 50:  # warm-up
                    lat.append(r.latency_us)
                    svc.append(r.timings_us["total"])
            out = {"wait": wait, "steps": args.steps, "round_trip_us": pct(lat), "service_total_us": pct(svc),
                   "client_overhead_us": pct(np.asarray(lat) - np.asarray(svc))}
            print(json.dumps(out))


if __name__ == "__main__":
    main()
