"""Closed-loop evaluation of a samtm-service in ManiSkill3 through the Python client.

    evaluate --checkpoint DIR --episodes 40 --out OUT       # starts and stops its own service
    evaluate --service NAME --episodes 40 --out OUT         # a `samtm-service serve --name NAME`

The environment is the collector's (`scene.make_env`: 128x128 external + hand camera, classes
from `tasks/<task>.json`, pd_ee_delta_pose), observed the way the collector records episodes
(RGB, class-label segmentation, proprio = TCP pose + finger joints). Per episode one JSON file
`episodes/seed<NNNNNN>.json` (seed, success, steps, latency statistics, and a per-step trace of
proprio, action and actor poses; with `--trace-tracks` also every query point's predicted
displacement), written atomically;
finished episodes are skipped on a rerun (resumable). A service error during an episode (a
restart, a timeout) fails that episode and the evaluation goes on with a fresh connection.
`summary.json`: success rate with its 95% Wilson interval, simulator steps per second, client
latency percentiles. `rollout_seed<S>.png`: frames of the first seed with the predicted tracks;
`rollout_success.png` / `rollout_failure.png`: the first success and the first failure.
Collection uses seeds from 0 upward; evaluation seeds default to 100000 upward (disjoint).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
MANISKILL = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, MANISKILL)

import rollout_strip  # noqa: E402
from gripper import MODES as GRIPPER_MODES, GripperExecutor, latch_thresholds  # noqa: E402
from wilson import wilson_interval  # noqa: E402

DEFAULT_SEED_START = 100_000


def log(msg: str) -> None:
    print(f"[evaluate] {msg}", file=sys.stderr, flush=True)


def write_json(path: str, value: dict) -> None:
    """Atomic: a temporary file in the same folder, then rename."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    a = np.asarray(values, np.float64)
    return {
        "n": int(a.size),
        "mean": round(float(a.mean()), 1),
        "p50": round(float(np.percentile(a, 50)), 1),
        "p95": round(float(np.percentile(a, 95)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
        "max": round(float(a.max()), 1),
    }


class Observer:
    """The collector's observation set-up: views, class labels by name, proprio."""

    def __init__(self, env, task_cfg: dict):
        import collect
        import scene

        self.env, self.task_cfg, self.collect = env, task_cfg, collect
        self.views = collect.VIEWS  # [(view name, role)]
        self.proprio_names = collect.PROPRIO_NAMES
        self._label_lut = scene.label_lut
        self._find_body = scene.find_body
        self.lut = None
        # The task's actors (not robot links), whose positions the episode trace records.
        self.actor_names = [n for c in task_cfg["classes"] for n in c.get("actors", [])]

    def actor(self, name: str):
        return self._find_body(self.env, name)

    def reset(self) -> None:
        # Per-scene ids can change with the scene: rebuild the label table per episode.
        self.lut = self._label_lut(self.env, self.task_cfg)

    def __call__(self, obs) -> tuple[dict, dict, np.ndarray]:
        images, segmentation = {}, {}
        for view, _role in self.views:
            sd = obs["sensor_data"][view]
            images[view] = sd["rgb"][0].cpu().numpy()
            ids = sd["segmentation"][0, ..., 0].cpu().numpy().astype(np.int64)
            segmentation[view] = self.lut[np.clip(ids, 0, len(self.lut) - 1)]
        # The collector's own function: TCP pose (quaternion sign canonicalised) + fingers.
        proprio = self.collect.proprio_of(self.env.unwrapped)
        if proprio.size != len(self.proprio_names):
            raise SystemExit(f"proprio has {proprio.size} values; the collector defines {self.proprio_names}")
        return images, segmentation, proprio


class Connection:
    """The client, re-created after a service error so a restarted service is picked up."""

    def __init__(self, args):
        self.args = args
        self.client = None

    def get(self):
        import samtm

        if self.client is None:
            make = samtm.NativeClient if self.args.client == "native" else samtm.Client
            self.client = make(
                self.args.service, timeout=self.args.timeout, domain=self.args.domain,
                wait=self.args.wait, connect_timeout=self.args.reconnect_timeout,
                views=dict(self.args.view_roles),
            )
        return self.client

    def drop(self) -> None:
        if self.client is not None:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001 - the service is gone anyway
                pass
            self.client = None


def run_episode(env, observer: Observer, conn: Connection, seed: int, args, strip: bool) -> tuple[dict, list]:
    """One episode; returns its record and, if `strip`, the frames for the rollout strip."""
    import samtm
    import torch

    client = conn.get()
    t_wall = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    observer.reset()
    latencies, service_us, sim_s = [], [], 0.0
    phases: list[tuple[float, float, float]] = []  # client prepare, transport, parse (us)
    model_runs, success, steps, error, error_kind = 0, False, 0, None, None
    frames: list = []
    last_tracks = None
    gripper = GripperExecutor(args.gripper, *args.latch)
    # Per-step trace for closed-loop diagnosis (e.g. where the gripper closed relative to the
    # tool): proprio sent, action applied, and the task's actors' poses before the step
    # (positions; orientations as w, x, y, z quaternions: a held tool that tilts in the grasp).
    actors = {name: observer.actor(name) for name in observer.actor_names}
    trace = {"proprio": [], "action": [], "actors": {name: [] for name in actors},
             "actor_quats": {name: [] for name in actors}}
    if args.trace_tracks:
        # Per step, per view and query point: the predicted track's last minus first position
        # (normalised image units); None on a step without a model run.
        trace["track_displacement"] = []
    try:
        for t in range(args.max_steps):
            images, seg, proprio = observer(obs)
            if not args.no_prewake and t > 0:
                client.prewake()  # the service wakes while the client prepares the request
            r = client.step(images=images, segmentation=seg, proprio=proprio,
                            episode_start=(t == 0), want_tracks=strip or args.trace_tracks, seed=seed,
                            period=args.period if t == 0 else 0,
                            decay=args.decay if t == 0 else None)
            latencies.append(r.latency_us)
            service_us.append(r.timings_us["total"])
            phases.append((r.client_us["prepare"], r.client_us["wait"] - r.timings_us["total"],
                           r.client_us["parse"]))
            model_runs += int(r.model_ran)
            action = np.clip(r.action, -1.0, 1.0).astype(np.float32)  # copy out of shared memory
            action[-1] = gripper(float(action[-1]))  # as served unless --gripper says otherwise
            trace["proprio"].append([round(float(x), 5) for x in proprio])
            trace["action"].append([round(float(x), 4) for x in action])
            for name, actor in actors.items():
                pose = actor.pose
                trace["actors"][name].append([round(float(x), 5) for x in pose.p[0].cpu().numpy()])
                trace["actor_quats"][name].append([round(float(x), 4) for x in pose.q[0].cpu().numpy()])
            if args.trace_tracks:
                moved = None if r.tracks is None else np.round(r.tracks[:, :, -1] - r.tracks[:, :, 0], 4).tolist()
                trace["track_displacement"].append(moved)
            if strip:
                if r.tracks is not None:
                    last_tracks = (r.tracks.copy(), r.query_points.copy())
                if t % args.strip_every == 0:
                    frames.append((t, images, last_tracks))
            t_sim = time.perf_counter()
            obs, _rew, terminated, truncated, info = env.step(torch.from_numpy(action)[None])
            sim_s += time.perf_counter() - t_sim
            steps = t + 1
            if args.log_every and steps % args.log_every == 0:
                log(f"seed {seed} step {steps}")
            if bool(np.asarray(info["success"]).reshape(-1)[0]):
                success = True
                break
        client.end_episode()
    except samtm.SamtmError as e:
        error, error_kind = str(e), type(e).__name__
        success = False
        log(f"seed {seed}: episode failed at step {steps}: {error_kind}: {error}")
        conn.drop()
    record = {
        "seed": seed,
        "task": args.task,
        "success": success,
        "steps": steps,
        "max_steps": args.max_steps,
        "period": args.period or None,
        "decay": args.decay,
        "gripper": args.gripper + (" %g,%g" % args.latch if args.gripper == "latch" else ""),
        "error": error,
        "error_kind": error_kind,
        "model_runs": model_runs,
        "client_latency_us": stats(latencies),
        "service_total_us": stats(service_us),
        # Round trip minus the service's receive-to-send time: transport + Python client cost.
        "client_overhead_us": stats([a - b for a, b in zip(latencies, service_us)]),
        # The same, split: the Python client before sending, the transport (send to response
        # less the service's own time: wake-ups, iceoryx2), the Python client after.
        "client_phases_us": {name: stats([p[i] for p in phases])
                             for i, name in enumerate(("prepare", "transport", "parse"))},
        "sim_seconds": round(sim_s, 3),
        "sim_steps_per_s": round(steps / sim_s, 2) if sim_s > 0 else None,
        "wall_seconds": round(time.perf_counter() - t_wall, 3),
        "latencies_us": [round(x, 1) for x in latencies],
        "phases_us": [[round(x, 1) for x in p] for p in phases],
        "service_us": service_us,
        "trace": trace,
    }
    return record, frames


def save_strip(path: str, frames: list, views: list, title: str = "", max_frames: int = 10) -> None:
    """At most `max_frames` frames, evenly spread over the episode."""
    if len(frames) > max_frames:
        pick = np.linspace(0, len(frames) - 1, max_frames).round().astype(int)
        frames = [frames[i] for i in pick]
    rows = []
    for v, (view, _role) in enumerate(views):
        row = []
        for _t, images, tracks in frames:
            tr = qp = None
            if tracks is not None and v < tracks[0].shape[0]:
                tr, qp = tracks[0][v], tracks[1][v]
            row.append(rollout_strip.draw_tracks(images[view], tr, qp))
        rows.append(row)
    rollout_strip.write_strip(path, rows, steps=[t for t, _, _ in frames],
                              view_names=[view for view, _ in views], title=title)


def summarise(args, records: list[dict]) -> dict:
    n = len(records)
    k = sum(r["success"] for r in records)
    low, high = wilson_interval(k, n)
    lat = [x for r in records for x in r["latencies_us"]]
    steps = sum(r["steps"] for r in records)
    sim = sum(r["sim_seconds"] for r in records)
    wall = sum(r["wall_seconds"] for r in records)
    return {
        "task": args.task,
        "service": args.service,
        "client": {"kind": args.client, "wait": args.wait, "prewake": not args.no_prewake},
        "seeds": [records[0]["seed"], records[-1]["seed"]] if records else [],
        "episodes": n,
        "successes": k,
        "success_rate": round(k / n, 4) if n else None,
        "wilson95": [round(low, 4), round(high, 4)],
        "errors": sum(r["error"] is not None for r in records),
        "steps": steps,
        "sim_steps_per_s": round(steps / sim, 2) if sim else None,
        "control_steps_per_s": round(steps / wall, 2) if wall else None,
        "client_latency_us": stats(lat),
        "client_overhead_us": stats([a - b for r in records
                                     for a, b in zip(r["latencies_us"], r.get("service_us", []))]),
        "client_phases_us": {name: stats([p[i] for r in records for p in r.get("phases_us", [])])
                             for i, name in enumerate(("prepare", "transport", "parse"))},
    }


def latch_arg(text: str) -> tuple[float, float]:
    try:
        return latch_thresholds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PullCubeTool-v1")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed-start", type=int, default=DEFAULT_SEED_START,
                   help="first seed (collection uses 0 upward; keep these disjoint)")
    p.add_argument("--service", default="default", help="name of a running samtm-service (serve --name)")
    p.add_argument("--checkpoint", default=None,
                   help="start (and stop) a samtm-service on this checkpoint folder for the run, "
                        "instead of connecting to a running one (binary: $SAMTM_SERVICE_BIN, else "
                        "target/release or target/debug of this clone)")
    p.add_argument("--threads", type=int, default=1, help="compute threads of the service started by --checkpoint")
    p.add_argument("--domain", default=None, help="samtm domain (default $SAMTM_DOMAIN or 'samtm')")
    p.add_argument("--out", required=True)
    p.add_argument("--max-steps", type=int, default=0, help="step cap per episode (default: the task's limit)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each response")
    p.add_argument("--reconnect-timeout", type=float, default=60.0,
                   help="seconds to wait for the service at an episode start")
    p.add_argument("--wait", choices=["block", "poll"], default="block")
    p.add_argument("--client", choices=["auto", "python", "native"], default="auto",
                   help="samtm.Client (pure Python) or samtm.NativeClient (the Rust client via ctypes: "
                        "libsamtm_native.so, `cargo build --release -p samtm-native`; about 0.6x the overhead "
                        "beside this simulator); same actions. auto: native where the library is built")
    p.add_argument("--no-prewake", action="store_true",
                   help="do not tell the service, before each step's request is prepared, that it follows "
                        "(Client.prewake: its wake-up then overlaps the client's preparation; it spins up to 2 ms "
                        "for it; 40-55 us less overhead beside this simulator, README)")
    p.add_argument("--period", type=int, default=0, help="query period s for the episodes (0: checkpoint's)")
    p.add_argument("--decay", type=float, default=None,
                   help="ensembling decay m for the episodes, -10..10 (default: the checkpoint's)")
    p.add_argument("--gripper", choices=GRIPPER_MODES, default="continuous",
                   help="how the gripper command (the last action value) is executed: as served; "
                        "binary: open (+1) or closed (-1) by its sign; open: a positive one fully open (+1); "
                        "latch: closed once it falls under CLOSE, open once it rises over OPEN, else as "
                        "before (--latch; eval/gripper.py)")
    p.add_argument("--latch", type=latch_arg, default=(-0.5, 0.5), metavar="CLOSE,OPEN",
                   help="--gripper latch's thresholds, -1 < CLOSE <= OPEN < 1 (default -0.5,0.5; "
                        "write --latch=-0.2,0.5: a value starting with - needs the =)")
    p.add_argument("--strip-every", type=int, default=8, help="steps between rollout-strip frames")
    p.add_argument("--strip-frames", type=int, default=10)
    p.add_argument("--no-strip", action="store_true")
    p.add_argument("--trace-tracks", action="store_true",
                   help="record in each episode's trace, per step, every query point's predicted displacement over "
                        "the planner's horizon (for diagnosis; about 150 kB per 150-step episode)")
    p.add_argument("--log-every", type=int, default=0, help="log every N steps (0: episodes only)")
    args = p.parse_args(argv)
    if args.client == "auto":
        import samtm.native

        args.client = "native" if samtm.native.library_path() is not None else "python"
    if args.episodes < 1 or args.strip_every < 1:
        p.error("--episodes and --strip-every must be >= 1")
    if args.seed_start < DEFAULT_SEED_START:
        log(f"warning: seeds from {args.seed_start} may overlap the collection seeds (0 upward)")
    return args


def service_binary() -> str:
    """samtm-service: $SAMTM_SERVICE_BIN, else this clone's release or debug build."""
    env = os.environ.get("SAMTM_SERVICE_BIN")
    if env:
        return env
    repo = os.path.dirname(os.path.dirname(MANISKILL))
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(repo, "target"))
    for kind in ("release", "debug"):
        path = os.path.join(target, kind, "samtm-service")
        if os.access(path, os.X_OK):
            return path
    raise SystemExit(f"--checkpoint needs the samtm-service binary: none in {target}/release or "
                     f"{target}/debug; build it with `cargo build --release -p samtm-service` or set SAMTM_SERVICE_BIN")


class OwnService:
    """A samtm-service started for this evaluation (evaluate --checkpoint), stopped at exit."""

    def __init__(self, checkpoint: str, args):
        import subprocess

        if not os.path.exists(os.path.join(checkpoint, "config.json")):
            raise SystemExit(f"--checkpoint {checkpoint}: no config.json there")
        args.service = f"eval{os.getpid()}"
        args.domain = args.domain or f"eval{os.getpid()}"
        self.log_path = os.path.join(args.out, "service.log")
        self.log = open(self.log_path, "a")
        cmd = [service_binary(), "serve", "--checkpoint", checkpoint, "--name", args.service,
               "--domain", args.domain, "--threads", str(args.threads)]
        log(f"starting {' '.join(cmd)} (log: {self.log_path})")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)

    def check(self) -> None:
        if self.proc.poll() is not None:
            raise SystemExit(f"samtm-service exited with {self.proc.returncode}; see {self.log_path}")

    def stop(self) -> None:
        import signal
        import subprocess

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


def main(argv=None) -> int:
    args = parse_args(argv)
    own = None
    if args.checkpoint:
        os.makedirs(args.out, exist_ok=True)
        own = OwnService(args.checkpoint, args)
    try:
        return evaluate(args, own)
    finally:
        if own is not None:
            own.stop()


def evaluate(args, own) -> int:
    import scene
    from mani_skill.utils.registration import REGISTERED_ENVS

    task_cfg = scene.load_task(args.task)
    if not args.max_steps:
        args.max_steps = int(REGISTERED_ENVS[args.task].max_episode_steps or 200)
    ep_dir = os.path.join(args.out, "episodes")
    os.makedirs(ep_dir, exist_ok=True)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    path_of = lambda s: os.path.join(ep_dir, f"seed{s:06d}.json")  # noqa: E731
    todo = [s for s in seeds if not os.path.exists(path_of(s))]
    strip_path = os.path.join(args.out, f"rollout_seed{seeds[0]:06d}.png")
    log(f"{len(seeds) - len(todo)} of {len(seeds)} episodes already in {args.out}; {len(todo)} to run")
    if todo:
        t0 = time.time()
        env = scene.make_env(args.task, "pd_ee_delta_pose", render=True)
        observer = Observer(env, task_cfg)
        args.view_roles = observer.views
        log(f"env ready in {time.time() - t0:.1f} s; up to {args.max_steps} steps per episode; "
            f"client {args.client} ({args.wait}{', pre-wake' if not args.no_prewake else ''})")
        conn = Connection(args)
        done = [json.load(open(path_of(s))) for s in seeds if s not in todo]
        outcome_strip = lambda ok: os.path.join(args.out, f"rollout_{'success' if ok else 'failure'}.png")  # noqa: E731
        for i, seed in enumerate(todo):
            # Frames of every episode are kept until it ends: the first success and the first
            # failure each get a strip (rollout_success.png, rollout_failure.png), the first
            # seed one as well.
            strip = not args.no_strip
            try:
                record, frames = run_episode(env, observer, conn, seed, args, strip)
            except Exception as e:  # connect failures: the service is not there
                import samtm

                if own is not None:
                    own.check()
                if isinstance(e, samtm.SamtmError):
                    log(f"cannot reach the service for seed {seed}: {e}; stopping (rerun to resume)")
                    return 2
                raise
            write_json(path_of(seed), record)
            done.append(record)
            if strip and frames:
                title = f"seed {seed}: {'success' if record['success'] else 'failure'} in {record['steps']} steps"
                if seed == seeds[0]:
                    save_strip(strip_path, frames, observer.views, title, args.strip_frames)
                if not os.path.exists(outcome_strip(record["success"])):
                    save_strip(outcome_strip(record["success"]), frames, observer.views, title, args.strip_frames)
            k = sum(r["success"] for r in done)
            lat = record["client_latency_us"]
            log(f"[{len(seeds) - len(todo) + i + 1}/{len(seeds)}] seed {seed}: "
                f"{'success' if record['success'] else 'failure'} in {record['steps']} steps"
                f"{' (' + record['error_kind'] + ')' if record['error'] else ''}; "
                f"{record['sim_steps_per_s']} sim steps/s, client p50 {lat.get('p50')} us; "
                f"so far {k}/{len(done)}")
        conn.drop()
        env.close()
    records = [json.load(open(path_of(s))) for s in seeds if os.path.exists(path_of(s))]
    summary = summarise(args, records)
    write_json(os.path.join(args.out, "summary.json"), summary)
    lo, hi = summary["wilson95"]
    log(f"success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.3f} "
        f"(95% Wilson {lo:.3f}..{hi:.3f}); {summary['sim_steps_per_s']} sim steps/s, "
        f"{summary['control_steps_per_s']} control steps/s; client latency {summary['client_latency_us']}")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
