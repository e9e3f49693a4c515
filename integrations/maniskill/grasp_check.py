"""Where the gripper closes, relative to the object it should grasp: demos against closed loop.

    grasp_check.py --demos DIR [--num N] [--eval EVAL_DIR ...] [--actor l_shape_tool] [--json OUT]

The close step is the first step whose gripper command (last action value) is below 0. For
each demo (the first N episode files of DIR) the offset TCP - actor at that step comes from the
stored proprio and the actor's initial position (env reset with the demo's seed; the actor does
not move before the grasp). For each evaluated episode (episodes/*.json with the evaluator's
`trace`) the same offset comes from the trace. Printed: the demos' mean offset and spread, then
per evaluated episode its close step, TCP z and the xy / z error against the demos' mean offset,
and the closed finger width (on the object about 0.023 m, closed on nothing 0).

`--reach-steps 20 30 40`: also, per evaluation and step, whether the TCP follows the actor at
all: slope and correlation of TCP x (y) against the actor's x (y) over the episodes, and the
median xy distance to the grasp point (actor + the demos' mean offset). A policy that reaches
for the actor has slopes near 1 and a small distance; one blind to it slopes near 0.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def close_step(actions: np.ndarray) -> int | None:
    idx = np.nonzero(np.asarray(actions)[:, -1] < 0.0)[0]
    return int(idx[0]) if idx.size else None


def demo_offsets(demo_dir: str, num: int, actor: str) -> list[dict]:
    import samtm_episode
    import scene

    files = sorted(glob.glob(os.path.join(demo_dir, "*.safetensors")))[:num]
    env, out = None, []
    for path in files:
        meta, tensors = samtm_episode.read_episode(path)
        if env is None:
            env = scene.make_env(meta["task"], "pd_ee_delta_pose", render=False)
        env.reset(seed=meta["seed"])
        body = scene.find_body(env, actor)
        start = body.pose.p[0].cpu().numpy().astype(np.float64)
        t = close_step(tensors["actions"])
        if t is None:
            continue
        tcp = tensors["proprio"][t, :3].astype(np.float64)
        # The finger width a few steps after the close: what a held object reads.
        after = min(t + 5, len(tensors["proprio"]) - 1)
        out.append({"seed": int(meta["seed"]), "close_step": t, "offset": (tcp - start).tolist(),
                    "fingers_after": float(tensors["proprio"][after, 7:9].sum())})
    if env is not None:
        env.close()
    return out


def eval_offsets(eval_dir: str, actor: str) -> list[dict]:
    out = []
    for path in sorted(glob.glob(os.path.join(eval_dir, "episodes", "*.json"))):
        rec = json.load(open(path))
        tr = rec.get("trace")
        if not tr or actor not in tr.get("actors", {}):
            continue
        actions = np.asarray(tr["action"], np.float64)
        proprio = np.asarray(tr["proprio"], np.float64)
        pos = np.asarray(tr["actors"][actor], np.float64)
        t = close_step(actions)
        row = {"seed": rec["seed"], "success": rec["success"], "close_step": t}
        if t is not None:
            after = min(t + 5, len(proprio) - 1)
            row.update(offset=(proprio[t, :3] - pos[t]).tolist(), tcp_z=float(proprio[t, 2]),
                       fingers_after=float(proprio[after, 7:9].sum()))
        out.append(row)
    return out


def reach(eval_dir: str, actor: str, step: int, ref: np.ndarray) -> dict | None:
    tcp, pos = [], []
    for path in sorted(glob.glob(os.path.join(eval_dir, "episodes", "*.json"))):
        tr = json.load(open(path)).get("trace") or {}
        if actor in tr.get("actors", {}) and len(tr["proprio"]) > step:
            tcp.append(tr["proprio"][step][:2])
            pos.append(tr["actors"][actor][step][:2])
    if len(tcp) < 3:
        return None
    tcp, pos = np.asarray(tcp), np.asarray(pos)
    slope = [float(np.polyfit(pos[:, i], tcp[:, i], 1)[0]) for i in range(2)]
    corr = [float(np.corrcoef(pos[:, i], tcp[:, i])[0, 1]) for i in range(2)]
    dist = np.linalg.norm(tcp - pos - ref[:2], axis=1)
    return {"step": step, "episodes": len(tcp), "slope_xy": slope, "corr_xy": corr,
            "median_dist_m": float(np.median(dist))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True)
    p.add_argument("--num", type=int, default=20)
    p.add_argument("--eval", nargs="*", default=[])
    p.add_argument("--actor", default="l_shape_tool")
    p.add_argument("--reach-steps", type=int, nargs="*", default=[],
                   help="steps at which to test whether the TCP follows the actor (see above)")
    p.add_argument("--json", default=None, help="also write the figures here")
    a = p.parse_args(argv)

    demos = demo_offsets(a.demos, a.num, a.actor)
    if not demos:
        raise SystemExit(f"no demo with a gripper close in {a.demos}")
    off = np.array([d["offset"] for d in demos])
    ref = off.mean(axis=0)
    spread_xy = float(np.linalg.norm(off[:, :2] - ref[:2], axis=1).mean())
    print(f"demos: {len(demos)}; close step mean {np.mean([d['close_step'] for d in demos]):.1f}; "
          f"TCP - {a.actor} at close: mean ({ref[0]:+.4f}, {ref[1]:+.4f}, {ref[2]:+.4f}) m, "
          f"xy spread {spread_xy * 1000:.1f} mm; fingers 5 steps later "
          f"{np.mean([d['fingers_after'] for d in demos]):.4f} m")
    report = {"actor": a.actor, "demos": demos, "demo_mean_offset": ref.tolist(),
              "demo_xy_spread_m": spread_xy, "eval": {}}
    for d in a.eval:
        rows = eval_offsets(d, a.actor)
        print(f"\n{d}: {len(rows)} episodes with a trace")
        errs_xy, errs_z = [], []
        for r in rows:
            if r["close_step"] is None:
                print(f"  seed {r['seed']}: {'success' if r['success'] else 'failure'}, never closes")
                continue
            e = np.asarray(r["offset"]) - ref
            r["error_xy_m"], r["error_z_m"] = float(np.linalg.norm(e[:2])), float(e[2])
            errs_xy.append(r["error_xy_m"])
            errs_z.append(r["error_z_m"])
            print(f"  seed {r['seed']}: {'success' if r['success'] else 'failure'}, closes at step "
                  f"{r['close_step']} at TCP z {r['tcp_z']:.3f}; error xy {r['error_xy_m'] * 1000:.1f} mm "
                  f"(dx {e[0] * 1000:+.1f}, dy {e[1] * 1000:+.1f}), z {r['error_z_m'] * 1000:+.1f} mm; "
                  f"fingers 5 steps later {r['fingers_after']:.4f}")
        if errs_xy:
            print(f"  mean error xy {np.mean(errs_xy) * 1000:.1f} mm, z {np.mean(errs_z) * 1000:+.1f} mm "
                  f"over {len(errs_xy)} closes")
        report["eval"][d] = rows
        for step in a.reach_steps:
            r = reach(d, a.actor, step, ref)
            if r is None:
                continue
            print(f"  reach at step {step} ({r['episodes']} episodes): TCP vs {a.actor} slope x/y "
                  f"{r['slope_xy'][0]:+.2f} / {r['slope_xy'][1]:+.2f}, correlation "
                  f"{r['corr_xy'][0]:+.2f} / {r['corr_xy'][1]:+.2f}; median distance to the grasp "
                  f"point {r['median_dist_m'] * 1000:.0f} mm")
            report.setdefault("reach", {}).setdefault(d, []).append(r)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
