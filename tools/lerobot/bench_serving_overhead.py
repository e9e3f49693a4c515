#!/usr/bin/env python3
"""Serving overhead of one ACT checkpoint: samtm-service vs LeRobot's own async policy server.

Overhead = a client's round trip minus the server's model time, per step, on loopback, the
same LeRobot folder (written by LeRobot's save_pretrained via make_act_parity.build) and the
same observations (seeded uint8 frames and states), one server at a time:

- LeRobot: `lerobot.async_inference.policy_server` (gRPC, pickled payloads in 2 MB chunks) in
  a child process whose `_predict_action_chunk` (observation conversion, preprocessor,
  predict_action_chunk, postprocessor) is timed per call; the client sends each observation
  (`SendObservations`, must_go) and then asks for its chunk (`GetActions`), as LeRobot's
  robot client does, and unpickles it.
- samtm: `samtm-service serve --checkpoint <folder>` and the samtm Python client (`step`,
  blocking wait); model time = the service's own `policy` stage (the whole ACT forward,
  normalisation from RGB8 included), round trip = the client's `latency_us` (from the call
  to the parsed answer).

Prints a JSON line per server and a Markdown table. Run with the LeRobot venv's python
(tools/lerobot/setup), which also reaches the shared venv's packages (samtm client, iceoryx2).

    bench_serving_overhead.py --service target/release/samtm-service [--cameras 2]
        [--height 480 --width 640] [--steps 30] [--warmup 3] [--native]
"""

import argparse
import json
import os
import pickle  # nosec: LeRobot's own protocol; this script is its client
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_act_parity import ACT, STATE, VIS, build  # noqa: E402
from lerobot.configs.types import NormalizationMode  # noqa: E402

NAMES = ["top", "wrist", "side"]

SERVER = r"""
import sys, time
from lerobot.async_inference import policy_server as ps
from lerobot.async_inference.configs import PolicyServerConfig
log = open(sys.argv[2], "a", buffering=1)
inner = ps.PolicyServer._predict_action_chunk
def timed(self, obs):
    t0 = time.perf_counter()
    out = inner(self, obs)
    log.write(f"{obs.get_timestep()} {(time.perf_counter() - t0) * 1e6:.1f}\n")
    return out
ps.PolicyServer._predict_action_chunk = timed
ps.serve(PolicyServerConfig(host="127.0.0.1", port=int(sys.argv[1]), fps=30,
                            inference_latency=0.0, obs_queue_timeout=5.0))
"""


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stats(us):
    s = sorted(us)
    return {"p50_us": statistics.median(s), "p99_us": s[min(len(s) - 1, round(0.99 * (len(s) - 1)))],
            "mean_us": statistics.fmean(s)}


def lerobot_overhead(folder, cams, images, state, steps, warmup, tmp):
    import grpc
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    port = free_port()
    log = Path(tmp) / "lerobot_model_us.txt"
    server = subprocess.Popen([sys.executable, "-c", SERVER, str(port), str(log)], cwd=tmp,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={**os.environ, "OMP_NUM_THREADS": "2"})
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        grpc.channel_ready_future(channel).result(timeout=60)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty())
        d_state = state.shape[1]
        features = {"observation.state": {"dtype": "float32", "shape": (d_state,),
                                          "names": [f"m{i}" for i in range(d_state)]}}
        for c in cams:
            h, w = images[c].shape[1:3]
            features[f"observation.images.{c}"] = {"dtype": "image", "shape": (h, w, 3),
                                                   "names": ["height", "width", "channels"]}
        setup = RemotePolicyConfig(policy_type="act", pretrained_name_or_path=str(folder),
                                   lerobot_features=features, actions_per_chunk=100, device="cpu")
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)))
        rts = []
        for t in range(warmup + steps):
            raw = {f"m{i}": float(v) for i, v in enumerate(state[t % len(state)])}
            raw.update({c: images[c][t % len(state)] for c in cams})
            t0 = time.perf_counter()
            obs = TimedObservation(timestamp=time.time(), timestep=t, observation=raw, must_go=True)
            stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation))
            reply = stub.GetActions(services_pb2.Empty())
            actions = pickle.loads(reply.data)  # nosec
            rts.append((time.perf_counter() - t0) * 1e6)
            assert len(actions) > 0, "LeRobot's server returned no actions"
        channel.close()
    finally:
        server.terminate()
        server.wait(timeout=20)
    model = {}
    for line in log.read_text().split("\n"):
        if line.strip():
            t, us = line.split()
            model[int(t)] = float(us)
    over = [rts[t] - model[t] for t in range(warmup, warmup + steps)]
    return {"server": "lerobot-async", "round_trip": stats(rts[warmup:]),
            "model": stats([model[t] for t in range(warmup, warmup + steps)]), "overhead": stats(over)}


def samtm_overhead(folder, cams, images, state, steps, warmup, service, native=False):
    import samtm

    make = samtm.NativeClient if native else samtm.Client
    name, domain = f"ovh{uuid.uuid4().hex[:8]}", f"ovh{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen([service, "serve", "--checkpoint", str(folder), "--name", name,
                             "--domain", domain, "--threads", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with samtm.Client(name, domain=domain, connect_timeout=1.0) as c:
                    c.health()
                break
            except samtm.SamtmError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("samtm-service did not start")
        roles = {c: ("wrist" if "wrist" in c else "external") for c in cams}
        rts, model, phases = [], [], {"prepare": [], "wait": [], "parse": [], "service_total": []}
        with make(name, domain=domain, views=roles, timeout=30.0) as client:
            for t in range(warmup + steps):
                r = client.step({c: images[c][t % len(state)] for c in cams}, proprio=state[t % len(state)],
                                episode_start=True)
                if t >= warmup:
                    rts.append(r.latency_us)
                    model.append(float(r.timings_us["policy"]))
                    for k in ("prepare", "wait", "parse"):
                        phases[k].append(r.client_us[k])
                    phases["service_total"].append(float(r.timings_us["total"]))
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    return {"server": "samtm-service" + (" (NativeClient)" if native else ""), "round_trip": stats(rts),
            "model": stats(model),
            "overhead": stats([a - b for a, b in zip(rts, model)]),
            "client_phases_p50_us": {k: statistics.median(v) for k, v in phases.items()}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", required=True, help="the samtm-service binary")
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--native", action="store_true",
                    help="also samtm.NativeClient (libsamtm_native.so: $SAMTM_NATIVE_LIB or this clone's target/)")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(2)
    cams = {NAMES[i]: (args.height, args.width) for i in range(args.cameras)}
    norm = {VIS: NormalizationMode.MEAN_STD, STATE: NormalizationMode.MEAN_STD, ACT: NormalizationMode.MEAN_STD}
    with tempfile.TemporaryDirectory() as tmp:
        name = f"act_{args.cameras}cam_{args.height}x{args.width}"
        _, _, _, images, state = build(name, (cams, 14, 14, dict(n_action_steps=100), norm), Path(tmp), 8, False, 11)
        folder = Path(tmp) / name
        rows = [lerobot_overhead(folder, list(cams), images, state, args.steps, args.warmup, tmp),
                samtm_overhead(folder, list(cams), images, state, args.steps, args.warmup, args.service)]
        if args.native:
            rows.append(samtm_overhead(folder, list(cams), images, state, args.steps, args.warmup, args.service,
                                       native=True))
    for r in rows:
        r.update(cameras=args.cameras, size=f"{args.width}x{args.height}", steps=args.steps)
        print(json.dumps(r))
    print(f"\n{args.cameras} x {args.width}x{args.height}, {args.steps} steps, p50 / p99 in ms")
    print("| server | round trip | model | overhead p50 | overhead p99 |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['server']} | {r['round_trip']['p50_us'] / 1e3:.2f} | {r['model']['p50_us'] / 1e3:.2f} | "
              f"{r['overhead']['p50_us'] / 1e3:.3f} | {r['overhead']['p99_us'] / 1e3:.3f} |")
    for r in rows[1:]:
        ratio = rows[0]["overhead"]["p50_us"] / max(r["overhead"]["p50_us"], 1e-9)
        print(f"LeRobot / {r['server']} overhead (p50): {ratio:.0f}x")


if __name__ == "__main__":
    main()
