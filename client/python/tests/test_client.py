"""The Python client against a real samtm-service process over real shared memory."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import samtm
import samtm.client


def observation(config: dict, seed: int = 0):
    """Images and class-label maps for the checkpoint's views; labels in known rectangles."""
    rng = np.random.default_rng(seed)
    size = config["image_size"]
    images, seg = {}, {}
    for view in config["views"]:
        images[view["name"]] = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        labels = np.zeros((size, size), np.uint8)
        # class 1 top-left, 2 top-right, 3 bottom-left quadrant interiors
        q = size // 2
        labels[4:q - 4, 4:q - 4] = 1
        labels[4:q - 4, q + 4:size - 4] = 2
        labels[q + 4:size - 4, 4:q - 4] = 3
        seg[view["name"]] = labels
    proprio = rng.standard_normal(sum(config["policy"]["proprio_dims"])).astype(np.float32)
    return images, seg, proprio


def connect(service, **kw) -> samtm.Client:
    return samtm.Client(service.name, timeout=kw.pop("timeout", 10.0), domain=service.domain, **kw)


def test_episode_steps_return_action_and_chunk(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    a_dim = checkpoint_config["policy"]["action_dim"]
    k = checkpoint_config["chunk"]
    with connect(service) as c:
        for t in range(2 * k + 1):
            r = c.step(images, seg, proprio, episode_start=(t == 0))
            assert r.action.shape == (a_dim,) and r.action.dtype == np.float32
            assert r.chunk.shape == (k, a_dim)
            assert np.all(np.isfinite(r.action)) and np.all(np.isfinite(r.chunk))
            assert r.step_index == t and r.episode_id == c.episode_id
            assert r.period == checkpoint_config["ensembling"]["period"]
            assert 0 <= r.chunk_row < k
            assert r.tracks is None and r.query_points is None
            assert not r.action.flags.writeable, "views of shared memory are read-only"
            assert r.latency_us > 0 and r.timings_us["total"] >= 0


def test_arrays_view_shared_memory_and_copy_keeps_them(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    with connect(service) as c:
        r = c.step(images, seg, proprio, episode_start=True)
        # No copy: the array's memory is the response's shared-memory slice.
        base = r.action.base
        while not isinstance(base, memoryview) and base is not None:
            base = base.base
        assert isinstance(base, memoryview)
        kept = r.copy()
        before = kept.chunk.copy()
        c.step(images, seg, proprio)
        np.testing.assert_array_equal(kept.chunk, before)


def test_tracks_and_query_points_follow_the_masks(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    sampling = checkpoint_config["sampling"]
    horizon = checkpoint_config["planner"]["horizon"]
    with connect(service) as c:
        r = c.step(images, seg, proprio, episode_start=True, want_tracks=True)
        assert r.tracks is not None and r.query_points is not None
        v, p, t, two = r.tracks.shape
        assert (v, two) == (len(checkpoint_config["views"]), 2)
        assert p == sampling["points_per_view"] and t == horizon
        assert r.query_points.shape == (v, p, 2)
        assert np.all(np.isfinite(r.tracks))
        if sampling["mode"] == "masks":
            ext = [i for i, view in enumerate(checkpoint_config["views"]) if view["role"] in ("external", "External")]
            size = checkpoint_config["image_size"]
            qp = r.query_points[ext[0]]
            cols = np.floor(qp[:, 0] * size).astype(int)
            rows = np.floor(qp[:, 1] * size).astype(int)
            labels = seg[checkpoint_config["views"][ext[0]]["name"]][rows, cols]
            assert np.all(labels > 0), "mask-sampled query points must lie on labelled pixels"


def test_both_wait_modes_serve_the_same_actions(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config, seed=3)
    out = []
    for wait in ("block", "poll"):
        with connect(service, wait=wait) as c:
            out.append([c.step(images, seg, proprio, episode_start=(t == 0), seed=7).action.copy() for t in range(3)])
    np.testing.assert_allclose(out[0], out[1], rtol=1e-5, atol=1e-6)


def test_invalid_input_is_typed(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    name = checkpoint_config["views"][0]["name"]
    with connect(service) as c:
        with pytest.raises(samtm.InvalidInput):
            c.step({name: images[name].astype(np.float32)}, None, proprio, episode_start=True)
        with pytest.raises(samtm.InvalidInput):
            c.step(images, {name: seg[name][:10]}, proprio, episode_start=True)
        with pytest.raises(samtm.InvalidInput):
            c.step(images, seg, np.array([np.nan] * proprio.size), episode_start=True)
        with pytest.raises(samtm.UnknownSession):
            c.step(images, seg, proprio)  # no episode started
        # The service's own check: a proprio vector the model cannot take.
        with pytest.raises(samtm.InvalidInput):
            c.step(images, seg, proprio[:2], episode_start=True)
        # Still served afterwards.
        assert c.step(images, seg, proprio, episode_start=True).action.shape[0] > 0


def test_masks_required_without_segmentation(service, checkpoint_config):
    if checkpoint_config["sampling"]["mode"] != "masks":
        pytest.skip("grid checkpoints need no masks")
    images, _seg, proprio = observation(checkpoint_config)
    with connect(service) as c:
        with pytest.raises(samtm.MasksRequired):
            c.step(images, None, proprio, episode_start=True)


def test_version_mismatch_is_typed(service, checkpoint_config, monkeypatch):
    images, seg, proprio = observation(checkpoint_config)
    with connect(service) as c:
        monkeypatch.setattr(samtm.client, "PROTOCOL_VERSION", 99)
        with pytest.raises(samtm.VersionMismatch):
            c.step(images, seg, proprio, episode_start=True)
        monkeypatch.undo()
        assert c.step(images, seg, proprio, episode_start=True).action.size


def test_health_counts_requests_and_sessions(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    with connect(service) as c:
        c.step(images, seg, proprio, episode_start=True)
        h = c.health()
        assert h["Requests"] >= 1 and h["OpenSessions"] >= 1 and h["UptimeMs"] > 0
        c.end_episode()


def test_no_service_is_service_not_found(domain):
    t0 = time.monotonic()
    with pytest.raises(samtm.ServiceNotFound):
        samtm.Client("nobody-serves-this", timeout=0.3, domain=domain)
    assert time.monotonic() - t0 < 5


def test_stalled_service_times_out(make_service, checkpoint_config):
    svc = make_service()
    images, seg, proprio = observation(checkpoint_config)
    with connect(svc, timeout=0.5) as c:
        c.step(images, seg, proprio, episode_start=True)
        os.kill(svc.proc.pid, signal.SIGSTOP)
        try:
            with pytest.raises(samtm.Timeout):
                c.step(images, seg, proprio)
        finally:
            os.kill(svc.proc.pid, signal.SIGCONT)
        c.timeout = 10.0
        assert c.step(images, seg, proprio, episode_start=True).action.size


def test_a_model_name_is_checked(service, checkpoint_config):
    images, seg, proprio = observation(checkpoint_config)
    with connect(service) as c:
        with pytest.raises(samtm.InvalidInput, match="serves one model"):
            c.step(images, seg, proprio, episode_start=True, model="m1")
        with pytest.raises(samtm.InvalidInput, match="at most 31 bytes"):
            c.step(images, seg, proprio, episode_start=True, model="x" * 32)
        assert c.step(images, seg, proprio, episode_start=True).action.size


def _pause(pid: int) -> None:
    """SIGSTOP, then wait until the kernel reports the process stopped."""
    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + 10
    while open(f"/proc/{pid}/stat").read().rsplit(") ", 1)[1][0] != "T":
        assert time.monotonic() < deadline, "the service did not stop"
        time.sleep(0.001)


def test_a_timed_out_step_is_resent_and_answered_once(make_service, checkpoint_config):
    svc = make_service()
    images, seg, proprio = observation(checkpoint_config)
    with connect(svc) as ref:  # the same episode, never interrupted
        want = [ref.step(images, seg, proprio, episode_start=True, seed=7, period=1).copy()]
        want += [ref.step(images, seg, proprio).copy() for _ in range(2)]
        ref.end_episode()
    with connect(svc) as c:
        c.step(images, seg, proprio, episode_start=True, seed=7, period=1)
        c.timeout = 0.3
        _pause(svc.proc.pid)
        try:
            with pytest.raises(samtm.Timeout):
                c.step(images, seg, proprio)
            # The resend joins the first copy in the stopped service's queue: StepRunning.
            c.timeout = 30.0
            waker = threading.Timer(0.3, os.kill, (svc.proc.pid, signal.SIGCONT))
            waker.start()
            with pytest.raises(samtm.StepRunning, match="send it again"):
                c.step(images, seg, proprio)
        finally:
            os.kill(svc.proc.pid, signal.SIGCONT)
        deadline = time.monotonic() + 30
        while True:
            try:
                r = c.step(images, seg, proprio)
                break
            except samtm.StepRunning:
                assert time.monotonic() < deadline
                time.sleep(0.02)
        assert r.replayed and r.model_ran and r.step_index == 1
        np.testing.assert_allclose(r.chunk, want[1].chunk, atol=1e-5)
        r = c.step(images, seg, proprio)
        assert not r.replayed and r.step_index == 2
        np.testing.assert_allclose(r.chunk, want[2].chunk, atol=1e-5)
        assert c.health()["Replays"] >= 1


def test_a_client_stopped_and_continued_mid_wait_goes_on(service, checkpoint_config, tmp_path):
    """SIGSTOP + SIGCONT makes a blocking wait return EINTR (iceoryx2: InterruptSignal) even
    without a handler; the client waits again instead of failing the step (an evaluation paused
    for a benchmark died of it)."""
    import subprocess
    import sys

    script = tmp_path / "client.py"
    script.write_text(
        "import sys, numpy as np, samtm\n"
        "from test_client import observation\n"
        "import json\n"
        "config = json.loads(sys.argv[3])\n"
        "images, seg, proprio = observation(config)\n"
        "with samtm.Client(sys.argv[1], timeout=30.0, domain=sys.argv[2], wait='block') as c:\n"
        "    for t in range(60):\n"
        "        c.step(images, seg, proprio, episode_start=(t == 0))\n"
        "print('done')\n"
    )
    import json

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), *sys.path])}
    child = subprocess.Popen(
        [sys.executable, str(script), service.name, service.domain, json.dumps(checkpoint_config)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    stops = 0
    deadline = time.monotonic() + 120
    while child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.03)
        try:
            os.kill(child.pid, signal.SIGSTOP)
            time.sleep(0.01)
            os.kill(child.pid, signal.SIGCONT)
            stops += 1
        except ProcessLookupError:
            break
    out, err = child.communicate(timeout=60)
    assert child.returncode == 0, f"the client failed after {stops} stops: {err[-2000:]}"
    assert out.strip() == "done" and stops >= 3


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_service_restart_gives_service_gone_then_serves_again(make_service, checkpoint_config, sig):
    svc = make_service()
    images, seg, proprio = observation(checkpoint_config)
    with connect(svc, timeout=5.0) as c:
        c.step(images, seg, proprio, episode_start=True)
        svc.stop(sig)
        t0 = time.monotonic()
        with pytest.raises(samtm.ServiceGone):
            c.step(images, seg, proprio)
        assert time.monotonic() - t0 < 5.0, "a dead service must be noticed before the timeout"
        svc.start()
        svc.wait_ready()
        with pytest.raises(samtm.UnknownSession):
            c.step(images, seg, proprio)  # the session died with the old service
        r = c.step(images, seg, proprio, episode_start=True)
        assert r.step_index == 0 and np.all(np.isfinite(r.action))


def test_too_many_sessions_is_rejected(make_service, checkpoint_config):
    svc = make_service({"max_sessions": 1})
    images, seg, proprio = observation(checkpoint_config)
    with connect(svc) as a, connect(svc) as b:
        a.step(images, seg, proprio, episode_start=True)
        with pytest.raises(samtm.Rejected):
            b.step(images, seg, proprio, episode_start=True)
        a.end_episode()
        assert b.step(images, seg, proprio, episode_start=True).action.size


def test_a_full_service_is_rejected_and_admits_a_client_once_a_killed_one_is_gone(
    make_service, checkpoint_config
):
    svc = make_service()
    limit = samtm.client.load_layout()["services"]["step"]["max_clients"]
    # The last slot is held by another process, killed while the next client waits.
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_A_SLOT, svc.name, svc.domain], stdout=subprocess.PIPE, text=True
    )
    clients = []
    try:
        assert holder.stdout.readline().strip() == "connected"
        clients = [connect(svc) for _ in range(limit - 1)]
        started = time.monotonic()
        with pytest.raises(samtm.Rejected, match="is full"):
            connect(svc, connect_timeout=0.3)
        assert time.monotonic() - started >= 0.3
        threading.Timer(0.2, holder.kill).start()
        with connect(svc, connect_timeout=20.0) as late:
            images, seg, proprio = observation(checkpoint_config)
            assert late.step(images, seg, proprio, episode_start=True).action.size
    finally:
        holder.kill()
        holder.wait()
        for c in clients:
            c.close()


HOLD_A_SLOT = """
import sys, time, samtm
client = samtm.Client(sys.argv[1], domain=sys.argv[2], connect_timeout=60.0)
print("connected", flush=True)
time.sleep(600)
"""
