"""grid_coverage.py: ATM's grid in the sampler's order, and its counts on a synthetic episode
where a class covers a known set of grid points before and after the gripper closes."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import grid_coverage as gc  # noqa: E402
import samtm_episode as se  # noqa: E402

H = W = 20


def test_double_grid_follows_the_sampler():
    p = gc.double_grid(32)
    assert p.shape == (32, 2)
    # grid A on linspace(0.05, 0.85, 4) with x the slow index, then grid B shifted by 0.1
    assert np.allclose(p[0], [0.05, 0.05]) and np.allclose(p[1], [0.05, 0.05 + 0.8 / 3])
    assert np.allclose(p[4], [0.05 + 0.8 / 3, 0.05])
    assert np.allclose(p[16], [0.15, 0.15]) and np.allclose(p[31], [0.95, 0.95])


def write_episode(path):
    """Class 1 covers the left half of the image for 3 steps, then nothing for 2; the gripper
    command closes (< 0) at step 3."""
    meta = {
        "task": "Synthetic-v0", "instruction": "x", "seed": 0, "control_hz": 20.0,
        "views": [{"name": "ext", "role": "external", "width": W, "height": H}],
        "classes": [{"label": 1, "name": "tool", "prompt": "tool"}],
        "proprio_names": ["x"],
        "action_space": {"control_mode": "delta", "names": ["g"], "low": [-1.0], "high": [1.0]},
        "success": True, "num_steps": 0, "source": "synthetic",
    }
    w = se.EpisodeWriter(meta, {"ext": np.ones(1, np.uint8)})
    for t in range(5):
        seg = np.zeros((H, W), np.uint8)
        if t < 3:
            seg[:, : W // 2] = 1
        frame = {"rgb": np.zeros((H, W, 3), np.uint8), "seg": seg,
                 "points": np.array([[0.5, 0.5]]), "visible": np.ones(1, np.uint8)}
        w.push_step({"ext": frame}, proprio=[0.0], action=[1.0 if t < 3 else -1.0])
    w.finish(path)


def test_counts_per_phase(tmp_path):
    p = str(tmp_path / "ep.safetensors")
    write_episode(p)
    grid = gc.double_grid(32)
    on_left = int((np.floor(grid[:, 0] * W) < W // 2).sum())
    assert 0 < on_left < 32
    acc = gc.coverage([p], 32)["ext"]
    assert acc["all"]["tool"]["points"] == 3 * on_left
    assert acc["before close"]["tool"]["points_per_frame"] == on_left
    assert acc["before close"]["tool"]["share_of_frames_with_one"] == 1.0
    assert acc["after close"]["tool"]["points"] == 0
    assert acc["after close"]["tool"]["frames"] == 2
