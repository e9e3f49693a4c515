"""The Table 1 experiment (PullCubeTool-v1: BC, ATM, SAMTM), end to end and resumable.

    table1 --data DIR [--results docs/results/table1] [--until STAGE] [budget options]

Stages, in order; each is idempotent and picks up where it stopped (rerun the same command):
  collect     250 successful motion-planner demos (seeds from 0; collect.py, resumable)
  replay      sanity 1: the stored actions, replayed open-loop, succeed (every demo)
  bc50        sanity 2 (first half): BC trained on the first 50 demos (no planner needed)
  eval-bc50   ... evaluated on --sanity-episodes episodes
  planner-samtm, planner-atm   the track planners on all videos (actions unused)
  samtm50, eval-samtm50        sanity 2 (second half): SAMTM on 50 demos
  samtm, atm, bc               the three policies on the first 5 demos (the table)
  eval-samtm, eval-atm, eval-bc   40 episodes each on seeds from 100000
  results     docs/results/table1/: results.md, results.json, success plot

Bulk data (episodes, training runs, evaluation records) stays under --data; only the small
results go into the repository. Each training run resumes from its latest snapshot; each
evaluation skips the episodes it already recorded. A stage is done when its folder has a
`done.json`. `--until STAGE` stops after that stage.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
TASK = "PullCubeTool-v1"
# mimalloc keeps freed memory instead of returning it to the OS: candle allocates every
# intermediate tensor afresh, and with purging each large one was a fresh zeroed page fault
# (docs/performance.md: 46,392 vs 1,452 page faults in a 3-iteration training bench).
TRAIN_ENV = {"RUST_LOG": "samtm_train=info", "MIMALLOC_PURGE_DELAY": "-1"}


def log(msg: str) -> None:
    print(f"[table1 {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run(cmd: list[str], log_path: str | None = None, env: dict | None = None) -> None:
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
        run([os.path.join(HERE, "collect"), "--task", TASK, "--num", str(self.a.demos),
             "--out", self.demos, "--speed", str(self.a.speed), "--settle", str(self.a.settle)],
            self.path("logs", "collect.log"))
        files = sorted(f for f in os.listdir(self.demos) if f.endswith(".safetensors"))
        mark_done(self.path("collect"), {"episodes": len(files), "speed": self.a.speed,
                                         "settle": self.a.settle})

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
        if os.path.exists(os.path.join(out, "training", "latest")):
            cmd.append("--resume")
        t0 = time.time()
        run(cmd, self.path("logs", f"planner-{variant}.log"), env=TRAIN_ENV)
        mark_done(out, {"variant": variant, "steps": self.a.planner_steps, "last_run_s": round(time.time() - t0)})

    def policy(self, name: str, variant: str, demos: int) -> None:
        out = self.path("policies", name)
        planner = self.bc_planner_stub() if variant == "bc" else self.path("planners", variant)
        cmd = [self.train_bin, "policy", "--data", self.demos, "--planner", planner, "--out", out,
               "--variant", variant, "--demos", str(demos), "--val-episodes", "3",
               "--steps", str(self.a.policy_steps), "--batch", str(self.a.policy_batch),
               "--window", "10", "--lr", str(self.a.policy_lr), "--warmup", "50",
               "--val-every", "250", "--checkpoint-every", "50", "--max-val-windows", "64", "--quiet"]
        if os.path.exists(os.path.join(out, "training", "latest")):
            cmd.append("--resume")
        t0 = time.time()
        run(cmd, self.path("logs", f"policy-{name}.log"), env=TRAIN_ENV)
        mark_done(out, {"variant": variant, "demos": demos, "steps": self.a.policy_steps,
                        "last_run_s": round(time.time() - t0)})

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

    # -- order --------------------------------------------------------------------------------
    def stages(self):
        a = self.a
        return [
            ("collect", self.path("collect"), self.collect),
            ("replay", self.path("replay"), self.replay),
            ("bc50", self.path("policies", "bc50"), lambda: self.policy("bc50", "bc", a.sanity_demos)),
            ("eval-bc50", self.path("eval", "bc50"), lambda: self.evaluate("bc50", a.sanity_episodes)),
            ("planner-samtm", self.path("planners", "samtm"), lambda: self.planner("samtm")),
            ("samtm50", self.path("policies", "samtm50"), lambda: self.policy("samtm50", "samtm", a.sanity_demos)),
            ("eval-samtm50", self.path("eval", "samtm50"), lambda: self.evaluate("samtm50", a.sanity_episodes)),
            ("planner-atm", self.path("planners", "atm"), lambda: self.planner("atm")),
            ("samtm", self.path("policies", "samtm"), lambda: self.policy("samtm", "samtm", a.policy_demos)),
            ("atm", self.path("policies", "atm"), lambda: self.policy("atm", "atm", a.policy_demos)),
            ("bc", self.path("policies", "bc"), lambda: self.policy("bc", "bc", a.policy_demos)),
            ("eval-samtm", self.path("eval", "samtm"), lambda: self.evaluate("samtm", a.episodes)),
            ("eval-atm", self.path("eval", "atm"), lambda: self.evaluate("atm", a.episodes)),
            ("eval-bc", self.path("eval", "bc"), lambda: self.evaluate("bc", a.episodes)),
            ("results", None, self.results),
        ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="bulk data folder (outside the repository)")
    p.add_argument("--results", default=os.path.join(REPO, "docs", "results", "table1"))
    p.add_argument("--until", default=None, help="stop after this stage")
    p.add_argument("--only", default=None, help="run just this stage (if not done)")
    p.add_argument("--demos", type=int, default=250)
    p.add_argument("--speed", type=float, default=3.0, help="planner joint velocity/acceleration limits")
    p.add_argument("--settle", type=int, default=5, help="steps kept after the first success")
    p.add_argument("--planner-steps", type=int, default=3000)
    p.add_argument("--planner-batch", type=int, default=32)
    p.add_argument("--planner-lr", type=float, default=5e-4)
    p.add_argument("--policy-steps", type=int, default=1300)
    p.add_argument("--policy-batch", type=int, default=8)
    p.add_argument("--policy-lr", type=float, default=2e-3,
                   help="peak policy learning rate (2e-3: lower training loss than 5e-4 in a 200-step probe on 5 demos; findings.md)")
    p.add_argument("--policy-demos", type=int, default=5)
    p.add_argument("--sanity-demos", type=int, default=50)
    p.add_argument("--sanity-episodes", type=int, default=20)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--eval-seed-start", type=int, default=100_000)
    p.add_argument("--horizon", type=int, default=220,
                   help="evaluation step cap, the same for every method (<= 2x the mean demo length)")
    args = p.parse_args(argv)
    exp = Experiment(args)
    # One driver per data folder: two would train into the same run folders.
    import fcntl

    lock = open(os.path.join(exp.data, ".table1.lock"), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(f"another table1 driver is running on {exp.data}")
    for name in (args.only,) if args.only else ():
        if name not in [s[0] for s in exp.stages()]:
            p.error(f"unknown stage {name}")
    # The whole workspace, as the README builds it: `-p samtm-train -p samtm-service` alone
    # unifies other dependency features and rebuilds candle and the tokenizer (minutes).
    run(["cargo", "build", "--release", "-q", "--workspace"])
    for name, folder, fn in exp.stages():
        if args.only and name != args.only:
            continue
        if folder is not None and done(folder):
            log(f"{name}: done")
        else:
            log(f"{name}: running")
            fn()
        if args.until == name:
            log(f"stopping after {name} (--until)")
            break
    return 0


if __name__ == "__main__":
    sys.exit(main())
