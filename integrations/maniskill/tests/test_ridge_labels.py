"""ridge_labels.py: on synthetic episodes whose action is a linear function of the external
gripper's next motion and the proprio, the labels it writes for action-free videos match that
function, the file names the demos it was fitted on, and the demos themselves get no labels."""
import json
import os
import subprocess
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, HERE)
import ridge_labels as rl  # noqa: E402

T = 40


def episode(rng, with_actions):
    """A gripper blob moving on a random smooth path in the external view, the wrist view's
    table moving against it; the action's translation is the gripper's next move (scaled), its
    rotation and gripper commands linear in the proprio (orientation, fingers)."""
    vel = np.cumsum(rng.normal(0, 0.002, (T, 2)), 0)
    centre = 0.5 + np.cumsum(vel, 0)
    offsets = rng.normal(0, 0.02, (6, 2))
    ext = np.concatenate([centre[:, None] + offsets[None], rng.uniform(0, 1, (1, 4, 2)).repeat(T, 0)], 1)
    wrist = 0.5 - 2 * (centre[:, None] - 0.5) + rng.normal(0, 0.05, (1, 8, 2))
    proprio = np.concatenate([rng.normal(0, 1, (T, 3)), rng.normal(0, 0.02, (T, 6))], 1)
    nxt = np.minimum(np.arange(T) + 1, T - 1)
    move = (centre[nxt] - centre) * 40
    actions = np.concatenate([move, move[:, :1] * 0.5, proprio[:, 3:6] * 5, proprio[:, 8:9] * 20], 1)
    ep = {
        "proprio": proprio.astype(np.float32),
        "tracks/base_camera/points": ext.astype(np.float32),
        "tracks/base_camera/class": np.array([1] * 6 + [2] * 4, np.uint8),
        "tracks/hand_camera/points": wrist.astype(np.float32),
        "tracks/hand_camera/class": np.zeros(8, np.uint8),
    }
    if with_actions:
        ep["actions"] = actions.astype(np.float32)
    return ep, actions


def test_labels_follow_the_tracks(tmp_path):
    rng = np.random.default_rng(0)
    truth = {}
    for i in range(9):
        ep, actions = episode(rng, with_actions=i < 5)
        name = f"Synthetic-v0_seed{i:06d}"
        save_file(ep, str(tmp_path / f"{name}.safetensors"))
        truth[name] = actions
    out = tmp_path / "labels.safetensors"
    subprocess.run([sys.executable, os.path.join(HERE, "ridge_labels.py"), "--demos", str(tmp_path),
                    "--out", str(out)], check=True, capture_output=True)
    with safe_open(str(out), "np") as f:
        meta = f.metadata()
        keys = sorted(f.keys())
        labels = {k: f.get_tensor(k) for k in keys}
    assert json.loads(meta["fitted_on"]) == [f"Synthetic-v0_seed{i:06d}" for i in range(5)]
    assert keys == [f"Synthetic-v0_seed{i:06d}" for i in range(5, 9)]
    for k in keys:
        a = np.clip(truth[k], -1, 1)
        assert labels[k].shape == a.shape
        err = ((labels[k] - a) ** 2).mean(0)
        # every command is linear in the features here, so the fit is all but exact
        assert (err < 0.05 * a.var(0) + 1e-6).all(), (k, err, a.var(0))
    assert not (tmp_path / "labels.safetensors.tmp").exists()


def test_cap_translation_bounds_the_labels_by_the_fitted_demos_largest_move():
    rng = np.random.default_rng(1)
    demos = [episode(rng, with_actions=True)[0] for _ in range(5)]
    for d in demos:  # moves well inside the action range, as the scripted controller's
        d["actions"][:, :3] *= 0.3
    top = max(np.linalg.norm(d["actions"][:, :3], axis=1).max() for d in demos)
    fast, _ = episode(rng, with_actions=False)
    for view in ("base_camera", "hand_camera"):  # 3x the motion in both views
        fast[f"tracks/{view}/points"] = 0.5 + 3 * (fast[f"tracks/{view}/points"] - 0.5)
    free, _ = rl.fit(demos, 1e-3)
    capped, _ = rl.fit(demos, 1e-3, cap=True)
    a, b = free(fast), capped(fast)
    na, nb = np.linalg.norm(a[:, :3], axis=1), np.linalg.norm(b[:, :3], axis=1)
    assert na.max() > top * 1.2  # the uncapped labels do move faster than any demo
    assert nb.max() <= top * (1 + 1e-5)
    slow = na <= top  # rows under the cap are unchanged, the others keep their direction
    assert np.allclose(a[slow], b[slow])
    cos = (a[~slow, :3] * b[~slow, :3]).sum(1) / (na[~slow] * nb[~slow])
    assert np.allclose(cos, 1, atol=1e-5) and np.allclose(a[:, 3:], b[:, 3:])


def camera_episode(rng, with_actions):
    """A wrist camera over a textured plane, moving in x, y and height (0.3-1.2 of its start):
    the plane's points move in the image by the camera's move over its height, and their spread
    is one over the height. The action's translation is the camera's next move in the world."""
    ground = rng.uniform(-1, 1, (64, 2))
    height = 0.75 + 0.45 * np.sin(np.linspace(0, 3, T) + rng.uniform(0, 6))
    xy = np.cumsum(rng.normal(0, 0.03, (T, 2)), 0)
    cam = np.concatenate([xy, height[:, None]], 1)
    wrist = 0.5 + 0.2 * (ground[None] - xy[:, None]) / height[:, None, None]
    nxt = np.minimum(np.arange(T) + 1, T - 1)
    move = (cam[nxt] - cam) * 10
    actions = np.concatenate([move, np.zeros((T, 3)), np.ones((T, 1))], 1)
    ep = {
        "proprio": np.concatenate([cam, rng.normal(0, 0.02, (T, 6))], 1).astype(np.float32),
        "tracks/base_camera/points": rng.uniform(0, 1, (1, 4, 2)).repeat(T, 0).astype(np.float32),
        "tracks/base_camera/class": np.array([1, 1, 2, 3], np.uint8),
        "tracks/hand_camera/points": wrist.astype(np.float32),
        "tracks/hand_camera/class": np.zeros(64, np.uint8),
    }
    if with_actions:
        ep["actions"] = actions.astype(np.float32)
    return ep, actions


def test_perspective_features_recover_a_move_whose_image_motion_shrinks_with_depth():
    rng = np.random.default_rng(2)
    demos = [camera_episode(rng, True)[0] for _ in range(5)]
    tests = [camera_episode(rng, False) for _ in range(5)]
    err = {}
    for kind in rl.FEATURES:
        label, _ = rl.fit(demos, 1e-3, kind=kind)
        err[kind] = np.mean([((label(ep)[:, :3] - np.clip(a[:, :3], -1, 1)) ** 2).mean() for ep, a in tests])
    var = np.concatenate([a[:, :3] for _, a in tests]).var()
    # (not exact: the height changes within a step too)
    assert err["perspective"] < 0.1 * var, (err, var)
    assert err["perspective"] < 0.5 * err["centroid"], err


def test_unknown_features_are_a_clear_error():
    demos = [episode(np.random.default_rng(3), True)[0] for _ in range(5)]
    try:
        rl.fit(demos, 1e-3, kind="optical-flow")
    except ValueError as e:
        assert "optical-flow" in str(e) and "perspective" in str(e)
    else:
        raise AssertionError("no error")
