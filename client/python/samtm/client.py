"""Blocking Python client of samtm-service.

One `Client` holds one session. Observations are written straight into a loaned iceoryx2
request (one `memmove` per image: the only copy), the response is read in place: the arrays of
a `StepResult` are read-only `np.frombuffer` views of the response's shared memory and stay valid
until the next `step()`, `health()`, `end_episode()` or `close()` of the same client (the client
then hands the response slot back to the service). Call `.copy()` on an array to keep it longer.
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from . import errors
from .request import (
    plan_request,
    prepare_embedding,
    prepare_model_name,
    prepare_proprio,
    prepare_views,
    require_episode,
)
from .schema import (
    MESSAGE_LEN,
    PROTOCOL_VERSION,
    ResponseHeader,
    check_layout,
    enum,
    load_layout,
)
from .transport import Ports

# Default view names of the checkpoints (`samtm_models::CheckpointConfig::for_preset`).
DEFAULT_VIEWS = {"base_camera": "external", "hand_camera": "wrist"}
STAGES = ("validate", "session", "batch_wait", "preprocess", "planner", "policy", "ensemble", "total")


@dataclass
class StepResult:
    """One served step. Arrays are views of shared memory: valid until the client's next call."""

    action: np.ndarray  # (A,) f32, ensembled action to execute now
    chunk: np.ndarray  # (k, A) f32, the latest chunk covering this step
    chunk_row: int  # row of `chunk` this step corresponds to
    model_ran: bool  # the model ran for this step (else served from stored chunks)
    period: int  # the session's query period s
    tracks: np.ndarray | None  # (V, P, T, 2) f32 normalised (x/W, y/H), if asked for
    query_points: np.ndarray | None  # (V, P, 2) f32 normalised, if asked for
    timings_us: dict[str, int]  # service-side microseconds per stage
    episode_id: int
    step_index: int
    latency_us: float  # client-side round trip, loan to parsed response
    replayed: bool = False  # a resend (after Timeout) of a step the service had answered: its copy
    # Where the client's time went, microseconds: "prepare" (checking the views, the loan and
    # copying into it, the header), "wait" (send to response, the service's time included),
    # "parse" (status and the arrays). Overhead beside the service: prepare + wait - the
    # service's timings_us["total"] + parse.
    client_us: dict[str, float] | None = None

    def copy(self) -> "StepResult":
        """A copy whose arrays own their memory (survives the next step)."""
        c = lambda a: None if a is None else a.copy()  # noqa: E731
        return StepResult(
            self.action.copy(), self.chunk.copy(), self.chunk_row, self.model_ran, self.period,
            c(self.tracks), c(self.query_points), dict(self.timings_us), self.episode_id,
            self.step_index, self.latency_us, self.replayed,
            None if self.client_us is None else dict(self.client_us),
        )


class Client:
    """Connects to the samtm service `name` in `domain` (default `$SAMTM_DOMAIN` or "samtm").

    timeout: seconds to wait for each response (and for the service at connect).
    wait: "block" sleeps on the `response-ready` event (frees the CPU for the simulator),
          "poll" spins on the response (lowest latency, burns a core).
    views: view name -> role ("external" | "wrist") for the keys of `images`; the roles
           themselves are always accepted as keys.
    """

    def __init__(
        self,
        name: str | None = None,
        timeout: float = 5.0,
        *,
        domain: str | None = None,
        wait: str = "block",
        connect_timeout: float | None = None,
        views: Mapping[str, str] | None = None,
        layout_path: str | None = None,
    ) -> None:
        if wait not in ("block", "poll"):
            raise errors.InvalidInput(f"wait must be 'block' or 'poll', not {wait!r}")
        self.layout = load_layout(layout_path)
        check_layout(self.layout)
        self._status = {v: k for k, v in enum(self.layout, "Status").items()}
        self._kinds = enum(self.layout, "RequestKind")
        self._roles = enum(self.layout, "ViewRole")
        self._metrics = enum(self.layout, "Metric")
        flags = self.layout["flags"]
        self._req_flags = flags["request"]
        self._resp_flags = flags["response"]
        self._no_seg = flags["no_segmentation"]
        self._limits = self.layout["limits"]
        self.name = name or self.layout["services"]["default_name"]
        self.domain = domain or os.environ.get(self.layout["domain"]["env"], self.layout["domain"]["default"])
        self.timeout = float(timeout)
        self.wait = wait
        self.views = {**DEFAULT_VIEWS, **(views or {})}
        self._ports: Ports | None = Ports(
            self.layout, self.name, self.domain, self.timeout if connect_timeout is None else connect_timeout
        )
        self.session_id = int.from_bytes(os.urandom(8), "little") or 1
        self.episode_id = 0
        self._next_step = 0
        self._in_episode = False
        self._response: Any = None  # the response whose memory the last StepResult views

    # -- life cycle -------------------------------------------------------------------------

    def close(self) -> None:
        """Ends the session if one is open and releases every port."""
        if self._ports is None:
            return
        self._release()
        if self._in_episode and self._ports.server_connected():
            try:
                self.end_episode()
            except errors.SamtmError:
                pass
        self._release()
        self._ports.close()
        self._ports = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- requests ---------------------------------------------------------------------------

    def step(
        self,
        images: Mapping[str, Any],
        segmentation: Mapping[str, Any] | None = None,
        proprio: Any = (),
        episode_start: bool = False,
        want_tracks: bool = False,
        *,
        seed: int | None = None,
        task: str | np.ndarray | None = None,
        chunk: int = 0,
        period: int = 0,
        decay: float | None = None,
        model: str | None = None,
    ) -> StepResult:
        """Sends one control step and waits for the action.

        images: view name or role -> HxWx3 uint8 RGB (any C-contiguous array, torch CPU tensors
            included). segmentation: same keys -> HxW class labels (u8; 0 = background).
        proprio: up to 64 floats. episode_start: first step of an episode (also needed after
            ServiceGone; after Timeout/StepRunning the same call resends the step). seed: the query-point sampler's seed for the episode
            (default: the episode id). chunk/period/decay: per-episode overrides (0/None:
            checkpoint defaults). task: instruction text or an f32 embedding. model: at episode
            start, the model to serve the episode (a service with `serve --models`; None: its
            default).
        """
        t_start = time.perf_counter()
        ports = self._connected()
        require_episode(episode_start, self._in_episode)
        views = prepare_views(images, segmentation, self.views, self._roles, self._limits)
        proprio_arr = prepare_proprio(proprio, self._limits)
        task_bytes, task_kind = self._task(task)
        plan = plan_request(views, proprio_arr.size, len(task_bytes))

        model_name = prepare_model_name(model, self._limits) if episode_start else b""
        if episode_start:
            episode_id, step_index = self.episode_id + 1, 0
        else:
            episode_id, step_index = self.episode_id, self._next_step
        flags = 0
        if episode_start:
            flags |= self._req_flags["EPISODE_START"]
        if want_tracks:
            flags |= self._req_flags["WANT_TRACKS"]
        if decay is not None:
            flags |= self._req_flags["OVERRIDE_DECAY"]

        t0 = time.perf_counter()
        self._release()
        request = self._loan(ports, plan.total_len)
        h = request.user_header().contents
        self._fill_header(h, self._kinds["Step"], flags, episode_id, step_index)
        h.seed = episode_id if seed is None else int(seed) & 0xFFFF_FFFF_FFFF_FFFF
        h.num_views = len(views)
        base = request.payload_ptr
        for i, (view, desc) in enumerate(zip(views, plan.views)):
            hv = h.views[i]
            hv.role, hv.width, hv.height = view.role, view.width, view.height
            hv.image_offset = desc.image_offset
            hv.reserved = 0
            ctypes.memmove(base + desc.image_offset, view.rgb.ctypes.data, view.rgb.nbytes)
            if view.seg is None:
                hv.seg_offset = self._no_seg
            else:
                hv.seg_offset = desc.seg_offset
                ctypes.memmove(base + desc.seg_offset, view.seg.ctypes.data, view.seg.nbytes)
        h.proprio_offset, h.proprio_len = plan.proprio_offset, proprio_arr.size
        if proprio_arr.size:
            ctypes.memmove(base + plan.proprio_offset, proprio_arr.ctypes.data, proprio_arr.nbytes)
        h.task_kind, h.task_offset, h.task_len = task_kind, plan.task_offset, len(task_bytes)
        if task_bytes:
            ctypes.memmove(base + plan.task_offset, task_bytes, len(task_bytes))
        h.override_chunk, h.override_period = int(chunk), int(period)
        if model_name:
            h.model[: len(model_name)] = list(model_name)
        h.override_decay = 0.0 if decay is None else float(decay)

        # From here on most failures leave the session's state unknown: a new episode must
        # start. A timeout, a step still running and a model failure leave the step uncounted
        # instead: the same call again resends it (an episode start resends the start).
        resendable = self._in_episode and not episode_start
        self._in_episode = False
        t_send = time.perf_counter()
        try:
            response = self._round_trip(ports, request)
        except errors.Timeout:
            self._in_episode = resendable
            raise
        t_received = time.perf_counter()
        try:
            rh = response.user_header().contents
            self._check_status(rh)
            result = self._parse_step(response, rh)
            t_end = time.perf_counter()
            result.latency_us = (t_end - t0) * 1e6
            result.client_us = {
                "prepare": (t_send - t_start) * 1e6,
                "wait": (t_received - t_send) * 1e6,
                "parse": (t_end - t_received) * 1e6,
            }
        except errors.SamtmError as e:
            response.delete()  # a traceback would otherwise hold the slot
            if isinstance(e, (errors.StepRunning, errors.InternalError)):
                self._in_episode = resendable
            raise
        self._response = response
        self.episode_id, self._next_step, self._in_episode = episode_id, step_index + 1, True
        return result

    def prewake(self) -> None:
        """Tells a sleeping service that a step follows soon: call it when the next observation
        starts to be prepared (as the simulator step returns). The service wakes and spins for
        the request (`wake_spin_us`, 2 ms by default), so its wake-up (about 0.1 ms on a VM)
        overlaps the preparation instead of following the send. One notification."""
        try:
            self._connected().notifier.notify()
        except errors.SamtmError:
            raise
        except Exception:  # noqa: BLE001 - a polling service does not need it
            pass

    def health(self) -> dict[str, int]:
        """The service's metrics (requests, errors, latency percentiles in ns, open sessions...)."""
        ports = self._connected()
        self._release()
        request = self._loan(ports, 0)
        self._fill_header(request.user_header().contents, self._kinds["Health"], 0, 0, 0)
        response = self._round_trip(ports, request)
        try:
            self._check_status(response.user_header().contents)
            mv = response.payload().as_memory_view()
            n = self._limits["num_metrics"]
            if len(mv) < 8 * n:
                raise errors.ProtocolError(f"health response of {len(mv)} bytes; {8 * n} expected")
            values = np.frombuffer(mv, dtype="<u8", count=n).tolist()
        finally:
            response.delete()
        return {name: int(values[i]) for name, i in self._metrics.items()}

    def end_episode(self) -> None:
        """Releases this client's session in the service now (it is also released when this
        process dies or after the service's idle timeout)."""
        ports = self._connected()
        self._release()
        request = self._loan(ports, 0)
        self._fill_header(request.user_header().contents, self._kinds["EndSession"], 0, self.episode_id, 0)
        self._in_episode = False
        response = self._round_trip(ports, request)
        try:
            self._check_status(response.user_header().contents)
        except errors.UnknownSession:
            pass
        finally:
            response.delete()

    # -- internals --------------------------------------------------------------------------

    def _connected(self) -> Ports:
        if self._ports is None:
            raise errors.ServiceGone("the client is closed")
        return self._ports

    def _release(self) -> None:
        """Hands the previous response's shared-memory slot back (invalidates its arrays)."""
        if self._response is not None:
            self._response.delete()
            self._response = None

    def _fill_header(self, h: Any, kind: int, flags: int, episode_id: int, step_index: int) -> None:
        ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(h))
        h.protocol_version = PROTOCOL_VERSION
        h.kind = kind
        if self.wait == "block":
            flags |= self._req_flags["NOTIFY"]
            lid = self._ports.listener_id if self._ports else 0
            h.listener_id[0] = lid & 0xFFFF_FFFF_FFFF_FFFF
            h.listener_id[1] = lid >> 64
        h.flags = flags
        h.session_id = self.session_id
        h.episode_id = episode_id
        h.step_index = step_index

    def _task(self, task: str | np.ndarray | None) -> tuple[bytes, int]:
        kinds = enum(self.layout, "TaskKind")
        if task is None:
            return b"", kinds["None"]
        if isinstance(task, str):
            data, kind = task.encode("utf-8"), kinds["Text"]
        else:
            data, kind = prepare_embedding(task).tobytes(), kinds["Embedding"]
        if len(data) > self._limits["max_task_bytes"]:
            raise errors.InvalidInput(f"task of {len(data)} bytes; at most {self._limits['max_task_bytes']}")
        return data, kind

    def _loan(self, ports: Ports, length: int) -> Any:
        if not ports.server_connected():
            raise errors.ServiceGone(f"samtm service {self.name!r} has no server attached (stopped or restarting)")
        try:
            return ports.client.loan_slice_uninit(max(length, 1))
        except Exception as e:  # iox2.LoanError: out of shared memory or too many loans
            raise errors.Rejected(f"cannot loan a {length}-byte request: {e}") from e

    def _round_trip(self, ports: Ports, request: Any) -> Any:
        """Sends `request`, wakes the service, waits for the one response."""
        ports.drain()
        serving = ports.serving()
        try:
            pending = request.assume_init().send()
        except Exception as e:  # iox2.RequestSendError: the server went away meanwhile
            raise errors.ServiceGone(f"sending to samtm service {self.name!r} failed: {e}") from e
        try:
            ports.notifier.notify()
        except Exception:  # noqa: BLE001 - a polling service does not need the wake-up
            pass
        deadline = time.monotonic() + self.timeout
        next_liveness = time.monotonic() + 0.25
        while True:
            response = pending.receive()
            if response is not None:
                del pending
                return response
            now = time.monotonic()
            if now >= next_liveness:
                # A killed service never answers: is the process we sent to still alive?
                next_liveness = now + 0.25
                now_serving = ports.refresh_serving()
                gone = now_serving is not None and bool(serving) and not (serving & now_serving)
                if not pending.is_connected or gone:
                    # Answered requests read as disconnected too: look once more.
                    response = pending.receive()
                    if response is not None:
                        del pending
                        return response
                    pending.delete()
                    raise errors.ServiceGone(f"samtm service {self.name!r} went away during the request")
            if now >= deadline:
                pending.delete()
                raise errors.Timeout(f"no response from samtm service {self.name!r} within {self.timeout:.3f} s")
            if self.wait == "block":
                remaining = min(deadline, next_liveness) - now
                try:
                    ports.listener.timed_wait(_duration(max(remaining, 1e-4)))
                except Exception as e:  # noqa: BLE001 - iceoryx2's error class is its binding's own
                    # A signal interrupted the wait (EINTR): after SIGSTOP / SIGCONT of this
                    # process, or a handled signal. Look again; Ctrl-C still raises
                    # KeyboardInterrupt at the next bytecode, and the deadline still holds.
                    if "InterruptSignal" not in repr(e) and "InterruptSignal" not in str(e):
                        raise

    def _check_status(self, rh: ResponseHeader) -> None:
        if rh.protocol_version != PROTOCOL_VERSION:
            raise errors.VersionMismatch(
                f"service speaks protocol version {rh.protocol_version}, this client {PROTOCOL_VERSION}"
            )
        name = self._status.get(rh.status)
        if name == "Ok":
            return
        msg = bytes(rh.message[: min(rh.message_len, MESSAGE_LEN)]).decode("utf-8", "replace")
        cls = {
            "VersionMismatch": errors.VersionMismatch,
            "InvalidInput": errors.InvalidInput,
            "UnknownSession": errors.UnknownSession,
            "MasksRequired": errors.MasksRequired,
            "Rejected": errors.Rejected,
            "Internal": errors.InternalError,
            "OutOfOrder": errors.OutOfOrder,
            "StepRunning": errors.StepRunning,
        }.get(name or "", errors.ProtocolError)
        raise cls(f"service: {name or f'status {rh.status}'}: {msg}")

    def _parse_step(self, response: Any, rh: ResponseHeader) -> StepResult:
        """The result; `step` sets its `latency_us` and `client_us` once parsing is done."""
        mv = response.payload().as_memory_view()
        size = len(mv)

        def f32(offset: int, count: int, shape: tuple[int, ...], what: str) -> np.ndarray:
            if offset % 4 or offset + 4 * count > size:
                raise errors.ProtocolError(f"{what}: {count} f32 at {offset} outside the {size}-byte response")
            arr = np.frombuffer(mv, dtype="<f4", count=count, offset=offset).reshape(shape)
            arr.flags.writeable = False
            return arr

        a, k = rh.action_dim, rh.chunk_len
        action = f32(rh.action_offset, a, (a,), "action")
        chunk = f32(rh.chunk_offset, k * a, (k, a), "chunk")
        tracks = query_points = None
        if rh.flags & self._resp_flags["HAS_TRACKS"]:
            v, p, t = rh.track_views, rh.track_points, rh.track_len
            tracks = f32(rh.tracks_offset, v * p * t * 2, (v, p, t, 2), "tracks")
            query_points = f32(rh.query_points_offset, v * p * 2, (v, p, 2), "query points")
        return StepResult(
            action=action,
            chunk=chunk,
            chunk_row=int(rh.chunk_row),
            model_ran=bool(rh.flags & self._resp_flags["MODEL_RAN"]),
            period=int(rh.period),
            tracks=tracks,
            query_points=query_points,
            timings_us=dict(zip(STAGES, list(rh.timings_us))),
            episode_id=int(rh.episode_id),
            step_index=int(rh.step_index),
            latency_us=0.0,
            replayed=bool(rh.flags & self._resp_flags["REPLAYED"]),
        )


def _duration(seconds: float) -> Any:
    import iceoryx2 as iox2

    return iox2.Duration.from_micros(int(seconds * 1e6))
