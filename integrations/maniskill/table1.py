"""The Table 1 experiment (PullCubeTool-v1: BC, ATM, SAMTM), end to end and resumable.

    table1 --data DIR [--jobs 2] [--results docs/results/table1] [--until STAGE] [budget options]

Stages, in order; each is idempotent and picks up where it stopped (rerun the same command):
  collect     250 successful motion-planner demos (seeds from 0; collect.py, resumable)
  replay      sanity 1: the stored actions, replayed open-loop, succeed (every demo)
  bc50        sanity 2 (first half): BC trained on the first --sanity-demos demos (no planner
              needed; the stage is named after the count: bc50, bc245, ...)
  eval-bc50   ... evaluated on --sanity-episodes episodes
  planner-samtm, planner-atm   the track planners on all videos (actions unused)
  samtm50, eval-samtm50        sanity 2 (second half): SAMTM on as many demos
  samtm, atm, bc               the three policies on the first 5 demos (the table)
  eval-samtm, eval-atm, eval-bc   40 episodes each on seeds from 100000
  samtmN, atmN, bcN (+ eval-)      with --curve N,...: the data-efficiency curve, each method on
              the first N demos with the table's settings
  results     docs/results/table1/: results.md, results.json, success plot

Bulk data (episodes, training runs, evaluation records) stays under --data; only the small
results go into the repository. Each training run resumes from its latest snapshot; each
evaluation skips the episodes it already recorded. A stage is done when its folder has a
`done.json`. `--until STAGE` stops after that stage. `--jobs 2` runs independent stages side
by side (two collectors over disjoint seed ranges, bc50 beside the planners, the three
policies, the evaluations), each on one compute thread.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
TASK = "PullCubeTool-v1"
# mimalloc keeps freed memory instead of returning it to the OS: candle allocates every
# intermediate tensor afresh, and with purging each large one was a fresh zeroed page fault
# (docs/performance.md: 46,392 vs 1,452 page faults in a 3-iteration training bench).
TRAIN_ENV = {"RUST_LOG": "samtm_train=info"}  # samtm-train keeps freed pages itself


def log(msg: str) -> None:
    print(f"[table1 {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# Set by --jobs > 1: each of the side-by-side stages computes on one thread. Measured on this
# 2-core VM (findings.md): one policy training with 2 threads ran at 45 samples/s, two
# single-threaded ones side by side at 36-45 each (candle's parallel GEMM waits at barriers).
JOB_ENV: dict = {}


def run(cmd: list[str], log_path: str | None = None, env: dict | None = None) -> None:
    env = {**JOB_ENV, **(env or {})}
    log(" ".join(cmd) + (f"  (log: {log_path})" if log_path else ""))
    out = open(log_path, "a") if log_path else None
    try:
        code = subprocess.call(cmd, stdout=out, stderr=subprocess.STDOUT if out else None,
                               env={**os.environ, **(env or {})})
    finally:
        if out:
            out.close()
    if code != 0:
        raise SystemExit(f"failed ({code}): {' '.join(cmd)}" + (f"; see {log_path}" if log_path else ""))


def done(folder: str) -> bool:
    return os.path.exists(os.path.join(folder, "done.json"))


def mark_done(folder: str, info: dict) -> None:
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, ".done.json.tmp")
    with open(tmp, "w") as f:
        json.dump({"finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **info}, f, indent=2)
    os.replace(tmp, os.path.join(folder, "done.json"))


class Experiment:
    def __init__(self, args):
        self.a = args
        self.data = os.path.abspath(args.data)
        self.demos = os.path.join(self.data, "demos")
        self.logs = os.path.join(self.data, "logs")
        os.makedirs(self.logs, exist_ok=True)
        target = os.environ.get("CARGO_TARGET_DIR", os.path.join(REPO, "target"))
        self.train_bin = os.path.join(target, "release", "samtm-train")
        self.service_bin = os.path.join(target, "release", "samtm-service")

    def path(self, *p: str) -> str:
        return os.path.join(self.data, *p)

    # -- stages -------------------------------------------------------------------------------
    def collect(self) -> None:
        base = [os.path.join(HERE, "collect"), "--task", TASK, "--out", self.demos,
                "--source", self.a.demo_source, "--lift", str(self.a.lift),
                "--speed", str(self.a.speed), "--settle", str(self.a.settle)]
        jobs = max(1, self.a.jobs)
        if jobs > 1:
            # Side by side over disjoint seed ranges (about 10 % of seeds fail), then one pass
            # from seed 0 that fills what is missing: the files stay in seed order, so "the
            # first 5 / 50 demos" are the same seeds as with one collector.
            share = -(-self.a.demos // jobs)
            span = int(share * 1.5) + 5  # scripted demos: 87 % of seeds succeed (70 % on the first 20)
            procs = []
            for j in range(jobs):
                cmd = base + ["--num", str(share), "--seed-start", str(j * span), "--max-seeds", str(span)]
                log(" ".join(cmd))
                procs.append(subprocess.Popen(cmd, stdout=open(self.path("logs", f"collect-{j}.log"), "a"),
                                              stderr=subprocess.STDOUT, env={**os.environ, **JOB_ENV}))
            for proc in procs:
                proc.wait()
        run(base + ["--num", str(self.a.demos)], self.path("logs", "collect.log"))
        files = sorted(f for f in os.listdir(self.demos) if f.endswith(".safetensors"))
        mark_done(self.path("collect"), {"episodes": len(files), "source": self.a.demo_source,
                                         "lift": self.a.lift, "speed": self.a.speed, "settle": self.a.settle})

    def replay(self) -> None:
        files = sorted(os.path.join(self.demos, f) for f in os.listdir(self.demos) if f.endswith(".safetensors"))
        out = self.path("replay", "replay.txt")
        os.makedirs(os.path.dirname(out), exist_ok=True)
        py = os.environ.get("SAMTM_PYTHON", os.path.expanduser("~/.cache/samtm/venv/bin/python"))
        proc = subprocess.run([py, os.path.join(HERE, "replay_check.py"), *files, "--max-error", "0.01"],
                              capture_output=True, text=True)
        lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
        with open(out, "w") as f:
            f.write("\n".join(lines) + "\n")
        succeed = sum("replay success True" in ln for ln in lines)
        close = sum("replay success True" in ln and "FAIL" not in ln for ln in lines)
        mark_done(self.path("replay"), {"demos": len(lines), "replay_success": succeed,
                                        "replay_success_within_10mm": close})

    def bc_planner_stub(self) -> str:
        """BC needs no planner; `samtm-train policy` takes the views and dimensions from one."""
        stub = self.path("planners", "bc-stub")
        if not os.path.exists(os.path.join(stub, "config.json")):
            run([self.service_bin, "init-checkpoint", "--preset", "samtm-small", "--variant", "bc", "--out", stub])
        return stub

    def planner(self, variant: str) -> None:
        out = self.path("planners", variant)
        cmd = [self.train_bin, "planner", "--data", self.demos, "--out", out, "--variant", variant,
               "--preset", "samtm-small", "--steps", str(self.a.planner_steps),
               "--batch", str(self.a.planner_batch), "--lr", str(self.a.planner_lr),
               "--warmup", "100", "--val-every", "500", "--checkpoint-every", "100",
               "--max-val-samples", "256", "--quiet"]
        if self.a.planner_dims:
            cmd += ["--dims", self.a.planner_dims]
        if not self.a.planner_regularise:
            cmd.append("--no-augment")
        if os.path.exists(os.path.join(out, "training", "latest")):
            cmd.append("--resume")
            # A run stored with fewer steps than asked for is continued to them (a warm restart
            # of its cosine schedule); its other stored arguments still win.
            if stored_steps(out) < self.a.planner_steps:
                cmd += ["--extend-to", str(self.a.planner_steps)]
        t0 = time.time()
        run(cmd, self.path("logs", f"planner-{variant}.log"), env=TRAIN_ENV)
        mark_done(out, {"variant": variant, "steps": self.a.planner_steps, "dims": self.a.planner_dims,
                        "regularise": self.a.planner_regularise, "last_run_s": round(time.time() - t0)})

    def policy(self, name: str, variant: str, demos: int, steps: int, val_episodes: int, seed: int = 0) -> None:
        out = self.path("policies", name)
        planner = self.bc_planner_stub() if variant == "bc" else self.path("planners", variant)
        cmd = [self.train_bin, "policy", "--data", self.demos, "--planner", planner, "--out", out,
               "--variant", variant, "--demos", str(demos), "--val-episodes", str(val_episodes),
               "--dims", self.policy_dims(planner),
               "--steps", str(steps), "--batch", str(self.a.policy_batch),
               "--window", str(self.a.policy_window), "--lr", str(self.a.policy_lr), "--warmup", "50",
               "--val-every", "250", "--checkpoint-every", "50", "--max-val-windows", "256", "--quiet"]
        if seed:
            cmd += ["--seed", str(seed)]
        if self.a.hide_proprio_group:
            cmd += ["--hide-proprio-group", self.a.hide_proprio_group]
        cmd += ["--min-action-std", str(self.a.min_action_std)]
        if self.a.head_proprio:
            cmd.append("--head-proprio")
        if self.a.head_track_norm:
            cmd.append("--head-track-norm")
        if self.a.spatial_token_norm:
            cmd.append("--spatial-token-norm")
        if self.a.head_plan and variant != "bc":  # BC has no plan: it keeps the CLS head
            cmd.append("--head-plan")
            if self.a.head_plan_summary:
                cmd.append("--head-plan-summary")
            if self.a.head_plan_height:
                cmd.append("--head-plan-height")
            if self.a.head_plan_without_change:
                cmd.append("--head-plan-without-change")
            if self.a.head_plan_noise > 0:
                cmd += ["--head-plan-noise", str(self.a.head_plan_noise)]
        if self.a.head_linear:
            cmd.append("--head-linear")
        if not self.a.policy_regularise:
            cmd.append("--no-augment")
        for flag, value in (("--hue-jitter", self.a.hue_jitter), ("--colour-jitter", self.a.colour_jitter)):
            if value is not None:
                cmd += [flag, str(value)]
        if self.a.track_samplings > 1:
            cmd += ["--track-samplings", str(self.a.track_samplings)]
        if os.path.exists(os.path.join(out, "training", "latest")):
            cmd.append("--resume")
        t0 = time.time()
        run(cmd, self.path("logs", f"policy-{name}.log"), env=TRAIN_ENV)
        mark_done(out, {"variant": variant, "demos": demos, "steps": steps, "val_episodes": val_episodes,
                        "head_proprio": self.a.head_proprio, "head_track_norm": self.a.head_track_norm,
                        "spatial_token_norm": self.a.spatial_token_norm,
                        "head_plan": self.a.head_plan and variant != "bc",
                        "head_plan_summary": self.a.head_plan and self.a.head_plan_summary and variant != "bc",
                        "head_plan_height": self.a.head_plan and self.a.head_plan_height and variant != "bc",
                        "head_linear": self.a.head_linear,
                        "head_plan_without_change": self.a.head_plan and self.a.head_plan_without_change and variant != "bc",
                        "head_plan_noise": self.a.head_plan_noise if self.a.head_plan and variant != "bc" else 0.0,
                        "seed": seed,
                        "regularise": self.a.policy_regularise,
                        "hue_jitter": self.a.hue_jitter, "colour_jitter": self.a.colour_jitter,
                        "last_run_s": round(time.time() - t0)})

    def policy_dims(self, planner: str) -> str:
        """The planner folder's policy dimensions with the history window set to --policy-window
        (the served history follows it: the service keeps `window` steps per session)."""
        with open(os.path.join(planner, "config.json")) as f:
            dims = json.load(f)["policy"]
        dims["window"] = self.a.policy_window
        suffix = ""
        if not self.a.policy_regularise:
            dims["dropout"], dims["drop_path"] = 0.0, 0.0
            suffix = "-nodrop"
        path = os.path.join(self.data, "policies",
                            f"dims-{os.path.basename(planner)}-w{self.a.policy_window}{suffix}.json")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        # A temporary name of this thread's own: with --jobs 2 two seeds of one method write the
        # same file at once (the same content), and a shared name lost one of the renames.
        tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
        with open(tmp, "w") as f:
            json.dump(dims, f, indent=1)
        os.replace(tmp, path)
        return path

    def evaluate(self, name: str, episodes: int) -> None:
        out = self.path("eval", name)
        run([os.path.join(HERE, "evaluate"), "--task", TASK, "--episodes", str(episodes),
             "--seed-start", str(self.a.eval_seed_start), "--checkpoint", self.path("policies", name),
             "--out", out, "--max-steps", str(self.a.horizon), "--reconnect-timeout", "120"],
            self.path("logs", f"eval-{name}.log"), env={"SAMTM_SERVICE_BIN": self.service_bin})
        mark_done(out, {"episodes": episodes, "horizon": self.a.horizon})

    def results(self) -> None:
        run([sys.executable, os.path.join(HERE, "table1_results.py"), "--data", self.data,
             "--out", os.path.abspath(self.a.results), "--horizon", str(self.a.horizon)])

    def reopen_short_planners(self) -> None:
        """A planner finished with fewer steps than --planner-steps asks for is not done: its
        done.json goes, so that its stage continues it (`planner` adds --extend-to). Policies
        already trained on the shorter planner are named, not deleted."""
        for variant in ("samtm", "atm"):
            out = self.path("planners", variant)
            if not done(out):
                continue
            with open(os.path.join(out, "done.json")) as f:
                steps = int(json.load(f).get("steps", 0))
            if steps >= self.a.planner_steps:
                continue
            os.remove(os.path.join(out, "done.json"))
            log(f"planner-{variant}: done with {steps} steps; continuing to {self.a.planner_steps}")
            stale = [n for n in os.listdir(self.path("policies")) if done(self.path("policies", n))] \
                if os.path.isdir(self.path("policies")) else []
            if stale:
                log(f"  policies done on the shorter planners (delete them to retrain): {', '.join(sorted(stale))}")

    # -- order --------------------------------------------------------------------------------
    def stages(self):
        """(name, folder with done.json or None, function, stages it needs), in run order."""
        a = self.a
        sanity = lambda name, variant: lambda: self.policy(  # noqa: E731
            name, variant, a.sanity_demos, a.sanity_steps or a.policy_steps, a.sanity_val_episodes)
        pol = lambda name, variant: lambda: self.policy(  # noqa: E731
            name, variant, a.policy_demos, a.policy_steps, 3)
        # The sanity runs are named after their demo count (bc50, samtm245, ...).
        bc_s, samtm_s = f"bc{a.sanity_demos}", f"samtm{a.sanity_demos}"
        ev = lambda name, episodes: lambda: self.evaluate(name, episodes)  # noqa: E731
        return [
            ("collect", self.path("collect"), self.collect, []),
            ("replay", self.path("replay"), self.replay, ["collect"]),
            (bc_s, self.path("policies", bc_s), sanity(bc_s, "bc"), ["collect"]),
            (f"eval-{bc_s}", self.path("eval", bc_s), ev(bc_s, a.sanity_episodes), [bc_s]),
            ("planner-samtm", self.path("planners", "samtm"), lambda: self.planner("samtm"), ["collect"]),
            (samtm_s, self.path("policies", samtm_s), sanity(samtm_s, "samtm"), ["planner-samtm"]),
            (f"eval-{samtm_s}", self.path("eval", samtm_s), ev(samtm_s, a.sanity_episodes), [samtm_s]),
            ("planner-atm", self.path("planners", "atm"), lambda: self.planner("atm"), ["collect"]),
            ("samtm", self.path("policies", "samtm"), pol("samtm", "samtm"), ["planner-samtm"]),
            ("atm", self.path("policies", "atm"), pol("atm", "atm"), ["planner-atm"]),
            ("bc", self.path("policies", "bc"), pol("bc", "bc"), ["collect"]),
            ("eval-samtm", self.path("eval", "samtm"), ev("samtm", a.episodes), ["samtm"]),
            ("eval-atm", self.path("eval", "atm"), ev("atm", a.episodes), ["atm"]),
            ("eval-bc", self.path("eval", "bc"), ev("bc", a.episodes), ["bc"]),
            *self.seed_stages(),
            *self.curve_stages(),
            ("results", None, self.results, []),
        ]

    def curve_stages(self):
        """With --curve N,M,...: each method again on the first N action-labelled demos with the
        table's settings (steps, heads, planners; the next 3 demos validate), named `samtm25`,
        `atm25`, `bc25` and evaluated on --curve-episodes episodes: the data-efficiency curve.
        SAMTM and ATM first for every count (their plan heads train in seconds), BC last (its
        CLS head trains the image encoder: about 16 minutes a run, two side by side, in session 25)."""
        a, out = self.a, []
        planner = {"samtm": ["planner-samtm"], "atm": ["planner-atm"], "bc": ["collect"]}
        for group in (("samtm", "atm"), ("bc",)):
            for n in a.curve:
                for variant in group:
                    name = f"{variant}{n}"
                    train = lambda nm=name, v=variant, d=n: self.policy(nm, v, d, a.policy_steps, 3)  # noqa: E731
                    out += [(name, self.path("policies", name), train, planner[variant]),
                            (f"eval-{name}", self.path("eval", name),
                             lambda nm=name: self.evaluate(nm, a.curve_episodes or a.episodes), [name])]
        return out

    def seed_stages(self):
        """With --policy-seeds N: each method's policy again with training seeds 1..N-1
        (`samtm-seed1`, ...) and its evaluation on the same episodes; the table's row is seed 0,
        results.md adds the rates pooled over the seeds."""
        a, out = self.a, []
        planner = {"samtm": ["planner-samtm"], "atm": ["planner-atm"], "bc": ["collect"]}
        for seed in range(1, a.policy_seeds):
            for variant in ("samtm", "atm", "bc"):
                name = f"{variant}-seed{seed}"
                train = lambda n=name, v=variant, s=seed: self.policy(  # noqa: E731
                    n, v, a.policy_demos, a.policy_steps, 3, seed=s)
                out += [(name, self.path("policies", name), train, planner[variant]),
                        (f"eval-{name}", self.path("eval", name),
                         lambda n=name: self.evaluate(n, a.episodes), [name])]
        return out


def stored_steps(run: str) -> int:
    """The step count a training run in `run` was started with (its latest snapshot's stored
    arguments)."""
    with open(os.path.join(run, "training", "latest")) as f:
        snapshot = f.read().strip()
    with open(os.path.join(run, "training", snapshot, "state.json")) as f:
        return int(json.load(f)["args"]["train"]["steps"])


def schedule(stages, jobs: int, until: str | None, only: str | None, skip=()) -> None:
    """Runs the stages up to `until` (or just `only`, whatever it needs), at most `jobs` at a
    time, each once the stages it needs are done; `results` last. With one job this is the
    list order (every stage's needs come before it in the list). Stages in `skip` are left
    out (a stage that needs one of them waits on it, and the run stops with that error unless
    it is done)."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    names = [s[0] for s in stages]
    stages = [st for st in stages if st[0] not in skip]
    if only:
        stages = [(n, f, fn, []) for n, f, fn, _ in stages if n == only]
    elif until:
        stages = stages[: names.index(until) + 1]
    finished = set()
    for name, folder, _, _ in stages:
        if folder is not None and done(folder):
            log(f"{name}: done")
            finished.add(name)
    pending = [s for s in stages if s[0] not in finished]
    running: dict = {}
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        while pending or running:
            for st in list(pending):
                name, _, fn, needs = st
                if len(running) >= max(1, jobs):
                    break
                if any(n not in finished for n in needs):
                    continue
                if name == "results" and (running or len(pending) > 1):
                    continue
                log(f"{name}: running")
                running[pool.submit(fn)] = name
                pending.remove(st)
            if not running:
                raise SystemExit("stages wait on stages outside the run: " + ", ".join(s[0] for s in pending))
            complete, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in complete:
                name = running.pop(fut)
                fut.result()  # a failed stage stops the driver; its error says which
                finished.add(name)
                log(f"{name}: finished")


def demo_counts(text: str) -> list[int]:
    """`10,25,50` -> [10, 25, 50]; each count at least 1 and listed once."""
    try:
        counts = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of demo counts: {text!r}")
    if not counts or min(counts) < 1 or len(set(counts)) != len(counts):
        raise argparse.ArgumentTypeError(f"demo counts must be distinct and at least 1: {text!r}")
    return counts


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="bulk data folder (outside the repository)")
    p.add_argument("--results", default=os.path.join(REPO, "docs", "results", "table1"))
    p.add_argument("--until", default=None, help="stop after this stage")
    p.add_argument("--only", default=None, help="run just this stage (if not done)")
    p.add_argument("--skip", default=None,
                   help="comma-separated stages left out of this run (e.g. the sanity stages, when their "
                        "results come from another run); a stage that needs a skipped one must find it done")
    p.add_argument("--jobs", type=int, default=1,
                   help="stages run side by side, each on one compute thread (2 on a 2-core machine: "
                        "about 1.7x the throughput of one stage on 2 threads)")
    p.add_argument("--demos", type=int, default=250)
    p.add_argument("--demo-source", choices=["scripted", "planner"], default="scripted",
                   help="scripted: the state-feedback controller of scripted.py (a state MLP clones it, it does not "
                        "clone the motion planner's demos; findings.md, session 7); planner: the shipped motion planner")
    p.add_argument("--lift", type=float, default=0.2, help="scripted demos: the tool's lift (m)")
    p.add_argument("--speed", type=float, default=3.0, help="planner joint velocity/acceleration limits (--demo-source planner)")
    p.add_argument("--settle", type=int, default=5, help="steps kept after the first success")
    p.add_argument("--planner-steps", type=int, default=3000)
    p.add_argument("--planner-batch", type=int, default=32)
    p.add_argument("--planner-lr", type=float, default=5e-4)
    p.add_argument("--planner-dims", default=None,
                   help="planner dimensions JSON (samtm-train planner --dims) instead of samtm-small's")
    p.add_argument("--planner-regularise", action=argparse.BooleanOptionalAction, default=True,
                   help="--no-planner-regularise trains the planners without augmentation (and, with "
                        "--planner-dims, whatever dropout and mask_ratio the file sets): session 16 measured "
                        "them underfitting, validation no worse than training")
    p.add_argument("--policy-steps", type=int, default=1300)
    p.add_argument("--policy-batch", type=int, default=16,
                   help="windows per policy step (16 windows x 2 steps: the 32 frames per step of earlier runs)")
    p.add_argument("--policy-window", type=int, default=2,
                   help="steps of history the policy sees (2: the current step and the last one, so the policy "
                        "sees the arm's motion; a state MLP needs it to clone the scripted demos, 13/20 vs 0/20; with "
                        "10 steps BC on the motion-planner demos copied its proprio history and ignored its images; findings.md)")
    p.add_argument("--hide-proprio-group", default="1",
                   help="proprio groups the policies are not shown (comma-separated indices; '' = none). Default 1, "
                        "the finger widths: read, they made SAMTM-50 close the gripper at steps 2-8 (findings.md)")
    p.add_argument("--min-action-std", type=float, default=0.1,
                   help="action std floor of the normalisation (0.1: the rotation deltas, stds 0.02-0.04, no longer "
                        "dominate the loss; SAMTM-50 validation 0.16 of the mean action's error instead of 0.21, findings.md)")
    p.add_argument("--head-proprio", action=argparse.BooleanOptionalAction, default=True,
                   help="the policies' head reads the proprio and its change (samtm-train --head-proprio; the "
                        "scripted demos' actions depend on the last step's motion, findings.md, session 9)")
    p.add_argument("--head-track-norm", action=argparse.BooleanOptionalAction, default=True,
                   help="a BatchNorm on the policy head's track input (samtm-train --head-track-norm; an MLP on "
                        "unstandardised mask points: 1/20 against 5/20, findings.md, session 9)")
    p.add_argument("--spatial-token-norm", action=argparse.BooleanOptionalAction, default=False,
                   help="a BatchNorm on the policies' spatial token (samtm-train --spatial-token-norm): it removes the "
                        "constant offset that drowns the images, but SAMTM-50 and BC-50 still ignored them with it "
                        "(findings.md, session 10), so off by default")
    p.add_argument("--head-plan", action=argparse.BooleanOptionalAction, default=False,
                   help="SAMTM's and ATM's heads read the plan, not the scene (samtm-train --head-plan: the tracks' "
                        "displacement, the proprio change and orientation, no images or TCP position); BC keeps its "
                        "CLS head. The state-space analogue: 9/20 from 5 demos against 1/20 (findings.md, session 14)")
    p.add_argument("--head-plan-summary", action=argparse.BooleanOptionalAction, default=False,
                   help="with --head-plan: the head reads per group of query points (SAMTM's gripper, tool and cube "
                        "quotas, one group per grid view) the mean displacement and the spread's change "
                        "(samtm-train --head-plan-summary) instead of every point's displacement")
    p.add_argument("--head-plan-height", action=argparse.BooleanOptionalAction, default=False,
                   help="with --head-plan: the head reads the TCP's height too, not its x, y (samtm-train "
                        "--head-plan-height: the table's height is the same in every scene)")
    p.add_argument("--head-plan-without-change", action=argparse.BooleanOptionalAction, default=False,
                   help="with --head-plan: the head does not read the proprio change (samtm-train "
                        "--head-plan-without-change)")
    p.add_argument("--policy-seeds", type=int, default=1, metavar="N",
                   help="train and evaluate every method's policy with N training seeds (0..N-1; the table's row is "
                        "seed 0, results.md adds the success pooled over the seeds: with 5 demos one policy's 40 "
                        "episodes move by about 2 successes between seeds)")
    p.add_argument("--head-plan-noise", type=float, default=0.0, metavar="STD",
                   help="with --head-plan: Gaussian noise of this std on the head's standardised plan input in "
                        "training (samtm-train --head-plan-noise; needs --head-track-norm; 0: off)")
    p.add_argument("--head-linear", action=argparse.BooleanOptionalAction, default=False,
                   help="every policy's action head is one linear layer (samtm-train --head-linear)")
    p.add_argument("--policy-regularise", action=argparse.BooleanOptionalAction, default=True,
                   help="dropout 0.1, drop_path 0.1 and image augmentation in the policies (ATM's); "
                        "--no-policy-regularise trains without them (SAMTM-245: 6/20 against 2/20 with them, "
                        "it underfits; findings.md, session 10)")
    p.add_argument("--hue-jitter", type=float, default=None,
                   help="policy augmentation's hue shift range (samtm-train's default: ATM's 0.3)")
    p.add_argument("--colour-jitter", type=float, default=None,
                   help="policy augmentation's brightness/contrast/saturation range (default: ATM's 0.3)")
    p.add_argument("--track-samplings", type=int, default=1,
                   help="query-point samplings per frame whose planner tracks the policy training caches (mask "
                        "sampling; one drawn per step). 1 in the session-9 runs")
    p.add_argument("--policy-lr", type=float, default=2e-3,
                   help="peak policy learning rate (2e-3: lower training loss than 5e-4 in a 200-step probe on 5 demos; findings.md)")
    p.add_argument("--policy-demos", type=int, default=5)
    p.add_argument("--sanity-demos", type=int, default=50)
    p.add_argument("--sanity-steps", type=int, default=None,
                   help="training steps of the sanity policies (default: --policy-steps)")
    p.add_argument("--sanity-val-episodes", type=int, default=3,
                   help="demos after the sanity policies' training demos held out for validation")
    p.add_argument("--sanity-episodes", type=int, default=20)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--eval-seed-start", type=int, default=100_000)
    p.add_argument("--curve", type=demo_counts, default=[], metavar="N,M,...",
                   help="the data-efficiency curve: every method also trained on the first N demos "
                        "(the table's settings) and evaluated; runs named samtmN, atmN, bcN")
    p.add_argument("--curve-episodes", type=int, default=None,
                   help="episodes per curve evaluation (default: --episodes)")
    p.add_argument("--horizon", type=int, default=150,
                   help="evaluation step cap, the same for every method (<= 2x the mean demo length: scripted "
                        "demos, mean 78 steps; 220 for the motion planner's 126)")
    return p


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    exp = Experiment(args)
    # One driver per data folder: two would train into the same run folders.
    import fcntl

    lock = open(os.path.join(exp.data, ".table1.lock"), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(f"another table1 driver is running on {exp.data}")
    if args.sanity_demos in args.curve or args.policy_demos in args.curve:
        p.error(f"--curve repeats a count that the sanity runs ({args.sanity_demos}) or the table "
                f"({args.policy_demos}) already train, with their own settings")
    stage_names = [s[0] for s in exp.stages()]
    skip = [n for n in (args.skip or "").split(",") if n]
    for name in (args.only, args.until, *skip):
        if name is not None and name not in stage_names:
            p.error(f"unknown stage {name}; stages: {', '.join(stage_names)}")
    if args.jobs > 1:
        JOB_ENV["RAYON_NUM_THREADS"] = "1"
    # The whole workspace, as the README builds it: `-p samtm-train -p samtm-service` alone
    # unifies other dependency features and rebuilds candle and the tokenizer (minutes).
    run(["cargo", "build", "--release", "-q", "--workspace"])
    exp.reopen_short_planners()
    schedule(exp.stages(), args.jobs, args.until, args.only, skip)
    return 0


if __name__ == "__main__":
    sys.exit(main())
