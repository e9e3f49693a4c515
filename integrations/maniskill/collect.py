"""Demonstrations with exact point tracks, written as samtm episode files.

    collect --task PullCubeTool-v1 --num N --out DIR [--seed-start S] [--source scripted|planner]
            [--lift L] [--grasp-offset M] [--grasp-hold K] [--reach-hold K] [--speed V] [--settle K] [--no-actions] [--max-steps K]
            [--pushes N] [--push-size M] [--push-range NEAR,FAR] [--level-reach]

With `--source scripted` (the default for PullCubeTool-v1) the demos come from scripted.py: a
state-feedback controller that acts in pd_ee_delta_pose directly, in a state-only env,
recording the simulator state before every step, until --settle steps after the first success
(then (3) below). Every action is a function of the state and the current waypoint, which a
policy can learn; the motion planner's time-parameterised actions are not (findings.md,
session 7).

With `--source planner`, per seed: (1) the shipped ManiSkill motion planner solves the task in a state-only env
(pd_joint_pos), with its joint velocity and acceleration limits set to --speed (the shipped
0.75 makes demos of 208-286 steps against the task's 100-step limit), except the final approach
to a grasp, which the task file's "approach" entry slows (tasks/*.json); planning stops --settle
steps after the task first reports success. (2) mani_skill's closed-loop converter turns the
joint targets into pd_ee_delta_pose actions, in a second state-only env, recording the
simulator state before every step; it too stops --settle steps after the first success.
(3) A rendering env (external + hand camera, RGB + depth + segmentation, 128x128) is set to
each recorded state and observed: RGB, class-label segmentation, proprio (TCP pose with the
quaternion's sign canonicalised, fingers) and the projected surface points of the tracked
bodies with z-buffer visibility; the hand camera's view also tracks points on the table's top
(class 0, the task file's "background" entry: its background moves in its image). No physics
runs while rendering, so the frames are exactly
the states the stored actions produced. With --no-actions the actions are not stored.
One file per seed, `<task>_seed<NNNNNN>.safetensors`, written atomically; existing files and
seeds listed in `failed.jsonl` are skipped (resumable).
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
import scripted  # noqa: E402

VIEWS = [("base_camera", "external"), ("hand_camera", "wrist")]
PROPRIO_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz",
                 "finger_left", "finger_right"]
EE_ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


def log(msg: str) -> None:
    print(f"[collect] {msg}", file=sys.stderr, flush=True)


# Same convention as samtm_models::QuaternionSpec::panda_tcp (models/src/io_space.rs): the
# TCP quaternion (qw, qx, qy, qz) takes the sign whose dot product with the Panda's
# pointing-down pose (0, 1, 0, 0) is >= 0. "qw >= 0" would flip it at random: qw is about 0.
TCP_DOWN = np.array([0.0, 1.0, 0.0, 0.0], np.float32)


def canonical_quaternion(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float32)
    return -q if float(np.dot(q, TCP_DOWN)) < 0.0 else q


class Solved(Exception):
    """Raised from inside a planner or converter loop once the task has been solved long enough."""


def _success(info) -> bool:
    if not isinstance(info, dict) or "success" not in info:
        return False
    v = info["success"]
    v = v.cpu().numpy() if hasattr(v, "cpu") else np.asarray(v)
    return bool(np.asarray(v).reshape(-1)[0])


class StepLog:
    """Wraps an env: records each action (and, with `states`, the simulator state and proprio
    before it); raises Solved `settle` steps after the first step that reports success
    (settle < 0: never)."""

    def __init__(self, env, settle: int, states: bool):
        import gymnasium as gym

        self.actions, self.states, self.proprio = [], [], []
        self.first_success = None
        log = self

        class _Log(gym.Wrapper):
            def reset(inner, **kw):
                log.actions, log.states, log.proprio, log.first_success = [], [], [], None
                return inner.env.reset(**kw)

            def step(inner, action):
                u = inner.env.unwrapped
                if states:
                    log.states.append(clone_state(u.get_state_dict()))
                    log.proprio.append(proprio_of(u))
                a = action.cpu().numpy() if hasattr(action, "cpu") else np.asarray(action)
                log.actions.append(np.asarray(a, np.float32).reshape(-1))
                out = inner.env.step(action)
                if log.first_success is None and _success(out[4]):
                    log.first_success = len(log.actions)
                if settle >= 0 and log.first_success is not None \
                        and len(log.actions) - log.first_success >= settle:
                    raise Solved()
                return out

        self.env = _Log(env)


def clone_state(state):
    if isinstance(state, dict):
        return {k: clone_state(v) for k, v in state.items()}
    return state.clone() if hasattr(state, "clone") else np.array(state, copy=True)


def proprio_of(u) -> np.ndarray:
    tcp = u.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(np.float32)
    tcp[3:7] = canonical_quaternion(tcp[3:7])
    fingers = u.agent.robot.get_qpos()[0, -2:].cpu().numpy()
    return np.concatenate([tcp, fingers]).astype(np.float32)


def observe(env, lut, tracked) -> dict:
    """Renders the env's current state: per view RGB, class labels and projected points."""
    obs = env.unwrapped.get_obs()
    world = tracked.world()
    frame = {}
    for view, role in VIEWS:
        sd, sp = obs["sensor_data"][view], obs["sensor_param"][view]
        rgb = sd["rgb"][0].cpu().numpy().astype(np.uint8)
        seg = lut[np.clip(sd["segmentation"][0, ..., 0].cpu().numpy().astype(np.int64), 0, len(lut) - 1)]
        depth = sd["depth"][0, ..., 0].cpu().numpy()
        depth_m = depth.astype(np.float64) / (1000.0 if np.issubdtype(depth.dtype, np.integer) else 1.0)
        k = sp["intrinsic_cv"][0].cpu().numpy().astype(np.float64)
        e = sp["extrinsic_cv"][0].cpu().numpy().astype(np.float64)
        pts, vis = scene.project(world[tracked.view_mask(role)], k, e, depth_m)
        frame[view] = {"rgb": rgb, "seg": seg, "points": pts, "visible": vis}
    return frame, obs


def camera_meta(obs) -> dict:
    out = {}
    for view, _ in VIEWS:
        sp = obs["sensor_param"][view]
        out[view] = {"intrinsic_cv": sp["intrinsic_cv"][0].cpu().numpy().round(6).tolist()}
    return out


def solve_fn(task: str, speed: float, approach: dict | None = None):
    """The shipped solution of `task`, its solver's joint velocity and acceleration limits set
    to `speed` (0: as shipped). `approach` (the task file's "approach" entry) slows the moves
    that end at a grasp: {"moves": [i, ...] (0-based order of the solution's
    move_to_pose_with_screw calls), "speed": V, "refine_steps": R (steps holding the target
    before the gripper closes)}. A fast final approach reaches the grasp in 2-3 steps at 5 cm a
    step, so a policy that closes one step early closes centimetres above the object."""
    import importlib

    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    if task not in MP_SOLUTIONS:
        raise SystemExit(f"no shipped motion planner for {task}; have {sorted(MP_SOLUTIONS)}")
    solve = MP_SOLUTIONS[task]
    approach = approach or {}
    slow_moves = set(approach.get("moves", []))
    if speed > 0 or slow_moves:
        module = importlib.import_module(solve.__module__)
        shipped = getattr(module.PandaArmMotionPlanningSolver, "_samtm_shipped",
                          module.PandaArmMotionPlanningSolver)

        class AtSpeed(shipped):
            _samtm_shipped = shipped

            def __init__(self, *a, **kw):
                if speed > 0:
                    kw["joint_vel_limits"] = speed
                    kw["joint_acc_limits"] = speed
                super().__init__(*a, **kw)
                self._samtm_moves = 0

            def move_to_pose_with_screw(self, pose, dry_run=False, refine_steps=0):
                i, self._samtm_moves = self._samtm_moves, self._samtm_moves + 1
                if i not in slow_moves:
                    return super().move_to_pose_with_screw(pose, dry_run, refine_steps)
                vel, acc = self.planner.joint_vel_limits, self.planner.joint_acc_limits
                # The solver scaled mplib's limits by its own multiplier (joint_vel_limits).
                scale = float(approach["speed"]) / float(self.joint_vel_limits)
                self.planner.joint_vel_limits = np.asarray(vel) * scale
                self.planner.joint_acc_limits = np.asarray(acc) * scale
                try:
                    return super().move_to_pose_with_screw(
                        pose, dry_run, refine_steps + int(approach.get("refine_steps", 0)))
                finally:
                    self.planner.joint_vel_limits, self.planner.joint_acc_limits = vel, acc

        module.PandaArmMotionPlanningSolver = AtSpeed
    return solve


def plan(plan_env, solve, seed: int, settle: int):
    """Joint-position actions of a successful plan (cut `settle` steps after the first
    success), or (None, reason)."""
    rec = StepLog(plan_env, settle, states=False)
    try:
        res = solve(rec.env, seed=seed, debug=False, vis=False)
    except Solved:
        return rec.actions, None
    except Exception as exc:  # the planners raise on unreachable poses
        return None, f"planner raised {type(exc).__name__}: {exc}"
    if isinstance(res, int) and res == -1:
        return None, "planner found no path"
    if rec.first_success is None:
        return None, "planned trajectory does not solve the task"
    return rec.actions, None


def convert(plan_env, conv_env, joint_actions, seed: int, settle: int):
    """pd_joint_pos plan -> pd_ee_delta_pose actions in a state-only env; returns the StepLog
    (actions, states and proprio before each step, first success)."""
    from mani_skill.trajectory.utils.actions import conversion

    conv_env.reset(seed=seed)
    plan_env.reset(seed=seed)
    conv_env.unwrapped.set_state_dict(plan_env.unwrapped.get_state_dict())
    rec = StepLog(conv_env, settle, states=True)
    try:
        conversion.from_pd_joint_pos("pd_ee_delta_pose", joint_actions, plan_env, rec.env)
    except Solved:
        pass
    return rec


def script(conv_env, seed: int, settle: int, **options):
    """The scripted controller's episode in the state-only pd_ee_delta_pose env: (StepLog, None)
    or (None, reason); `options` are `scripted.solve`'s (lift, pushes, ...)."""
    rec = StepLog(conv_env, settle, states=True)
    try:
        scripted.solve(rec.env, seed, **options)
    except Solved:
        return rec, None
    except RuntimeError as exc:
        return None, f"scripted controller: {exc}"
    if rec.first_success is None:
        return None, "scripted controller: all waypoints reached without success"
    return rec, None


def scripted_options(args) -> dict:
    """collect's flags for `scripted.solve` (also recorded in each episode's metadata)."""
    return {"lift": args.lift, "pushes": args.pushes, "push_size": args.push_size,
            "push_range": args.push_range, "level_reach": args.level_reach,
            "grasp_offset": args.grasp_offset, "grasp_hold": args.grasp_hold,
            "reach_hold": args.reach_hold}


def record(task, task_cfg, render_env, conv_env, rec, seed, args):
    """Renders the converted trajectory's states; returns (writer, success, steps)."""
    render_env.reset(seed=seed)
    u = render_env.unwrapped
    states, actions = rec.states, rec.actions
    if args.max_steps:
        states, actions = states[: args.max_steps], actions[: args.max_steps]
    lut = scene.label_lut(render_env, task_cfg)
    tracked = scene.TrackedPoints(render_env, task_cfg, args.points_per_body, seed=0)
    first_obs = None
    frames = []
    for t, state in enumerate(states):
        u.set_state_dict(state)
        frame, obs = observe(render_env, lut, tracked)
        if first_obs is None:
            first_obs = obs
        got = proprio_of(u)
        if np.abs(got[:3] - rec.proprio[t][:3]).max() > 1e-4:
            raise RuntimeError(f"seed {seed} step {t}: rendered state's TCP differs from the recorded one")
        frames.append(frame)
    success = rec.first_success is not None and (not args.max_steps or rec.first_success <= args.max_steps)

    views = [{"name": v, "role": r, "width": scene.CAMERA_SIZE, "height": scene.CAMERA_SIZE} for v, r in VIEWS]
    space = None
    if not args.no_actions:
        low = conv_env.action_space.low.reshape(-1).astype(float).tolist()
        high = conv_env.action_space.high.reshape(-1).astype(float).tolist()
        space = {"control_mode": "pd_ee_delta_pose", "names": EE_ACTION_NAMES[: len(low)], "low": low, "high": high}
    meta = {
        "task": task,
        "instruction": task_cfg["instruction"],
        "seed": seed,
        "control_hz": float(u.control_freq),
        "views": views,
        "classes": [{"label": c["label"], "name": c["name"], "prompt": c["prompt"]} for c in task_cfg["classes"]],
        "proprio_names": PROPRIO_NAMES,
        "action_space": space,
        "success": bool(success),
        "num_steps": 0,
        "source": "samtm-scripted" if args.source == "scripted" else "maniskill3-motionplanner",
        "extra": {
            "simulator": "mani_skill 3.0.1 physx_cpu",
            **({f"scripted_{k}": list(v) if isinstance(v, tuple) else v
                for k, v in scripted_options(args).items()}
               if args.source == "scripted" else {
                "planner_control_mode": "pd_joint_pos",
                "planner_speed": args.speed,
                "planner_approach": task_cfg.get("approach")}),
            "settle_steps": args.settle,
            "first_success_step": rec.first_success,
            "tracked_bodies": tracked.info,
            "cameras": camera_meta(first_obs),
            "visibility": "z-buffer: rendered depth within 0.01 m of the point's depth",
            "quaternion_sign": "q . (0, 1, 0, 0) >= 0",
            "max_steps": args.max_steps,
        },
    }
    writer = samtm_episode.EpisodeWriter(meta, {v: tracked.classes[tracked.view_mask(r)] for v, r in VIEWS})
    for t, (frame, act) in enumerate(zip(frames, actions)):
        writer.push_step(frame, rec.proprio[t], None if args.no_actions else act)
    return writer, success, len(frames)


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


def push_range(text: str) -> tuple[float, float]:
    """`--push-range NEAR,FAR`: two distances in metres, 0 <= NEAR <= FAR."""
    try:
        near, far = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NEAR,FAR in metres, e.g. 0.01,0.04") from None
    if not 0 <= near <= far:
        raise argparse.ArgumentTypeError(f"{text!r}: needs 0 <= NEAR <= FAR")
    return near, far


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
    p.add_argument("--source", choices=["scripted", "planner"], default="scripted",
                   help="scripted: scripted.py's state-feedback controller (PullCubeTool-v1 only); "
                        "planner: the shipped motion planner, converted to pd_ee_delta_pose")
    p.add_argument("--lift", type=float, default=0.2,
                   help="scripted: the tool's lift above the grasp (m; 0.10 sweeps the tool into the cube)")
    p.add_argument("--speed", type=float, default=3.0,
                   help="planner joint velocity/acceleration limits (shipped: 0.75; 0 = as shipped)")
    p.add_argument("--pushes", type=int, default=0,
                   help="scripted: lateral pushes during the reach, which the controller corrects "
                        "(scripted.Pushes; the recorded action is the executed one; 0: none)")
    p.add_argument("--push-size", type=float, default=0.04, help="scripted: each push's sideways move (m)")
    p.add_argument("--push-range", type=push_range, default=scripted.PUSH_RANGE, metavar="NEAR,FAR",
                   help="scripted: each push starts once the reach's remaining distance first falls "
                        "under a threshold drawn from [NEAR, FAR] m")
    p.add_argument("--level-reach", action="store_true",
                   help="scripted: reach level over the reach point at the start's height, then straight down")
    p.add_argument("--grasp-offset", type=float, default=scripted.GRASP_OFFSET,
                   help="scripted: the grasp's distance along the tool's handle from its end (m; the "
                        "tool's centre of mass is 0.125 along it); the later waypoints move with it")
    p.add_argument("--grasp-hold", type=int, default=0,
                   help="scripted: steps held open at the grasp height before the fingers close")
    p.add_argument("--reach-hold", type=int, default=0,
                   help="scripted: steps held over the reach point (5 cm above the grasp) before the descent")
    p.add_argument("--settle", type=int, default=5,
                   help="steps kept after the task first reports success (-1: the whole plan)")
    p.add_argument("--keep-failed", action="store_true", help="also write episodes whose replay did not succeed")
    args = p.parse_args(argv)

    if args.source == "scripted" and args.task != "PullCubeTool-v1":
        p.error(f"--source scripted has a controller for PullCubeTool-v1 only, not {args.task}")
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
    solve = solve_fn(args.task, args.speed, task_cfg.get("approach")) if args.source == "planner" else None
    t0 = time.time()
    plan_env = scene.make_env(args.task, "pd_joint_pos", render=False) if args.source == "planner" else None
    conv_env = scene.make_env(args.task, "pd_ee_delta_pose", render=False)
    render_env = scene.make_env(args.task, "pd_ee_delta_pose", render=True)
    log(f"envs ready in {time.time() - t0:.1f} s; collecting {args.num - have} more into {args.out}")
    bar = progress(args.num, have)
    timings = []
    for seed in seeds:
        if have >= args.num:
            break
        if os.path.exists(path_of(seed)) or seed in failed:
            continue
        t_start = time.time()
        if args.source == "scripted":
            rec, reason = script(conv_env, seed, args.settle, **scripted_options(args))
            actions = rec.actions if rec is not None else None
        else:
            actions, reason = plan(plan_env, solve, seed, args.settle)
        t_plan = time.time() - t_start
        if actions is not None:
            if args.source != "scripted":
                rec = convert(plan_env, conv_env, actions, seed, args.settle)
            t_conv = time.time() - t_start - t_plan
            if rec.first_success is None and not (args.max_steps or args.keep_failed):
                reason = f"converted pd_ee_delta_pose trajectory does not succeed ({len(rec.actions)} steps)"
            else:
                writer, success, steps = record(args.task, task_cfg, render_env, conv_env, rec, seed, args)
                meta = writer.meta
                meta["extra"]["seconds"] = {"plan": round(t_plan, 2), "convert": round(t_conv, 2),
                                            "total": round(time.time() - t_start, 2)}
                meta["extra"]["planner_steps"] = len(actions)
                writer.finish(path_of(seed))
                have += 1
                timings.append(time.time() - t_start)
                bar.update(1)
                bar.set_postfix_str(f"seed {seed}, {steps} steps, {timings[-1]:.1f} s")
                continue
        log(f"seed {seed} skipped: {reason}")
        with open(failed_path, "a") as f:
            f.write(json.dumps({"seed": seed, "reason": reason}) + "\n")
    bar.close()
    if timings:
        log(f"wrote {len(timings)} episodes, {np.mean(timings):.1f} s per episode "
            f"(min {np.min(timings):.1f}, max {np.max(timings):.1f})")
    for env in (plan_env, conv_env, render_env):
        if env is not None:
            env.close()
    if have < args.num:
        log(f"only {have} of {args.num} episodes after {max_seeds} seeds")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
