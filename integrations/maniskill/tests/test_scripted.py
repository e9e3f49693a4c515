import argparse
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import collect  # noqa: E402
import scripted  # noqa: E402


def _axis_angle_matrix(v):
    angle = np.linalg.norm(v)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


@pytest.mark.parametrize("v", [[0.1, 0, 0], [0.02, -0.3, 0.05], [1.0, 1.0, -0.5]])
def test_rotation_vector_inverts_axis_angle(v):
    v = np.array(v)
    assert np.allclose(scripted._rotation_vector(_axis_angle_matrix(v)), v, atol=1e-6)


def test_quaternion_matrix_is_a_rotation_and_wxyz():
    q = np.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x, (w, x, y, z)
    r = scripted._quat_to_matrix(q)
    assert np.allclose(r, np.diag([1.0, -1.0, -1.0]))
    q = np.array([0.3, -0.5, 0.2, 0.6])
    r = scripted._quat_to_matrix(q / np.linalg.norm(q))
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize("level_reach", [False, True])
def test_scripted_controller_solves_seed_0_in_the_simulator(level_reach):
    pytest.importorskip("mani_skill")
    import collect
    import scene

    env = scene.make_env("PullCubeTool-v1", "pd_ee_delta_pose", render=False)
    rec = collect.StepLog(env, 5, states=False)
    with pytest.raises(collect.Solved):
        scripted.solve(rec.env, 0, lift=0.2, level_reach=level_reach)
    # Shorter than the task's registered 100-step limit (the motion planner needs 126+).
    assert rec.first_success is not None and rec.first_success < 100
    if level_reach:
        # The first moves keep the height (level over the reach point), then it goes down.
        z = np.array([a[2] for a in rec.actions[:5]])
        assert np.all(np.abs(z) < 0.1), z
    env.close()


class _Watch:
    """An env wrapper that logs, per step, the action and the TCP's and the tool's poses."""

    def __init__(self, env):
        self.env, self.unwrapped, self.log = env, env.unwrapped, []

    def reset(self, **kw):
        return self.env.reset(**kw)

    def step(self, action):
        u = self.unwrapped
        tool = u.l_shape_tool.pose
        self.log.append((np.asarray(action, np.float64).copy(), u.agent.tcp.pose.p[0].cpu().numpy(),
                         tool.p[0].cpu().numpy(), tool.q[0].cpu().numpy()))
        return self.env.step(action)


def test_grasp_offset_moves_the_grasp_along_the_handle_and_the_hold_waits_before_the_close():
    pytest.importorskip("mani_skill")
    import collect
    import scene

    env = scene.make_env("PullCubeTool-v1", "pd_ee_delta_pose", render=False)
    rec = collect.StepLog(env, 5, states=False)
    watch = _Watch(rec.env)
    with pytest.raises(collect.Solved):
        scripted.solve(watch, 0, lift=0.2, grasp_offset=0.04, grasp_hold=3)
    assert rec.first_success is not None and rec.first_success < 100
    close = next(i for i, (a, *_rest) in enumerate(watch.log) if a[6] < 0)
    _a, tcp, tool_p, tool_q = watch.log[close]
    local = scripted._quat_to_matrix(tool_q).T @ (tcp - tool_p)
    assert abs(local[0] - 0.04) < 0.005, local  # 4 cm along the handle from its end
    assert abs(local[1]) < 0.005, local
    # The 3 steps before the close: fingers open, the TCP at the grasp height already.
    for a, tcp_before, *_rest in watch.log[close - 3: close]:
        assert a[6] > 0 and abs(tcp_before[2] - tcp[2]) < 0.005
    env.close()


def test_reach_hold_keeps_the_gripper_over_the_reach_point_that_many_steps_more():
    pytest.importorskip("mani_skill")
    import collect
    import scene

    env = scene.make_env("PullCubeTool-v1", "pd_ee_delta_pose", render=False)
    env.reset(seed=0)
    reach = next(wp.p for wp in scripted.ScriptedPullCubeTool(env).plan() if wp.name == "reach")
    near = []
    for hold in (0, 4):
        rec = collect.StepLog(env, 5, states=False)
        watch = _Watch(rec.env)
        with pytest.raises(collect.Solved):
            scripted.solve(watch, 0, lift=0.2, grasp_hold=3, reach_hold=hold)
        # Steps that start within the reach's 1 cm tolerance of the reach point.
        near.append(sum(np.linalg.norm(tcp - reach) < 0.01 for _a, tcp, *_rest in watch.log))
    assert near[1] - near[0] in (3, 4, 5), near
    env.close()


def test_push_range_bounds_the_thresholds_and_the_flag_refuses_bad_ranges():
    push = scripted.Pushes(seed=3, count=50, size=0.02, near=0.01, far=0.04)
    assert all(0.01 <= t <= 0.04 for t in push.thresholds)
    assert collect.push_range("0.01,0.04") == (0.01, 0.04)
    for bad in ("0.04,0.01", "0.01", "a,b", "-0.1,0.2"):
        with pytest.raises(argparse.ArgumentTypeError):
            collect.push_range(bad)


def test_pushes_fire_once_each_in_the_reach_and_move_the_tcp_their_size_sideways():
    push = scripted.Pushes(seed=7, count=2, size=0.04, near=0.03, far=0.15, steps=2)
    act = np.array([0.1, -0.2, -0.1, 0, 0, 0, 1], np.float32)
    # Not in another waypoint, and not before the reach comes under the first threshold.
    assert np.array_equal(push.add("descend", 0.0, act), act)
    assert np.array_equal(push.add("reach", 0.2, act), act)
    added, fired = np.zeros(3), 0
    for err in np.linspace(0.2, 0.0, 60):
        out = push.add("reach", err, act)
        if not np.array_equal(out, act):
            fired += 1
            added += out[:3] - act[:3]
            assert np.array_equal(out[3:], act[3:])  # rotation and gripper untouched
    assert fired == 4  # 2 pushes of 2 steps
    # Sideways (no height change), each push `size` m in pd_ee_delta_pose's 0.1 m units.
    assert added[2] == 0
    d0, d1 = push.directions
    assert np.allclose(added[:2], (d0[:2] + d1[:2]) * 0.04 / scripted.POS_SCALE, atol=1e-6)
    # The same seed draws the same pushes.
    again = scripted.Pushes(seed=7, count=2, size=0.04)
    assert again.thresholds == push.thresholds
