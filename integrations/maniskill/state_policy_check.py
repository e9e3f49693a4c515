"""Sanity step 2 without vision: can the demonstrations be cloned at all from the true state?

Trains a small MLP (PyTorch, CPU) on the same action-labelled demos as the sanity policies, but
with privileged inputs instead of images and tracks: the TCP pose (the policy's proprio, finger
widths left out as in the table's policies) and the tool's and cube's poses at reset (read from
the simulator reset with each demo's seed; the replay check shows the reset reproduces the
scene). Then it runs the MLP closed loop in the simulator, one action per step, and prints the
success rate. A state policy that succeeds says the demos, the action alignment and the
controller are learnable and a failing vision policy fails at perception; one that fails says
the problem is in the demos or in cloning them.

    state_policy_check.py --demos DIR [--train 50] [--episodes 20] [--target delta|absolute]

`--planner-videos N` splits the policy as ATM / SAMTM do, in state space: a "planner" MLP trained
on N demos without their actions (the first N of the demos, the policy's among them) predicts the
TCP's and the fingers' future (the next `--planner-horizon` steps, relative to now: the state-space
analogue of the gripper points' tracks), and the policy MLP, trained on the `--train` demos only,
takes the planner's prediction beside its usual inputs, in training and closed loop. It asks
whether 5 action-labelled demos suffice once a planner learnt from many action-free ones
carries the motion, the paper's claim, with perception taken out.

`--target absolute` regresses the position part as a target point (TCP position + the stored
delta x 0.1 m, the controller's scale) and converts it back to a delta in closed loop: the same
demos, a target that does not depend on the velocity profile.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import samtm_episode  # noqa: E402
import scene  # noqa: E402
from scripted import POS_SCALE  # noqa: E402  (the controller's position scale, 0.1 m)

TASK = "PullCubeTool-v1"


def scene_state(env) -> np.ndarray:
    """Tool position, tool yaw (sin, cos) and cube position at the current state."""
    u = env.unwrapped
    tool = u.scene.actors["l_shape_tool"].pose.raw_pose[0].cpu().numpy()
    cube = u.scene.actors["cube"].pose.raw_pose[0].cpu().numpy()
    w, x, y, z = tool[3:7]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([tool[0], tool[1], np.sin(yaw), np.cos(yaw), cube[0], cube[1]], np.float32)


def scene_state_z(env) -> float:
    return float(env.unwrapped.scene.actors["l_shape_tool"].pose.raw_pose[0, 2])


def features(proprio: np.ndarray, prev: np.ndarray, state0: np.ndarray, t: int, extra: set) -> np.ndarray:
    """TCP pose + scene at reset; with `velocity` the TCP pose's change since the last step, with
    `time` the step index / 100 (the demos are time-parameterised; a pose alone does not say
    whether the arm is speeding up or slowing down). With `relative` the tool's and the cube's
    reset positions enter as offsets from the TCP, and the TCP's own x, y are left out: the
    inputs no longer say where on the table the scene is, only where it is from the gripper
    (the translation invariance a track policy could get from point motion)."""
    if "relative" in extra:
        tcp = proprio[:2]
        parts = [proprio[2:7], (state0[0:2] - tcp) * 10, state0[2:4], (state0[4:6] - tcp) * 10]
    else:
        parts = [proprio[:7], state0]
    if "velocity" in extra:
        parts.append((proprio[:7] - prev[:7]) * 10)
    if "fingers" in extra:
        parts.append(proprio[7:9] * 25)
    if "time" in extra:
        parts.append(np.array([t / 100], np.float32))
    return np.concatenate(parts).astype(np.float32)


def load_demos(paths, env, extra: set):
    xs, ys = [], []
    for path in paths:
        meta, t = samtm_episode.read_episode(path)
        env.reset(seed=meta["seed"])
        s0 = scene_state(env)
        proprio, actions = t["proprio"], t["actions"]
        n = len(actions)
        xs.append(np.stack([features(proprio[i], proprio[max(i - 1, 0)], s0, i, extra) for i in range(n)]))
        ys.append(actions[:n].astype(np.float32))
    return xs, ys


def noisy_actions(env, sigma: float, seed: int):
    """`env` with Gaussian noise of std `sigma` (in action units) added to the position part of
    every executed action; a StepLog above it still records the controller's clean action. The
    demos then visit states off the controller's own path, labelled with how it recovers from
    them (DART, Laskey et al. 2017): what 5 demos of one path each cannot show a cloned policy."""
    import gymnasium as gym

    rng = np.random.default_rng(seed)

    class _Noisy(gym.Wrapper):
        def step(inner, action):
            a = np.array(action.cpu().numpy() if hasattr(action, "cpu") else action, np.float32).reshape(-1)
            a[:3] = np.clip(a[:3] + rng.normal(0.0, sigma, 3), -1, 1)
            return inner.env.step(a)

    return _Noisy(env)


def scripted_demos(env, n: int, lift: float, extra: set, noise: float = 0.0):
    """`n` successful scripted demos (scripted.py) from seed 0 up, recorded in memory; with
    `noise` > 0 the executed actions are perturbed (noisy_actions) and the clean ones recorded."""
    import collect
    import scripted

    xs, ys, ps, seed = [], [], [], 0
    while len(xs) < n:
        inner = noisy_actions(env, noise, seed) if noise > 0 else env
        rec = collect.StepLog(inner, 5, states=True)
        try:
            scripted.solve(rec.env, seed, lift=lift)
        except collect.Solved:
            env.reset(seed=seed)
            s0 = scene_state(env)
            p = np.stack(rec.proprio)
            xs.append(np.stack([features(p[i], p[max(i - 1, 0)], s0, i, extra) for i in range(len(p))]))
            ys.append(np.stack(rec.actions).astype(np.float32))
            ps.append(p.astype(np.float32))
        except RuntimeError:
            pass
        seed += 1
    return xs, ys, ps


def policy_input(x: np.ndarray, plan: np.ndarray, plan_only: bool, keep_height: bool = False) -> np.ndarray:
    """The policy's input beside a plan: all features, or (plan_only) the plan, the TCP
    orientation (features 3:7) and whatever follows the scene (the velocity with `velocity`);
    with `keep_height` also the TCP's z (feature 2: the table's height does not move with the
    scene, so it says how far down the grasp is without saying where the tool lies)."""
    first = 2 if keep_height else 3
    kept = np.concatenate([x[:, first:7], x[:, 13:]], 1) if plan_only else x
    return np.concatenate([kept, plan], 1).astype(np.float32)


def future_motion(p: np.ndarray, horizon: int) -> np.ndarray:
    """(n, 9) proprio -> (n, horizon * 4): the TCP position's (x 10, in 0.1 m) and the finger
    width's (x 25) change from step t to t+1..t+horizon, the last step repeated at the end."""
    idx = np.minimum(np.arange(len(p))[:, None] + np.arange(1, horizon + 1)[None], len(p) - 1)
    now = np.concatenate([p[:, :3] * 10, p[:, 7:8] * 25], 1)
    fut = np.concatenate([p[idx][..., :3] * 10, p[idx][..., 7:8] * 25], 2)
    return (fut - now[:, None]).reshape(len(p), -1).astype(np.float32)


def chunked(y: np.ndarray, k: int) -> np.ndarray:
    """(n, A) -> (n, k*A): the actions t..t+k-1 of every step, the last one repeated at the end."""
    idx = np.minimum(np.arange(len(y))[:, None] + np.arange(k)[None], len(y) - 1)
    return y[idx].reshape(len(y), -1)


def to_target(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    y = a.copy()
    y[:, :3] = x[:, :3] + POS_SCALE * a[:, :3]
    return y


def from_target(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    a = y.copy()
    a[:3] = np.clip((y[:3] - x[:3]) / POS_SCALE, -1, 1)
    return a


def write_json(path: str, obj) -> None:
    """Atomically: a temporary file, then a rename."""
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(path + ".tmp", path)


def fit_mlp(X, Y, Xv, Yv, steps: int, batch: int, hidden: int = 256, weight_decay: float = 1e-4):
    """The checks' MLP (3 x `hidden`, GELU), AdamW 1e-3 with a cosine schedule, on standardised
    tensors. Returns (net in eval mode, validation MSE, the mean action's MSE, last training
    loss, seconds)."""
    import torch

    net = torch.nn.Sequential(
        torch.nn.Linear(X.shape[1], hidden), torch.nn.GELU(), torch.nn.Linear(hidden, hidden), torch.nn.GELU(),
        torch.nn.Linear(hidden, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, Y.shape[1]),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    t0 = time.time()
    for _ in range(steps):
        idx = torch.randint(0, len(X), (batch,))
        loss = ((net(X[idx]) - Y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        val = float(((net(Xv) - Yv) ** 2).mean())
        mean_val = float((Yv ** 2).mean())
    return net, val, mean_val, float(loss.detach()), time.time() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default=None, help="folder of action-labelled episode files")
    ap.add_argument("--scripted-lift", type=float, default=None,
                    help="instead of --demos: scripted demos (scripted.py) with this lift, made in memory")
    ap.add_argument("--noise", type=float, default=0.0,
                    help="with --scripted-lift: std of the noise added to the executed position actions "
                         "while recording (the clean controller actions are the labels; DART)")
    ap.add_argument("--train", type=int, default=50, help="first N demos (seed order) to train on")
    ap.add_argument("--val", type=int, default=3, help="the next N demos, held out")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=100_000)
    ap.add_argument("--horizon", type=int, default=220)
    ap.add_argument("--steps", type=int, default=4000, help="training steps")
    ap.add_argument("--batch", type=int, default=256, help="frames per training step")
    ap.add_argument("--target", choices=["delta", "absolute"], default="delta")
    ap.add_argument("--extra", nargs="*", default=[], choices=["velocity", "time", "fingers", "relative"],
                    help="inputs beyond pose and scene (see features())")
    ap.add_argument("--chunk", type=int, default=1, help="actions predicted per step (k)")
    ap.add_argument("--decay", type=float, default=0.01, help="temporal ensembling w_i = exp(-m i), i = 0 oldest")
    ap.add_argument("--hidden", type=int, default=256, help="MLP width")
    ap.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay")
    ap.add_argument("--min-std", type=float, default=0.1, help="action std floor (as samtm-train)")
    ap.add_argument("--planner-videos", type=int, default=0,
                    help="with --scripted-lift: train a state-space planner on this many demos without "
                         "actions and feed its predicted future to the policy (see the module docs)")
    ap.add_argument("--planner-horizon", type=int, default=8, help="planner steps predicted")
    ap.add_argument("--plan-only", action="store_true",
                    help="with --planner-videos: the policy sees the planner's prediction, the TCP orientation "
                         "and the velocity, not the TCP position or the scene (an inverse model of the plan)")
    ap.add_argument("--plan-keep-height", action="store_true",
                    help="with --plan-only: the policy reads the TCP's height too (not its x, y)")
    ap.add_argument("--demo-cache", default=None,
                    help="with --scripted-lift: keep the in-memory demos in this .npz (made once, reused "
                         "when its lift, count, noise and extra inputs match)")
    ap.add_argument("--json", default=None, help="write the summary here")
    a = ap.parse_args(argv)
    if a.planner_videos and a.scripted_lift is None:
        raise SystemExit("--planner-videos needs --scripted-lift (the proprio sequences are made in memory)")

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = scene.make_env(TASK, "pd_ee_delta_pose", render=False)
    extra = set(a.extra)
    planner = None
    if a.scripted_lift is not None:
        n_demos = max(a.train + a.val, a.planner_videos + a.val)
        key = f"lift={a.scripted_lift} noise={a.noise} extra={sorted(extra)}"
        cached = None
        if a.demo_cache and os.path.exists(a.demo_cache):
            z = np.load(a.demo_cache, allow_pickle=False)
            if str(z["key"]) == key and int(z["n"]) >= n_demos:
                cut = lambda name: np.split(z[name], z["ends"][:-1])[:n_demos]  # noqa: E731
                cached = (cut("x"), cut("y"), cut("p"))
        if cached is None:
            xs, ys, ps = scripted_demos(env, n_demos, a.scripted_lift, extra, a.noise)
            if a.demo_cache:
                tmp = a.demo_cache + ".tmp.npz"
                np.savez(tmp, key=key, n=n_demos, ends=np.cumsum([len(x) for x in xs]),
                         x=np.concatenate(xs), y=np.concatenate(ys), p=np.concatenate(ps))
                os.replace(tmp, a.demo_cache)
        else:
            xs, ys, ps = cached
        if a.planner_videos:
            # The planner: the first `planner_videos` demos without actions; the last `val` held out.
            hz = a.planner_horizon
            fx = np.concatenate(xs[: a.planner_videos])
            fy = np.concatenate([future_motion(p, hz) for p in ps[: a.planner_videos]])
            vx = np.concatenate(xs[n_demos - a.val:])
            vy = np.concatenate([future_motion(p, hz) for p in ps[n_demos - a.val:]])
            pxm, pxs = fx.mean(0), np.maximum(fx.std(0), 1e-3)
            pym, pys = fy.mean(0), np.maximum(fy.std(0), 1e-3)
            pnet, pval, pmean, ploss, psecs = fit_mlp(
                torch.tensor((fx - pxm) / pxs), torch.tensor((fy - pym) / pys),
                torch.tensor((vx - pxm) / pxs), torch.tensor((vy - pym) / pys), a.steps, a.batch, a.hidden, a.weight_decay)
            print(f"planner: {a.planner_videos} videos, {len(fx)} frames, {psecs:.0f} s: validation MSE {pval:.4f} "
                  f"(standing still {pmean:.4f})", flush=True)

            def planner(x):
                with torch.no_grad():
                    out = pnet(torch.tensor((x - pxm) / pxs))
                return out.numpy() * pys + pym

            # The policy's demos are the first `train`; validation the held-out last `val`.
            keep = list(range(a.train)) + list(range(n_demos - a.val, n_demos))
            xs = [policy_input(xs[i], planner(xs[i]), a.plan_only, a.plan_keep_height) for i in keep]
            ys = [ys[i] for i in keep]
        else:
            xs, ys = xs[: a.train + a.val], ys[: a.train + a.val]
    else:
        files = sorted(glob.glob(os.path.join(a.demos or ".", "*.safetensors")))
        if len(files) < a.train + a.val:
            raise SystemExit(f"{a.demos}: {len(files)} demos, need {a.train + a.val}")
        xs, ys = load_demos(files[: a.train + a.val], env, extra)
    if a.target == "absolute":
        ys = [to_target(x, y) for x, y in zip(xs, ys)]
    x_tr, y_tr = np.concatenate(xs[: a.train]), np.concatenate(ys[: a.train])
    xm, xsd = x_tr.mean(0), np.maximum(x_tr.std(0), 1e-3)
    ym, ysd = y_tr.mean(0), np.maximum(y_tr.std(0), a.min_std)
    if a.target == "absolute":
        ysd[:3] = np.maximum(y_tr[:, :3].std(0), 0.01)
    ym, ysd = np.tile(ym, a.chunk), np.tile(ysd, a.chunk)
    ys = [chunked(y, a.chunk) for y in ys]
    y_tr, x_va, y_va = np.concatenate(ys[: a.train]), np.concatenate(xs[a.train:]), np.concatenate(ys[a.train:])
    norm_x = lambda v: torch.tensor((v - xm) / xsd)  # noqa: E731
    X, Y = norm_x(x_tr), torch.tensor((y_tr - ym) / ysd)
    Xv, Yv = norm_x(x_va), torch.tensor((y_va - ym) / ysd)
    net, val, mean_val, loss, secs = fit_mlp(X, Y, Xv, Yv, a.steps, a.batch, a.hidden, a.weight_decay)
    print(f"trained {a.steps} steps in {secs:.0f} s on {len(X)} frames: train loss {loss:.4f}, "
          f"validation MSE {val:.4f} (mean action {mean_val:.4f})", flush=True)

    u = env.unwrapped
    import collect

    results = []
    for k in range(a.episodes):
        seed = a.seed_start + k
        env.reset(seed=seed)
        s0 = scene_state(env)
        success_step, first_close, tool_z0, tool_lift = None, None, float(scene_state_z(env)), 0.0
        prev = collect.proprio_of(u)
        chunks = []  # (step predicted, (k, A) actions)
        for t in range(a.horizon):
            p = collect.proprio_of(u)
            x = features(p, prev, s0, t, extra)
            if planner is not None:
                x = policy_input(x[None], planner(x[None]), a.plan_only, a.plan_keep_height)[0]
            prev = p
            with torch.no_grad():
                y = (net(norm_x(x[None]))[0].numpy() * ysd + ym).reshape(a.chunk, -1)
            chunks = [(t0, c) for t0, c in chunks if t - t0 < a.chunk] + [(t, y)]
            w = np.exp(-a.decay * np.arange(len(chunks)))
            y = sum(wi * c[t - t0] for wi, (t0, c) in zip(w, chunks)) / w.sum()
            act = from_target(x, y) if a.target == "absolute" else np.clip(y, -1, 1)
            if act[6] < 0 and first_close is None:
                first_close = t
            env.step(act.astype(np.float32))
            tool_lift = max(tool_lift, float(scene_state_z(env)) - tool_z0)
            if bool(np.asarray(u.evaluate()["success"].cpu()).reshape(-1)[0]):
                success_step = t + 1
                break
        results.append({"seed": seed, "success": success_step is not None, "steps": success_step,
                        "first_close": first_close, "tool_lift_m": round(tool_lift, 3)})
        print(f"seed {seed}: {'success at step ' + str(success_step) if success_step else 'failure'}, "
              f"first close at {first_close}, tool lifted {tool_lift * 1000:.0f} mm", flush=True)
    n_ok = sum(r["success"] for r in results)
    summary = {"demos": a.train, "planner_videos": a.planner_videos, "planner_horizon": a.planner_horizon,
               "plan_only": a.plan_only, "plan_keep_height": a.plan_keep_height,
               "noise": a.noise, "steps": a.steps, "hidden": a.hidden,
               "weight_decay": a.weight_decay, "target": a.target, "extra": sorted(extra), "chunk": a.chunk, "decay": a.decay, "validation_mse": val, "mean_action_mse": mean_val,
               "success": n_ok, "episodes": a.episodes, "horizon": a.horizon, "episodes_detail": results}
    print(f"state policy ({a.target} targets, extra inputs {sorted(extra)}, chunk {a.chunk}, {a.train} demos): {n_ok}/{a.episodes} successes at horizon {a.horizon}")
    if a.json:
        write_json(a.json, summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
