"""Motion-planner demonstrations with exact point tracks, written as samtm episode files.

    collect --task PullCubeTool-v1 --num N --out DIR [--seed-start S] [--no-actions] [--max-steps K]

Per seed: (1) the shipped ManiSkill motion planner solves the task in a state-only env
(pd_joint_pos); (2) its joint targets are replayed in a rendering env (external + hand camera,
RGB + depth + segmentation, 128x128): converted closed-loop to pd_ee_delta_pose by
mani_skill's own converter (default), or replayed as-is in pd_joint_pos with --no-actions.
Every rendered step records RGB, class-label segmentation, proprio, the action taken, and the
projected surface points of the tracked bodies with z-buffer visibility. One file per seed,
`<task>_seed<NNNNNN>.safetensors`, written atomically; existing files and seeds listed in
`failed.jsonl` are skipped (resumable).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import samtm_episode  # noqa: E402
import scene  # noqa: E402

VIEWS = [("base_camera", "external"), ("hand_camera", "wrist")]
PROPRIO_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz",
                 "finger_left", "finger_right"]
EE_ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


def log(msg: str) -> None:
    print(f"[collect] {msg}", file=sys.stderr, flush=True)


class ActionLog:
    """Wraps the planning env and records every action the planner sends."""

    def __init__(self, env):
        import gymnasium as gym

        class _Rec(gym.Wrapper):
            def reset(inner, **kw):
                self.actions = []
                return inner.env.reset(**kw)

            def step(inner, action):
                a = action.cpu().numpy() if hasattr(action, "cpu") else np.asarray(action)
                self.actions.append(np.asarray(a, np.float32).reshape(-1))
                return inner.env.step(action)

        self.actions = []
        self.env = _Rec(env)


class Recorder:
    """Wraps the rendering env: each step stores (observation before the step, action)."""

    def __init__(self, env, task_cfg, tracked, max_steps):
        import gymnasium as gym

        self.inner, self.task_cfg, self.tracked, self.max_steps = env, task_cfg, tracked, max_steps
        self.lut = scene.label_lut(env, task_cfg)
        self.frames, self.actions, self.proprio = [], [], []
        self.current = None
        self.last_info = {}
        rec = self

        class _Wrapped(gym.Wrapper):
            def step(inner, action):
                if rec.max_steps and len(rec.frames) >= rec.max_steps:
                    return rec.skip_step()
                a = action.cpu().numpy() if hasattr(action, "cpu") else np.asarray(action)
                rec.frames.append(rec.current[0])
                rec.proprio.append(rec.current[1])
                rec.actions.append(np.asarray(a, np.float32).reshape(-1))
                obs, rew, term, trunc, info = inner.env.step(action)
                rec.last_info = info
                rec.observe(obs)
                return obs, rew, term, trunc, info

        self.env = _Wrapped(env)

    def skip_step(self):
        return None, 0.0, False, False, self.last_info

    def observe(self, obs) -> None:
        u = self.inner.unwrapped
        world = self.tracked.world()
        frame = {}
        for view, _ in VIEWS:
            sd, sp = obs["sensor_data"][view], obs["sensor_param"][view]
            rgb = sd["rgb"][0].cpu().numpy().astype(np.uint8)
            seg = self.lut[np.clip(sd["segmentation"][0, ..., 0].cpu().numpy().astype(np.int64), 0, len(self.lut) - 1)]
            depth = sd["depth"][0, ..., 0].cpu().numpy()
            depth_m = depth.astype(np.float64) / (1000.0 if np.issubdtype(depth.dtype, np.integer) else 1.0)
            k = sp["intrinsic_cv"][0].cpu().numpy().astype(np.float64)
            e = sp["extrinsic_cv"][0].cpu().numpy().astype(np.float64)
            pts, vis = scene.project(world, k, e, depth_m)
            frame[view] = {"rgb": rgb, "seg": seg, "points": pts, "visible": vis}
        tcp = u.agent.tcp.pose.raw_pose[0].cpu().numpy()
        fingers = u.agent.robot.get_qpos()[0, -2:].cpu().numpy()
        self.current = (frame, np.concatenate([tcp, fingers]).astype(np.float32))


def camera_meta(obs) -> dict:
    out = {}
    for view, _ in VIEWS:
        sp = obs["sensor_param"][view]
        out[view] = {"intrinsic_cv": sp["intrinsic_cv"][0].cpu().numpy().round(6).tolist()}
    return out


def solve_fn(task: str):
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    if task not in MP_SOLUTIONS:
        raise SystemExit(f"no shipped motion planner for {task}; have {sorted(MP_SOLUTIONS)}")
    return MP_SOLUTIONS[task]


def plan(plan_env, solve, seed: int):
    """Joint-position actions of a successful plan, or (None, reason)."""
    rec = ActionLog(plan_env)
    try:
        res = solve(rec.env, seed=seed, debug=False, vis=False)
    except Exception as exc:  # the planners raise on unreachable poses
        return None, f"planner raised {type(exc).__name__}: {exc}"
    if isinstance(res, int) and res == -1:
        return None, "planner found no path"
    info = res[-1] if isinstance(res, tuple) else res
    success = bool(np.asarray(info.get("success", False)).reshape(-1)[0]) if isinstance(info, dict) else False
    if not success:
        return None, "planned trajectory does not solve the task"
    return rec.actions, None


def record(task, task_cfg, plan_env, render_env, actions, seed, args):
    """Replays the plan in the rendering env; returns (writer, success, steps)."""
    from mani_skill.trajectory.utils.actions import conversion

    obs, _ = render_env.reset(seed=seed)
    plan_env.reset(seed=seed)
    # Same initial state in both envs, whatever the sensors.
    render_env.unwrapped.set_state_dict(plan_env.unwrapped.get_state_dict())
    obs = render_env.unwrapped.get_obs()
    tracked = scene.TrackedPoints(render_env, task_cfg, args.points_per_body, seed=0)
    rec = Recorder(render_env, task_cfg, tracked, args.max_steps)
    rec.observe(obs)
    if args.no_actions:
        for a in actions:
            rec.env.step(a)
            if args.max_steps and len(rec.frames) >= args.max_steps:
                break
    else:
        conversion.from_pd_joint_pos("pd_ee_delta_pose", actions, plan_env, rec.env)
    info = render_env.unwrapped.evaluate()
    success = bool(np.asarray(info["success"].cpu()).reshape(-1)[0])

    views = [{"name": v, "role": r, "width": scene.CAMERA_SIZE, "height": scene.CAMERA_SIZE} for v, r in VIEWS]
    space = None
    if not args.no_actions:
        low = render_env.action_space.low.reshape(-1).astype(float).tolist()
        high = render_env.action_space.high.reshape(-1).astype(float).tolist()
        space = {"control_mode": "pd_ee_delta_pose", "names": EE_ACTION_NAMES[: len(low)], "low": low, "high": high}
    meta = {
        "task": task,
        "instruction": task_cfg["instruction"],
        "seed": seed,
        "control_hz": float(render_env.unwrapped.control_freq),
        "views": views,
        "classes": [{"label": c["label"], "name": c["name"], "prompt": c["prompt"]} for c in task_cfg["classes"]],
        "proprio_names": PROPRIO_NAMES,
        "action_space": space,
        "success": success,
        "num_steps": 0,
        "source": "maniskill3-motionplanner",
        "extra": {
            "simulator": "mani_skill 3.0.1 physx_cpu",
            "planner_control_mode": "pd_joint_pos",
            "planner_steps": len(actions),
            "tracked_bodies": tracked.info,
            "cameras": camera_meta(obs),
            "visibility": "z-buffer: rendered depth within 0.01 m of the point's depth",
            "max_steps": args.max_steps,
        },
    }
    writer = samtm_episode.EpisodeWriter(meta, {v: tracked.classes for v, _ in VIEWS})
    for frame, prop, act in zip(rec.frames, rec.proprio, rec.actions):
        writer.push_step(frame, prop, None if args.no_actions else act)
    return writer, success, len(rec.frames)


def progress(total: int, initial: int):
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc="episodes", unit="ep", file=sys.stderr)
    except ImportError:  # a minimal stand-in
        class _Bar:
            n = initial

            def update(self, k=1):
                self.n += k
                print(f"[collect] {self.n}/{total} episodes", file=sys.stderr, flush=True)

            def set_postfix_str(self, s):
                pass

            def close(self):
                pass

        return _Bar()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PullCubeTool-v1")
    p.add_argument("--num", type=int, required=True, help="episodes wanted in DIR (existing ones count)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--max-seeds", type=int, default=0, help="give up after this many seeds (default 4 x num)")
    p.add_argument("--no-actions", action="store_true", help="action-free episodes (planner data)")
    p.add_argument("--max-steps", type=int, default=0, help="cap recorded steps (smoke tests); capped episodes are kept")
    p.add_argument("--points-per-body", type=int, default=256)
    p.add_argument("--keep-failed", action="store_true", help="also write episodes whose replay did not succeed")
    args = p.parse_args(argv)

    task_cfg = scene.load_task(args.task)
    os.makedirs(args.out, exist_ok=True)
    failed_path = os.path.join(args.out, "failed.jsonl")
    failed = set()
    if os.path.exists(failed_path):
        with open(failed_path) as f:
            failed = {json.loads(line)["seed"] for line in f if line.strip()}

    def path_of(seed):
        return os.path.join(args.out, f"{args.task}_seed{seed:06d}.safetensors")

    max_seeds = args.max_seeds or 4 * args.num + 10
    seeds = range(args.seed_start, args.seed_start + max_seeds)
    have = sum(os.path.exists(path_of(s)) for s in seeds)
    if have >= args.num:
        log(f"{have} episodes already in {args.out}; nothing to do")
        return 0
    solve = solve_fn(args.task)
    t0 = time.time()
    plan_env = scene.make_env(args.task, "pd_joint_pos", render=False)
    render_env = scene.make_env(args.task, "pd_joint_pos" if args.no_actions else "pd_ee_delta_pose", render=True)
    log(f"envs ready in {time.time() - t0:.1f} s; collecting {args.num - have} more into {args.out}")
    bar = progress(args.num, have)
    timings = []
    for seed in seeds:
        if have >= args.num:
            break
        if os.path.exists(path_of(seed)) or seed in failed:
            continue
        t_start = time.time()
        actions, reason = plan(plan_env, solve, seed)
        t_plan = time.time() - t_start
        success = False
        if actions is not None:
            writer, success, steps = record(args.task, task_cfg, plan_env, render_env, actions, seed, args)
            if success or args.max_steps or args.keep_failed:
                meta = writer.meta
                meta["extra"]["seconds"] = {"plan": round(t_plan, 2), "total": round(time.time() - t_start, 2)}
                writer.finish(path_of(seed))
                have += 1
                timings.append(time.time() - t_start)
                bar.update(1)
                bar.set_postfix_str(f"seed {seed}, {steps} steps, {timings[-1]:.1f} s")
                continue
            reason = f"replay in the rendering env did not succeed ({steps} steps)"
        log(f"seed {seed} skipped: {reason}")
        with open(failed_path, "a") as f:
            f.write(json.dumps({"seed": seed, "reason": reason}) + "\n")
    bar.close()
    if timings:
        log(f"wrote {len(timings)} episodes, {np.mean(timings):.1f} s per episode "
            f"(min {np.min(timings):.1f}, max {np.max(timings):.1f})")
    plan_env.close()
    render_env.close()
    if have < args.num:
        log(f"only {have} of {args.num} episodes after {max_seeds} seeds")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
