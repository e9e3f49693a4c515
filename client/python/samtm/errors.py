"""Typed errors of the samtm client. All derive from `SamtmError`."""

from __future__ import annotations


class SamtmError(Exception):
    """Base class of every error the client raises."""


class LayoutMismatch(SamtmError):
    """The Python ctypes mirror differs from the Rust crate's layout description."""


class ServiceNotFound(SamtmError):
    """No samtm service of that name answered within the connect timeout."""


class ServiceGone(SamtmError):
    """The service disappeared (crashed, stopped or restarted) while a request was pending.

    The session is lost; the next step must start an episode (`episode_start=True`). The client
    reconnects by itself when the service comes back.
    """


class Timeout(SamtmError):
    """No response within the step timeout (the service is alive but did not answer).

    The step was not counted: calling `step` again with the same arguments resends it, and the
    service answers it once (`StepResult.replayed` when it had answered it already).
    """


class VersionMismatch(SamtmError):
    """The service speaks another protocol version, or its port types differ."""


class InvalidInput(SamtmError):
    """The observation is malformed (checked in Python or by the service)."""


class Rejected(SamtmError):
    """The service refused the client or the request (full, too many sessions, shutting down)."""


class UnknownSession(Rejected):
    """The service does not know the session (never started, released or the service restarted)."""


class MasksRequired(InvalidInput):
    """The checkpoint samples query points in masks and the external views carried none."""


class InternalError(SamtmError):
    """The service's model failed on this step; the session is kept.

    When the message says "send it again" the step was not recorded: calling `step` again with
    the same arguments resends it.
    """


class OutOfOrder(InvalidInput):
    """The step index is not the one the service expects, or a resent step's answer is gone:
    start a new episode (`episode_start=True`)."""


class StepRunning(SamtmError):
    """A resent step (after `Timeout`) is still queued or running in the service: call `step`
    again with the same arguments later to get its answer."""


class ProtocolError(SamtmError):
    """The response is malformed (offsets outside the slice, unknown status)."""
