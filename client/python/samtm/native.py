"""The native step: the Rust client (crate `samtm-native`, `libsamtm_native.so`) called once per
step through ctypes, with the same interface as `Client`.

Why: beside a simulator the pure-Python client's own work (checking the header fields one by
one, the loan, parsing the response into numpy views) runs with cold caches after every
simulator step and costs about 0.3 ms (README, "Beside a real simulator"); the Rust client
does the same work in one call. The observation is still checked here (shapes and dtypes,
which make the pointers handed to Rust safe), by the same `prepare_views` as `Client`.

The library is found at `$SAMTM_NATIVE_LIB`, else in the repository's cargo target folder
(release first, then debug): build it with `cargo build --release -p samtm-native`.
"""

from __future__ import annotations

import ctypes
import os
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import errors
from .client import DEFAULT_VIEWS, STAGES, StepResult
from .request import prepare_embedding, prepare_model_name, prepare_proprio, prepare_views, require_episode
from .schema import PROTOCOL_VERSION, check_layout, enum, load_layout

_ERR_LEN = 512
_NUM_STAGES = 8
# samtm_native_version() = protocol version * 100 + this ABI revision (`samtm-native`'s lib.rs):
# a library of another revision has other structs and is refused.
_ABI_REVISION = 1

# Status codes of samtm-native (`SAMTM_ERR_*`), in its order.
_ERRORS = {
    1: errors.Timeout,
    2: errors.ServiceGone,
    3: errors.VersionMismatch,
    4: errors.InvalidInput,
    5: errors.MasksRequired,
    6: errors.UnknownSession,
    7: errors.Rejected,
    8: errors.InternalError,
    9: errors.OutOfOrder,
    10: errors.StepRunning,
    11: errors.ProtocolError,
    12: errors.SamtmError,
    13: errors.ServiceNotFound,
    14: errors.SamtmError,
}
_MODEL_RAN, _REPLAYED, _HAS_TRACKS = 1, 2, 4


class NativeUnavailable(errors.SamtmError):
    """libsamtm_native.so was not found or does not match this client's protocol."""


class _View(ctypes.Structure):
    _fields_ = [
        ("role", ctypes.c_uint32), ("width", ctypes.c_uint32), ("height", ctypes.c_uint32),
        ("rgb", ctypes.c_void_p), ("seg", ctypes.c_void_p),
    ]


class _Episode(ctypes.Structure):
    _fields_ = [
        ("episode_id", ctypes.c_uint64), ("seed", ctypes.c_uint64), ("chunk", ctypes.c_uint32),
        ("period", ctypes.c_uint32), ("has_decay", ctypes.c_uint32), ("decay", ctypes.c_float),
        ("model", ctypes.c_char_p),
    ]


class _StepOut(ctypes.Structure):
    _fields_ = [
        ("action", ctypes.c_void_p), ("action_cap", ctypes.c_uint32),
        ("chunk", ctypes.c_void_p), ("chunk_cap", ctypes.c_uint32),
        ("tracks", ctypes.c_void_p), ("tracks_cap", ctypes.c_uint32),
        ("query_points", ctypes.c_void_p), ("query_points_cap", ctypes.c_uint32),
        ("step_index", ctypes.c_uint64), ("action_dim", ctypes.c_uint32),
        ("chunk_len", ctypes.c_uint32), ("chunk_row", ctypes.c_uint32), ("period", ctypes.c_uint32),
        ("flags", ctypes.c_uint32), ("track_views", ctypes.c_uint32),
        ("track_points", ctypes.c_uint32), ("track_len", ctypes.c_uint32),
        ("timings_us", ctypes.c_uint32 * _NUM_STAGES), ("round_trip_ns", ctypes.c_uint64),
    ]


def library_path() -> Path | None:
    """Where libsamtm_native.so is: `$SAMTM_NATIVE_LIB`, else the cargo target folder."""
    if os.environ.get("SAMTM_NATIVE_LIB"):
        return Path(os.environ["SAMTM_NATIVE_LIB"])
    repo = Path(__file__).resolve().parents[3]
    target = Path(os.environ.get("CARGO_TARGET_DIR", repo / "target"))
    for profile in ("release", "debug"):
        p = target / profile / "libsamtm_native.so"
        if p.exists():
            return p
    return None


_LIB: Any = None


def load_library() -> Any:
    """The loaded library with its signatures (once per process)."""
    global _LIB
    if _LIB is not None:
        return _LIB
    path = library_path()
    if path is None or not path.exists():
        raise NativeUnavailable(
            f"libsamtm_native.so not found ({path or 'no SAMTM_NATIVE_LIB, none in the cargo target folder'}): "
            "build it with `cargo build --release -p samtm-native` or use samtm.Client"
        )
    lib = ctypes.CDLL(str(path))
    lib.samtm_native_version.restype = ctypes.c_uint32
    version = lib.samtm_native_version()
    if version != PROTOCOL_VERSION * 100 + _ABI_REVISION:
        raise NativeUnavailable(
            f"{path} is version {version}, this client needs {PROTOCOL_VERSION * 100 + _ABI_REVISION} "
            "(protocol * 100 + ABI revision): rebuild it with `cargo build --release -p samtm-native`"
        )
    p, u32, err = ctypes.c_void_p, ctypes.c_uint32, [ctypes.c_char_p, ctypes.c_size_t]
    lib.samtm_connect.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_double, ctypes.c_double,
                                  u32, u32, ctypes.POINTER(p)] + err
    lib.samtm_step.argtypes = [p, ctypes.POINTER(_View), u32, p, u32, u32, p, u32, u32,
                               ctypes.POINTER(_Episode), ctypes.POINTER(_StepOut)] + err
    lib.samtm_end_session.argtypes = [p] + err
    lib.samtm_prewake.argtypes = [p] + err
    lib.samtm_health.argtypes = [p, p, u32] + err
    lib.samtm_close.argtypes = [p]
    lib.samtm_close.restype = None
    for f in (lib.samtm_connect, lib.samtm_step, lib.samtm_end_session, lib.samtm_health, lib.samtm_prewake):
        f.restype = ctypes.c_int32
    _LIB = lib
    return lib


class NativeClient:
    """`Client` with its step done by the Rust client (same arguments, errors and results).

    Differences: the arrays of a `StepResult` view this client's own buffers (not shared
    memory), valid until its next step, like `Client`'s; `wait="block"` also wakes just before
    the response is due (`anticipate=False` turns that off).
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
        anticipate: bool = True,
    ) -> None:
        if wait not in ("block", "poll"):
            raise errors.InvalidInput(f"wait must be 'block' or 'poll', not {wait!r}")
        self._lib = load_library()
        self.layout = load_layout(layout_path)
        check_layout(self.layout)
        self._roles = enum(self.layout, "ViewRole")
        self._limits = self.layout["limits"]
        self.name = name or self.layout["services"]["default_name"]
        self.domain = domain or os.environ.get(self.layout["domain"]["env"], self.layout["domain"]["default"])
        self.views = {**DEFAULT_VIEWS, **(views or {})}
        self.timeout = float(timeout)
        self._err = ctypes.create_string_buffer(_ERR_LEN)
        self._wait_mode = 0 if wait == "block" else 1
        self._anticipate = int(bool(anticipate))
        self._connect_timeout = float(self.timeout if connect_timeout is None else connect_timeout)
        self._handle: int | None = self._connect(self._connect_timeout)
        lim = self._limits
        # Output buffers, allocated once: the results view them until the next step.
        self._action = np.zeros(lim["max_action_dim"], np.float32)
        self._chunk = np.zeros(lim["max_chunk"] * lim["max_action_dim"], np.float32)
        self._tracks = np.zeros(lim["max_views"] * lim["max_track_points"] * lim["max_track_len"] * 2, np.float32)
        self._qp = np.zeros(lim["max_views"] * lim["max_track_points"] * 2, np.float32)
        self._out = _StepOut()
        o = self._out
        o.action, o.action_cap = self._action.ctypes.data, self._action.size
        o.chunk, o.chunk_cap = self._chunk.ctypes.data, self._chunk.size
        o.tracks, o.tracks_cap = self._tracks.ctypes.data, self._tracks.size
        o.query_points, o.query_points_cap = self._qp.ctypes.data, self._qp.size
        self._view_structs = (_View * lim["max_views"])()
        self._episode = _Episode()
        self._model_name: bytes | None = None  # kept alive while the episode struct points to it
        self.episode_id = 0
        self._in_episode = False
        self._gone = False  # the service went away: a new connection at the next episode start
        self._closed = False

    def _connect(self, timeout: float) -> int:
        handle = ctypes.c_void_p()
        code = self._lib.samtm_connect(
            self.name.encode(), self.domain.encode(), timeout, self.timeout, self._wait_mode,
            self._anticipate, ctypes.byref(handle), self._err, _ERR_LEN,
        )
        self._check(code)
        return handle.value

    def _check(self, code: int) -> None:
        if code:
            msg = self._err.value.decode("utf-8", "replace")
            raise _ERRORS.get(code, errors.SamtmError)(f"samtm-native: {msg}")

    def _live(self) -> int:
        if self._handle is None:
            raise errors.ServiceGone("the client is closed" if self._closed else
                                     "the samtm service is gone; start an episode to connect again")
        return self._handle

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
        """Sends one control step and waits for the action (see `Client.step`)."""
        t_start = time.perf_counter()
        if self._closed:
            raise errors.ServiceGone("the client is closed")
        require_episode(episode_start, self._in_episode)
        views = prepare_views(images, segmentation, self.views, self._roles, self._limits)
        proprio_arr = prepare_proprio(proprio, self._limits)
        task_kind, task_ptr, task_len, task_keep = 0, None, 0, None
        if isinstance(task, str):
            task_keep = task.encode("utf-8")
            task_kind, task_ptr, task_len = 2, ctypes.cast(ctypes.c_char_p(task_keep), ctypes.c_void_p), len(task_keep)
        elif task is not None:
            task_keep = prepare_embedding(task)
            task_kind, task_ptr, task_len = 1, task_keep.ctypes.data, task_keep.size
        # The overhead figure starts here, at the same point as `Client`'s (after the checks).
        t0 = time.perf_counter()
        vs = self._view_structs
        for i, v in enumerate(views):
            s = vs[i]
            s.role, s.width, s.height = v.role, v.width, v.height
            s.rgb = v.rgb.ctypes.data
            s.seg = None if v.seg is None else v.seg.ctypes.data
        episode = None
        if episode_start:
            e = self._episode
            e.episode_id = self.episode_id + 1
            e.seed = (self.episode_id + 1) if seed is None else int(seed) & 0xFFFF_FFFF_FFFF_FFFF
            e.chunk, e.period = int(chunk), int(period)
            e.has_decay, e.decay = (0, 0.0) if decay is None else (1, float(decay))
            # Checked here as by `Client`: a NUL would cut the C string short.
            self._model_name = prepare_model_name(model, self._limits)
            e.model = self._model_name
            episode = ctypes.byref(e)
        if self._gone:
            # A new node and ports: those of the old service's time may never see the
            # restarted one (`Client::reconnect` keeps the node). If the service is not back
            # yet this raises ServiceNotFound, and the next episode start tries again.
            if self._handle is not None:
                self._lib.samtm_close(self._handle)
                self._handle = None
            self._handle = self._connect(self._connect_timeout)
            self._gone = False
        handle = self._live()
        resendable = self._in_episode and not episode_start
        self._in_episode = False
        t_call = time.perf_counter()
        code = self._lib.samtm_step(
            handle, vs, len(views), proprio_arr.ctypes.data if proprio_arr.size else None, proprio_arr.size,
            task_kind, task_ptr, task_len, int(bool(want_tracks)), episode, ctypes.byref(self._out),
            self._err, _ERR_LEN,
        )
        t_returned = time.perf_counter()
        if code:
            if code in (1, 8, 10):  # Timeout, Internal, StepRunning: the same call resends
                self._in_episode = resendable
            self._gone = code == 2  # ServiceGone
            self._check(code)
        o = self._out
        a, k = o.action_dim, o.chunk_len
        tracks = query_points = None
        if o.flags & _HAS_TRACKS:
            v, p, t = o.track_views, o.track_points, o.track_len
            tracks = self._tracks[: v * p * t * 2].reshape(v, p, t, 2)
            query_points = self._qp[: v * p * 2].reshape(v, p, 2)
        result = StepResult(
            action=self._action[:a], chunk=self._chunk[: k * a].reshape(k, a), chunk_row=o.chunk_row,
            model_ran=bool(o.flags & _MODEL_RAN), period=o.period, tracks=tracks, query_points=query_points,
            timings_us=dict(zip(STAGES, o.timings_us)), episode_id=self.episode_id + int(episode_start),
            step_index=o.step_index, latency_us=0.0, replayed=bool(o.flags & _REPLAYED),
        )
        t_end = time.perf_counter()
        # As `Client`: prepare = before the call, wait = the call (the Rust client's loan, copy
        # and decoding included), parse = after it; the latency from the end of the checks.
        result.latency_us = (t_end - t0) * 1e6
        result.client_us = {
            "prepare": (t_call - t_start) * 1e6,
            "wait": (t_returned - t_call) * 1e6,
            "parse": (t_end - t_returned) * 1e6,
            "native_round_trip": o.round_trip_ns / 1e3,
        }
        if episode_start:
            self.episode_id += 1
        self._in_episode = True
        return result

    def prewake(self) -> None:
        """Tells a sleeping service that a step follows soon (see `Client.prewake`)."""
        self._check(self._lib.samtm_prewake(self._live(), self._err, _ERR_LEN))

    def health(self) -> dict[str, int]:
        """The service's metrics (as `Client.health`)."""
        values = (ctypes.c_uint64 * self._limits["num_metrics"])()
        self._check(self._lib.samtm_health(self._live(), values, len(values), self._err, _ERR_LEN))
        return {name: int(values[i]) for name, i in enum(self.layout, "Metric").items()}

    def end_episode(self) -> None:
        """Releases this client's session in the service now."""
        self._in_episode = False
        code = self._lib.samtm_end_session(self._live(), self._err, _ERR_LEN)
        if code not in (0, 6):  # an unknown session is already released
            self._check(code)

    def close(self) -> None:
        """Ends the session if one is open and releases the client."""
        self._closed = True
        if self._handle is None:
            return
        if self._in_episode:
            try:
                self.end_episode()
            except errors.SamtmError:
                pass
        self._lib.samtm_close(self._handle)
        self._handle = None

    def __enter__(self) -> "NativeClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
