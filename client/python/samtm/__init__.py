"""samtm: Python client of samtm-service over iceoryx2 shared memory.

    import samtm
    with samtm.Client("default", timeout=5.0) as client:
        r = client.step(images={"base_camera": rgb, "hand_camera": wrist},
                        segmentation={"base_camera": labels}, proprio=proprio,
                        episode_start=True, want_tracks=True)
        env.step(r.action)      # r.action, r.chunk, r.tracks: views of shared memory,
                                # valid until the client's next call (r.copy() to keep)

`samtm.NativeClient` has the same interface with its step done by the Rust client in one
ctypes call (libsamtm_native.so, `cargo build --release -p samtm-native`): less overhead beside
a simulator, where the interpreted client runs with cold caches.
"""

from .client import DEFAULT_VIEWS, STAGES, Client, StepResult
from .errors import (
    InternalError,
    InvalidInput,
    LayoutMismatch,
    MasksRequired,
    OutOfOrder,
    ProtocolError,
    Rejected,
    SamtmError,
    ServiceGone,
    ServiceNotFound,
    StepRunning,
    Timeout,
    UnknownSession,
    VersionMismatch,
)
from .native import NativeClient, NativeUnavailable
from .schema import PROTOCOL_VERSION, check_layout, load_layout

__all__ = [
    "Client", "StepResult", "DEFAULT_VIEWS", "STAGES", "PROTOCOL_VERSION", "check_layout", "load_layout",
    "SamtmError", "LayoutMismatch", "ServiceNotFound", "ServiceGone", "Timeout", "VersionMismatch",
    "InvalidInput", "MasksRequired", "Rejected", "UnknownSession", "InternalError", "ProtocolError",
    "OutOfOrder", "StepRunning", "NativeClient", "NativeUnavailable",
]
