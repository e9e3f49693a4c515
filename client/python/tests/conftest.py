"""Fixtures: a real `samtm-service serve` process on a real checkpoint, in a domain of its own.

Environment:
  SAMTM_SERVICE_BIN       the service binary (default: <cargo target>/debug/samtm-service)
  SAMTM_TEST_CHECKPOINT   a checkpoint directory (default: a freshly initialised samtm-small
                          one made by `samtm-service init-checkpoint`, else assets/checkpoint)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]


def service_bin() -> Path:
    if os.environ.get("SAMTM_SERVICE_BIN"):
        return Path(os.environ["SAMTM_SERVICE_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    return target / "debug" / "samtm-service"


class ServiceProcess:
    """One `samtm-service serve` child; restartable under the same name and domain."""

    def __init__(self, checkpoint: Path, name: str, domain: str, log_dir: Path, config: dict | None = None):
        self.checkpoint, self.name, self.domain, self.log_dir = checkpoint, name, domain, log_dir
        self.config_path = None
        if config is not None:
            self.config_path = log_dir / f"{name}-config.json"
            self.config_path.write_text(json.dumps(config))
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> "ServiceProcess":
        exe = service_bin()
        if not exe.exists():
            pytest.fail(f"{exe} missing: build it with `cargo build -p samtm-service` (or set SAMTM_SERVICE_BIN)")
        cmd = [str(exe), "serve", "--checkpoint", str(self.checkpoint), "--name", self.name]
        if self.config_path is not None:
            cmd += ["--config", str(self.config_path)]
        self.starts += 1
        log = open(self.log_dir / f"{self.name}-{self.starts}.log", "w")
        env = {**os.environ, "SAMTM_DOMAIN": self.domain}
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        return self

    def wait_ready(self, timeout: float = 120.0) -> None:
        """Waits until a client can connect (the service loads and warms up first)."""
        import samtm

        deadline = time.monotonic() + timeout
        while True:
            if self.proc is not None and self.proc.poll() is not None:
                pytest.fail(f"samtm-service exited with {self.proc.returncode}: {self.log_tail()}")
            try:
                with samtm.Client(self.name, timeout=5.0, domain=self.domain, connect_timeout=1.0) as c:
                    c.health()
                return
            except samtm.SamtmError:
                if time.monotonic() > deadline:
                    pytest.fail(f"samtm-service not ready after {timeout} s: {self.log_tail()}")

    def log_tail(self) -> str:
        logs = sorted(self.log_dir.glob(f"{self.name}-*.log"))
        return logs[-1].read_text()[-2000:] if logs else "(no log)"

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


def _init_checkpoint(out: Path) -> Path:
    exe = service_bin()
    r = subprocess.run([str(exe), "init-checkpoint", "--preset", "samtm-small", "--variant", "samtm",
                        "--out", str(out)], capture_output=True, text=True)
    if r.returncode == 0 and (out / "config.json").exists():
        return out
    bundled = REPO / "assets" / "checkpoint"
    if (bundled / "config.json").exists():
        return bundled
    pytest.fail(f"no checkpoint: set SAMTM_TEST_CHECKPOINT, or `{exe} init-checkpoint` failed: {r.stderr[-1000:]}")


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    if os.environ.get("SAMTM_TEST_CHECKPOINT"):
        return Path(os.environ["SAMTM_TEST_CHECKPOINT"])
    return _init_checkpoint(tmp_path_factory.mktemp("checkpoint") / "samtm-small")


@pytest.fixture(scope="session")
def domain() -> str:
    # A domain (iceoryx2 prefix) of its own: parallel runs and other services never interfere.
    return f"pyt{uuid.uuid4().hex[:10]}"


@pytest.fixture(scope="session")
def checkpoint_config(checkpoint) -> dict:
    return json.loads((checkpoint / "config.json").read_text())


@pytest.fixture(scope="module")
def service(checkpoint, domain, tmp_path_factory):
    """A service shared by the tests of one module."""
    svc = ServiceProcess(checkpoint, f"py{uuid.uuid4().hex[:8]}", domain, tmp_path_factory.mktemp("svc")).start()
    svc.wait_ready()
    yield svc
    svc.stop()


@pytest.fixture
def make_service(checkpoint, domain, tmp_path):
    """Services owned by one test (restart and kill tests)."""
    made = []

    def make(config: dict | None = None) -> ServiceProcess:
        svc = ServiceProcess(checkpoint, f"py{uuid.uuid4().hex[:8]}", domain, tmp_path, config).start()
        made.append(svc)
        svc.wait_ready()
        return svc

    yield make
    for svc in made:
        if svc.proc is not None and svc.proc.poll() is None:
            try:
                os.kill(svc.proc.pid, signal.SIGCONT)
            except OSError:
                pass
        svc.stop()
