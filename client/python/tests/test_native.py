"""samtm.NativeClient (the Rust client behind ctypes) against a real samtm-service process: the
same actions as samtm.Client, the same typed errors, resends and restarts."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

import samtm
import samtm.native
from test_client import _pause, observation

pytestmark = pytest.mark.skipif(
    samtm.native.library_path() is None,
    reason="libsamtm_native.so not built (cargo build -p samtm-native; scripts/test.d/30 builds it)",
)


def native(service, **kw) -> samtm.NativeClient:
    return samtm.NativeClient(service.name, timeout=kw.pop("timeout", 10.0), domain=service.domain, **kw)


def test_native_serves_the_same_actions_tracks_and_fields_as_the_python_client(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config, seed=5)
    k = checkpoint_config["chunk"]
    runs = []
    for make in (lambda: samtm.Client(service.name, timeout=10.0, domain=service.domain), lambda: native(service)):
        with make() as c:
            rows = []
            for t in range(k + 2):
                r = c.step(images, seg, proprio, episode_start=(t == 0), want_tracks=True, seed=11)
                rows.append(r.copy())
            runs.append(rows)
    for py, nat in zip(*runs):
        np.testing.assert_array_equal(py.action, nat.action)
        np.testing.assert_array_equal(py.chunk, nat.chunk)
        assert (py.step_index, py.chunk_row, py.model_ran, py.period, py.replayed) == (
            nat.step_index, nat.chunk_row, nat.model_ran, nat.period, nat.replayed)
        assert (py.tracks is None) == (nat.tracks is None)
        if py.tracks is not None:
            np.testing.assert_array_equal(py.tracks, nat.tracks)
            np.testing.assert_array_equal(py.query_points, nat.query_points)
        assert nat.latency_us > 0 and nat.client_us["native_round_trip"] > 0
        assert set(nat.timings_us) == set(samtm.STAGES)


def test_native_results_are_valid_until_the_next_step(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    with native(service) as c:
        r = c.step(images, seg, proprio, episode_start=True)
        kept = r.copy()
        assert r.action.shape == (checkpoint_config["policy"]["action_dim"],)
        c.step(images, seg, proprio)
        # The copy owns its memory; the result itself views the client's buffer.
        assert kept.action.base is None or kept.action.base is not r.action.base


def test_native_errors_are_the_python_clients(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    name = checkpoint_config["views"][0]["name"]
    with native(service) as c:
        with pytest.raises(samtm.InvalidInput):
            c.step({name: images[name].astype(np.float32)}, None, proprio, episode_start=True)
        with pytest.raises(samtm.InvalidInput):
            c.step(images, seg, np.array([np.nan] * proprio.size), episode_start=True)
        with pytest.raises(samtm.UnknownSession):
            c.step(images, seg, proprio)  # no episode started
        with pytest.raises(samtm.InvalidInput):  # the service's own check
            c.step(images, seg, proprio[:2], episode_start=True)
        with pytest.raises(samtm.InvalidInput, match="serves one model"):
            c.step(images, seg, proprio, episode_start=True, model="m1")
        with pytest.raises(samtm.InvalidInput, match="no NUL"):
            c.step(images, seg, proprio, episode_start=True, model="m1\0x")
        if checkpoint_config["sampling"]["mode"] == "masks":
            with pytest.raises(samtm.MasksRequired):
                c.step(images, None, proprio, episode_start=True)
        assert c.step(images, seg, proprio, episode_start=True).action.size
        c.prewake()
        assert c.health()["Requests"] > 0


def test_native_no_service_is_service_not_found(domain):
    t0 = time.monotonic()
    with pytest.raises(samtm.ServiceNotFound, match="nobody-serves-this"):
        samtm.NativeClient("nobody-serves-this", timeout=0.3, domain=domain)
    assert time.monotonic() - t0 < 5


def test_a_missing_library_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(samtm.native, "_LIB", None)
    monkeypatch.setenv("SAMTM_NATIVE_LIB", str(tmp_path / "absent.so"))
    with pytest.raises(samtm.NativeUnavailable, match="cargo build --release -p samtm-native"):
        samtm.NativeClient("x", timeout=0.1)


def test_native_timed_out_step_is_resent(make_service, checkpoint_config):
    svc = make_service()
    images, seg, proprio = observation(checkpoint_config)
    with native(svc, timeout=0.3) as c:
        c.step(images, seg, proprio, episode_start=True, seed=7, period=1)
        _pause(svc.proc.pid)
        try:
            with pytest.raises(samtm.Timeout):
                c.step(images, seg, proprio)
        finally:
            os.kill(svc.proc.pid, signal.SIGCONT)
        # The same call again: the step was not counted; the service answers it once.
        deadline = time.monotonic() + 30
        while True:
            try:
                r = c.step(images, seg, proprio)
                break
            except (samtm.StepRunning, samtm.Timeout):
                assert time.monotonic() < deadline
                time.sleep(0.05)
        assert r.step_index == 1
        assert c.step(images, seg, proprio).step_index == 2


def test_native_service_restart_gives_service_gone_then_serves_again(make_service, checkpoint_config):
    svc = make_service()
    images, seg, proprio = observation(checkpoint_config)
    with native(svc, timeout=5.0, connect_timeout=1.0) as c:
        c.step(images, seg, proprio, episode_start=True)
        svc.stop(signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(samtm.ServiceGone):
            c.step(images, seg, proprio)
        assert time.monotonic() - t0 < 5.0, "a dead service must be noticed before the timeout"
        # Not back yet: the episode start says so, and the client stays usable.
        with pytest.raises(samtm.ServiceNotFound):
            c.step(images, seg, proprio, episode_start=True)
        with pytest.raises(samtm.ServiceGone, match="start an episode"):
            c.health()
        svc.start()
        svc.wait_ready()
        with pytest.raises(samtm.UnknownSession):
            c.step(images, seg, proprio)  # the session died with the old service
        r = c.step(images, seg, proprio, episode_start=True)
        assert r.step_index == 0 and np.all(np.isfinite(r.action))
