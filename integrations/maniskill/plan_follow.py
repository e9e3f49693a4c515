"""Closed-loop check of the split between planner and policy, from an evaluation folder
recorded with `evaluate --trace-tracks`: across its episodes, does the planned gripper motion
at the reach's start follow the tool, and do the policy's actions follow the plan?

    plan_follow.py EVAL_DIR [--steps 5] [--gripper-points 16] [--json OUT]

Per episode: the tool's position at reset; the mean predicted displacement (over the
planner's horizon) of the external view's first `--gripper-points` query points (SAMTM's
gripper quota) over the first `--steps` steps; the mean action (x, y) over the same steps;
the TCP's change over 10 steps. Printed: correlations across episodes. On PullCubeTool's
external camera (looking along -x) the table's y is the image's x and the table's x the
image's y, hence the pairs below.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("eval_dir")
    p.add_argument("--steps", type=int, default=5, help="first steps averaged")
    p.add_argument("--gripper-points", type=int, default=16, help="leading query points of view 0")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    d = os.path.join(a.eval_dir, "episodes")
    tool, plan, act, moved = [], [], [], []
    for f in sorted(os.listdir(d)):
        with open(os.path.join(d, f)) as fh:
            tr = json.load(fh).get("trace", {})
        steps = [m for m in tr.get("track_displacement", [])[: a.steps] if m is not None]
        if not steps or len(tr["proprio"]) <= 10:
            continue
        tool.append(tr["actors"]["l_shape_tool"][0][:2])
        plan.append(np.mean([np.array(m[0])[: a.gripper_points] for m in steps], axis=(0, 1)))
        act.append(np.array(tr["action"])[: a.steps, :2].mean(0))
        pr = np.array(tr["proprio"])
        moved.append(pr[10, :2] - pr[0, :2])
    if len(tool) < 3:
        raise SystemExit(f"{a.eval_dir}: {len(tool)} episodes with traced tracks (need 3; evaluate --trace-tracks)")
    tool, plan, act, moved = map(np.array, (tool, plan, act, moved))

    def corr(u, v):
        return round(float(np.corrcoef(u, v)[0, 1]), 2)

    out = {"episodes": len(tool),
           "plan_image_x_vs_tool_y": corr(plan[:, 0], tool[:, 1]),
           "plan_image_y_vs_tool_x": corr(plan[:, 1], tool[:, 0]),
           "action_y_vs_plan_image_x": corr(act[:, 1], plan[:, 0]),
           "action_x_vs_plan_image_y": corr(act[:, 0], plan[:, 1]),
           "tcp_dy10_vs_tool_y": corr(moved[:, 1], tool[:, 1]),
           "tcp_dx10_vs_tool_x": corr(moved[:, 0], tool[:, 0])}
    print(json.dumps(out))
    if a.json:
        tmp = a.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(out, fh, indent=1)
        os.replace(tmp, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
