"""Faithfulness of stored actions: replays an episode's actions open-loop in a fresh state-only
env (same task, seed and control mode) and compares the TCP trajectory with the stored proprio.

    replay_check.py EPISODE... [--max-error 0.01]

Prints the largest TCP position error (metres) per episode and whether the replay succeeds
like the recording; exits non-zero when an error exceeds --max-error.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import samtm_episode  # noqa: E402
import scene  # noqa: E402


def replay(path: str, envs: dict) -> tuple[float, bool, bool]:
    meta, tensors = samtm_episode.read_episode(path)
    space = meta["action_space"]
    if space is None:
        raise SystemExit(f"{path}: action-free episode, nothing to replay")
    key = (meta["task"], space["control_mode"])
    if key not in envs:
        envs[key] = scene.make_env(meta["task"], space["control_mode"], render=False)
    env = envs[key]
    env.reset(seed=meta["seed"])
    u = env.unwrapped
    proprio, actions = tensors["proprio"], tensors["actions"]
    worst = float(np.abs(u.agent.tcp.pose.raw_pose[0, :3].cpu().numpy() - proprio[0, :3]).max())
    for t in range(len(actions)):
        env.step(actions[t])
        if t + 1 < len(proprio):
            tcp = u.agent.tcp.pose.raw_pose[0, :3].cpu().numpy()
            worst = max(worst, float(np.abs(tcp - proprio[t + 1, :3]).max()))
    success = bool(np.asarray(u.evaluate()["success"].cpu()).reshape(-1)[0])
    return worst, success, bool(meta["success"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("episodes", nargs="+")
    p.add_argument("--max-error", type=float, default=0.01, help="metres")
    args = p.parse_args(argv)
    envs, bad = {}, 0
    for path in args.episodes:
        worst, success, recorded = replay(path, envs)
        ok = worst <= args.max_error and success == recorded
        bad += not ok
        print(f"{path}: max TCP error {worst * 1000:.2f} mm, replay success {success} (recorded {recorded})"
              f"{'' if ok else '  FAIL'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
