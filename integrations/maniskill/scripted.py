"""Scripted state-feedback demonstrations for PullCubeTool-v1, directly in pd_ee_delta_pose.

Why not the motion planner: its trajectories are time-parameterised (accelerate, cruise,
decelerate along a planned path, holds of fixed length), so the action at a state depends on
where in the profile the arm is, which a policy that sees the state cannot know. A small MLP on
the *true* state (TCP pose and the tool's and cube's poses) trained on 50 such demos fits them to
validation MSE 0.04 and still succeeds in 0 of 20 episodes (findings.md, session 7); in closed
loop it runs ahead of the profile, closes early and overshoots the 0.35 m lift into states no
demo visits. Here every action is a function of the state and the current waypoint: a
proportional step towards the waypoint (capped), a rotation step towards the grasp orientation,
the gripper open until the grasp; the waypoint advances once reached. The waypoints are the
shipped solution's (ManiSkill's motion-planning example: reach 5 cm above the grasp, grasp, lift,
move behind the cube, lower, pull 0.35 m), with a lower lift (default 0.2 m instead of 0.35;
0.10 m sweeps the tool into the cube).
"""
from __future__ import annotations

import numpy as np

POS_SCALE = 0.1  # pd_ee_delta_pose: a normalised action of 1 moves the target 0.1 m
ROT_SCALE = 0.1  # ... and rotates it 0.1 rad
# Where in the reach pushes start by default: a threshold of the distance left, drawn from (m).
PUSH_RANGE = (0.03, 0.15)
# Where along the tool's handle the grasp is by default (m from the handle's end, the tool's
# origin): the shipped solution's point, 10.6 cm from the tool's centre of mass (12.5 cm along
# the handle), so the held tool tilts 41-46 degrees in the fingers on the way to the cube.
GRASP_OFFSET = 0.02


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _rotation_vector(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # 180 degrees: any axis of r + I
        w, v = np.linalg.eigh((r + np.eye(3)) / 2)
        return v[:, -1] * angle
    return axis / n * angle


class Waypoint:
    def __init__(self, name, p, q, gripper, tol=0.01, hold=0, max_steps=60, until_success=False):
        self.name, self.p, self.q, self.gripper = name, np.asarray(p, float), q, gripper
        self.tol, self.hold, self.max_steps, self.until_success = tol, hold, max_steps, until_success


class ScriptedPullCubeTool:
    """The controller for one episode: `plan()` reads the waypoints from the scene at reset,
    `action()` steps towards one."""

    def __init__(self, env, lift: float = 0.2, max_step: float = 0.5, gain: float = 1.0, level_reach: bool = False,
                 grasp_offset: float = GRASP_OFFSET, grasp_hold: int = 0, reach_hold: int = 0):
        self.env, self.u = env, env.unwrapped
        self.lift, self.max_step, self.gain = lift, max_step, gain
        self.level_reach, self.grasp_offset, self.grasp_hold = level_reach, grasp_offset, grasp_hold
        self.reach_hold = reach_hold

    def grasp_pose(self, offset: float | None = None):
        """The grasp `offset` m (default: the controller's) along the handle from its end."""
        import sapien
        from mani_skill.examples.motionplanning.base_motionplanner.utils import (
            compute_grasp_info_by_obb, get_actor_obb)

        u = self.u
        obb = get_actor_obb(u.l_shape_tool)
        approaching = np.array([0, 0, -1])
        closing_target = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
        info = compute_grasp_info_by_obb(obb, approaching=approaching, target_closing=closing_target, depth=0.03)
        pose = u.agent.build_grasp_pose(approaching, info["closing"], u.l_shape_tool.pose.sp.p)
        return pose * sapien.Pose([self.grasp_offset if offset is None else offset, 0, 0])

    def plan(self):
        """The waypoints, in order (the later ones from the cube's position at reset; the cube
        does not move before the pull)."""
        import sapien

        u = self.u
        grasp = self.grasp_pose()
        q = grasp.q
        reach = grasp * sapien.Pose([0, 0, -0.05])
        cube = u.cube.pose.sp.p
        lift_p = grasp.p + np.array([0, 0, self.lift])
        behind_x = cube[0] - (u.hook_length + u.cube_half_size)
        # The TCP's hook pose for the default grasp, moved with the grasp point along the
        # handle, so that the held tool's hook lands where it does with the default grasp.
        along = (grasp.p - self.grasp_pose(GRASP_OFFSET).p) * np.array([1.0, 1.0, 0.0])
        hook_p = np.array([behind_x, cube[1] - 0.067, cube[2]]) + along
        # Straight above the hook pose, then straight down: with a low lift, the shipped
        # solution's diagonal descent from over the cube sweeps the tool into it.
        approach_p = np.array([hook_p[0], hook_p[1], lift_p[2]])
        pull_p = hook_p + np.array([-0.35, 0, 0])
        # With level_reach, first level over the reach point at the start's height, then
        # straight down: the height no longer tells how far the reach has come in the plane.
        over = []
        if self.level_reach:
            z0 = float(u.agent.tcp.pose.raw_pose[0, 2].cpu().numpy())
            over = [Waypoint("over", [reach.p[0], reach.p[1], max(z0, reach.p[2])], q, 1.0, tol=0.01)]
        return over + [
            # reach_hold: steps held over the grasp, still centring, before the descent, so that
            # the close comes a fixed number of steps after a correction ends (more than a chunk).
            Waypoint("reach", reach.p, q, 1.0, tol=0.01, hold=self.reach_hold),
            # grasp_hold: steps held at the grasp height with the fingers open before they close, so
            # that the close is not the step right after the descent (a policy that averages its
            # chunks closes early, above the tool, where the two fall on the same steps).
            Waypoint("descend", grasp.p, q, 1.0, tol=0.004, hold=self.grasp_hold),
            Waypoint("close", grasp.p, q, -1.0, tol=1.0, hold=4),
            Waypoint("lift", lift_p, q, -1.0, tol=0.015),
            Waypoint("approach", approach_p, q, -1.0, tol=0.015),
            Waypoint("lower", hook_p, q, -1.0, tol=0.01),
            Waypoint("pull", pull_p, q, -1.0, tol=0.005, max_steps=120, until_success=True),
        ]

    def action(self, wp: Waypoint) -> tuple[np.ndarray, float]:
        """The action towards `wp` from the current state and the position error (m)."""
        tcp = self.u.agent.tcp.pose.raw_pose[0].cpu().numpy()
        err = wp.p - tcp[:3]
        step = self.gain * err / POS_SCALE
        n = np.linalg.norm(step)
        if n > self.max_step:
            step *= self.max_step / n
        r_err = _rotation_vector(_quat_to_matrix(np.asarray(wp.q, float)) @ _quat_to_matrix(tcp[3:7]).T)
        # Measured (mani_skill 3.0.1, physx_cpu): a positive rotation action turns the TCP by a
        # negative angle about that root axis, so the step towards the target is -error.
        rot = np.clip(-r_err / ROT_SCALE, -1, 1)
        return np.concatenate([step, rot, [wp.gripper]]).astype(np.float32), float(np.linalg.norm(err))


class Pushes:
    """Lateral pushes during the reach, so that the demos show the controller bringing the
    gripper back onto its way (DART's remedy for a cloned policy's compounding error: its
    training data then holds states off the nominal path and the way back from them). Each of
    `count` pushes starts once the reach's remaining distance first falls under a threshold
    drawn from [near, far] m and moves the TCP `size` m sideways (a random direction in the
    table's plane) over `steps` steps; the executed action is the controller's plus the push,
    and it is the executed action that is recorded. Drawn from the episode's seed."""

    def __init__(self, seed: int, count: int, size: float, near: float = PUSH_RANGE[0],
                 far: float = PUSH_RANGE[1], steps: int = 2):
        rng = np.random.default_rng([seed, 0x5055])
        self.thresholds = sorted(rng.uniform(near, far, count), reverse=True)
        angles = rng.uniform(0, 2 * np.pi, count)
        self.directions = [np.array([np.cos(a), np.sin(a), 0.0]) for a in angles]
        self.per_step = size / steps / POS_SCALE
        self.steps, self.next, self.left, self.now = steps, 0, 0, None

    def add(self, wp_name: str, err: float, act: np.ndarray) -> np.ndarray:
        if self.left == 0 and wp_name == "reach" and self.next < len(self.thresholds) \
                and err < self.thresholds[self.next]:
            self.now, self.left = self.directions[self.next], self.steps
            self.next += 1
        if self.left == 0:
            return act
        self.left -= 1
        out = act.copy()
        out[:3] += self.per_step * self.now
        return np.clip(out, -1.0, 1.0).astype(np.float32)


def solve(env, seed: int, lift: float = 0.2, max_step: float = 0.5, max_total: int = 400,
          pushes: int = 0, push_size: float = 0.04, level_reach: bool = False,
          push_range: tuple[float, float] = PUSH_RANGE, grasp_offset: float = GRASP_OFFSET,
          grasp_hold: int = 0, reach_hold: int = 0):
    """Runs the scripted controller on `env` (pd_ee_delta_pose; usually a StepLog wrapper, which
    stops it once the task has succeeded long enough), with `pushes` lateral pushes of
    `push_size` m during the reach (`Pushes`, each once the distance left falls under a threshold
    drawn from `push_range`; 0: none), and with `level_reach` the reach split
    into a level move over the reach point and a vertical one down to it; the grasp
    `grasp_offset` m along the handle from its end, held `grasp_hold` steps open at the grasp
    height before the close, and `reach_hold` steps over the reach point before the descent. Returns the waypoint names and the step
    each was reached at, or raises RuntimeError when a waypoint is not reached in time."""
    env.reset(seed=seed)
    ctl = ScriptedPullCubeTool(env, lift=lift, max_step=max_step, level_reach=level_reach,
                               grasp_offset=grasp_offset, grasp_hold=grasp_hold, reach_hold=reach_hold)
    push = Pushes(seed, pushes, push_size, *push_range) if pushes > 0 else None
    reached, total = [], 0
    for wp in ctl.plan():
        held = 0
        for k in range(wp.max_steps):
            act, err = ctl.action(wp)
            if err < wp.tol and not wp.until_success and (push is None or push.left == 0):
                if held >= wp.hold:
                    break
                held += 1
            if push is not None:
                act = push.add(wp.name, err, act)
            env.step(act)
            total += 1
            if total >= max_total:
                raise RuntimeError(f"no success in {max_total} steps (phase {wp.name})")
        else:
            if not wp.until_success:
                raise RuntimeError(f"waypoint {wp.name} not reached in {wp.max_steps} steps (error {err * 1000:.0f} mm)")
        reached.append((wp.name, total))
    return reached
