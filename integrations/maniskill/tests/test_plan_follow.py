"""plan_follow.py on a synthetic evaluation folder: a plan that follows the tool and actions
that follow the plan give correlations of 1; actions that ignore it give about 0."""
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plan_follow  # noqa: E402


def write_episode(d, seed, tool_xy, action_y):
    moved = [[[[0.1 * tool_xy[1], 0.1 * tool_xy[0]]] * 32, [[0.0, 0.0]] * 32] for _ in range(12)]
    proprio = [[0.01 * t * tool_xy[0], 0.01 * t * tool_xy[1]] + [0.0] * 7 for t in range(12)]
    action = [[tool_xy[0], action_y] + [0.0] * 5 for _ in range(12)]
    trace = {"proprio": proprio, "action": action, "track_displacement": moved,
             "actors": {"l_shape_tool": [[tool_xy[0], tool_xy[1], 0.02]] * 12}}
    with open(os.path.join(d, f"seed{seed:06d}.json"), "w") as f:
        json.dump({"seed": seed, "trace": trace}, f)


def test_correlations_of_a_following_and_an_ignoring_policy(tmp_path, capsys):
    d = tmp_path / "episodes"
    d.mkdir()
    rng = np.random.default_rng(0)
    tools = rng.uniform(-0.3, -0.1, (8, 2))
    ignored = rng.uniform(-1, 1, 8)
    for i, (xy, noise) in enumerate(zip(tools, ignored)):
        write_episode(str(d), i, xy, noise)
    assert plan_follow.main([str(tmp_path), "--json", str(tmp_path / "out.json")]) == 0
    out = json.load(open(tmp_path / "out.json"))
    assert out["episodes"] == 8
    assert out["plan_image_x_vs_tool_y"] > 0.99 and out["plan_image_y_vs_tool_x"] > 0.99
    assert out["action_x_vs_plan_image_y"] > 0.99  # the action's x follows the plan
    expected = np.corrcoef(ignored, tools[:, 1])[0, 1]  # its y is noise
    assert abs(out["action_y_vs_plan_image_x"] - round(float(expected), 2)) < 1e-9
    assert out["tcp_dx10_vs_tool_x"] > 0.99
