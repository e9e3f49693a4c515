"""The client's iceoryx2 side: node, step client, `request-ready` notifier and `response-ready`
listener, opened with exactly the settings of `samtm_shm_schemas::ports` (taken from the layout
description), because an opener's limits must match the service's.
"""

from __future__ import annotations

import ctypes
import os
import time
from typing import Any

import iceoryx2 as iox2

from .errors import Rejected, ServiceNotFound, VersionMismatch
from .schema import RequestHeader, ResponseHeader

# Open errors that mean "not there (yet)": retried until the connect timeout.
_NOT_THERE = ("DoesNotExist", "InsufficientPermissions", "ServiceInCorruptedState", "IsMarkedForDestruction")


def _domain_config(layout: dict[str, Any], domain: str) -> Any:
    prefix = layout["domain"]["iceoryx2_global_prefix"].replace("{domain}", domain)
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    # Only the service cleans up dead processes: it must first let go of a killed client's
    # requests, or iceoryx2 0.10 leaks that client's connection (D3 in docs/reliability.md).
    config.global_cfg.node.cleanup_dead_nodes_on_creation = False
    config.global_cfg.node.cleanup_dead_nodes_on_destruction = False
    config.global_cfg.service.cleanup_dead_nodes_on_open = False
    return config


def _service_name(layout: dict[str, Any], key: str, name: str) -> Any:
    return iox2.ServiceName.new(layout["services"][key]["name"].replace("{name}", name))


class Ports:
    """Every iceoryx2 object one client holds. Single-threaded, like iceoryx2's ipc ports."""

    def __init__(self, layout: dict[str, Any], name: str, domain: str, timeout: float) -> None:
        self.layout = layout
        self.name = name
        self.domain = domain
        node_name = iox2.NodeName.new(f"samtm-py-{os.getpid()}")
        self.config = _domain_config(layout, domain)
        self._serving: set[str] = set()
        self.service_node_name = layout["services"]["service_node_name"].replace("{name}", name)
        # Signal handling off: Ctrl+C must raise KeyboardInterrupt in the simulator script.
        self.node = (
            iox2.NodeBuilder.new()
            .config(self.config)
            .name(node_name)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        deadline = time.monotonic() + timeout
        self.step_service = self._retry(self._open_step, deadline)
        self.request_ready = self._retry(lambda: self._open_event("request_ready"), deadline)
        self.response_ready = self._retry(lambda: self._open_event("response_ready"), deadline)
        self.client = self._create_port(
            "client port",
            lambda: self.step_service.client_builder()
            .initial_max_slice_len(64 * 1024)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create(),
            deadline,
            timeout,
        )
        ready_id = iox2.EventId.new(layout["services"]["request_ready"]["event_id"])
        self.notifier = self._create_port(
            "request-ready notifier",
            lambda: self.request_ready.notifier_builder().default_event_id(ready_id).create(),
            deadline,
            timeout,
        )
        self.listener = self._create_port(
            "response-ready listener",
            lambda: self.response_ready.listener_builder().create(),
            deadline,
            timeout,
        )
        self.listener_id = int(self.listener.id.value)
        # A service that is starting creates the services before its server port: wait for it.
        while not self.server_connected():
            if time.monotonic() > deadline:
                raise ServiceNotFound(
                    f"samtm service {name!r} (domain {domain!r}) exists but no server is attached"
                )
            time.sleep(0.02)

    def _create_port(self, what: str, create: Any, deadline: float, timeout: float) -> Any:
        """Creates one port, trying again while the service has no free slot for it.

        A full service is often a passing state: a killed client's slots stay taken until the
        service cleans up after it (every 250 ms).
        """
        while True:
            try:
                return create()
            except (iox2.ClientCreateError, iox2.NotifierCreateError, iox2.ListenerCreateError) as e:
                if not str(e).startswith("ExceedsMaxSupported"):
                    raise
                if time.monotonic() > deadline:
                    limit = self.layout["services"]["step"]["max_clients"]
                    raise Rejected(
                        f"samtm service {self.name!r} is full: no free {what} "
                        f"(at most {limit} clients) within {timeout:g} s"
                    ) from e
                time.sleep(0.005)

    def _retry(self, open_fn: Any, deadline: float) -> Any:
        while True:
            try:
                return open_fn()
            except (iox2.RequestResponseOpenError, iox2.EventOpenError) as e:
                reason = str(e)
                if not any(r in reason for r in _NOT_THERE):
                    raise VersionMismatch(
                        f"samtm service {self.name!r} exists with other types or limits: {reason} "
                        "(client and service built from different protocol versions?)"
                    ) from e
                if time.monotonic() > deadline:
                    raise ServiceNotFound(
                        f"no samtm service {self.name!r} in domain {self.domain!r} ({reason}); "
                        "is `samtm-service serve` running with the same --name and SAMTM_DOMAIN?"
                    ) from e
                # Not there yet, or a killed service's leftovers: the restarted service
                # removes those at start-up (clients never clean up dead processes).
                time.sleep(0.05)

    def _open_step(self) -> Any:
        s = self.layout["services"]["step"]
        return (
            self.node.service_builder(_service_name(self.layout, "step", self.name))
            .request_response(iox2.Slice[ctypes.c_uint8], iox2.Slice[ctypes.c_uint8])
            .request_header(RequestHeader)
            .response_header(ResponseHeader)
            .max_clients(s["max_clients"])
            .max_servers(s["max_servers"])
            .max_nodes(s["max_nodes"])
            .max_active_requests_per_client(s["max_active_requests_per_client"])
            .max_loaned_requests(s["max_loaned_requests"])
            .max_response_buffer_size(s["max_response_buffer_size"])
            .max_borrowed_responses_per_pending_response(s["max_borrowed_responses_per_pending_response"])
            .open()
        )

    def _open_event(self, key: str) -> Any:
        e = self.layout["services"]["event_settings"]
        return (
            self.node.service_builder(_service_name(self.layout, key, self.name))
            .event()
            .max_nodes(e["max_nodes"])
            .max_listeners(e["max_listeners"])
            .max_notifiers(e["max_notifiers"])
            .event_id_max_value(e["event_id_max_value"])
            .open()
        )

    def service_nodes(self) -> set[str] | None:
        """Ids of the live service processes of this instance (a killed service's server stays
        registered until its successor cleans up, so the server count alone cannot tell).
        None when it cannot be told (a node file unreadable or half-written right now)."""
        if int(self.step_service.dynamic_config.number_of_servers) == 0:
            return set()
        try:
            states = iox2.Node.list(iox2.ServiceType.Ipc, self.config)
        except Exception:  # noqa: BLE001 - cannot tell
            return None
        alive = set()
        for state in states:
            if isinstance(state, iox2.NodeState.Alive):
                details = state[0].details
                if details is None:
                    return None
                if details.name.as_str() == self.service_node_name:
                    alive.add(str(state[0].id))  # repr is the object address
            elif not isinstance(state, iox2.NodeState.Dead):
                return None  # Inaccessible or Undefined (being created): cannot tell
        return alive

    def serving(self) -> set[str]:
        """The live service processes as last looked up (`service_nodes` scans a directory,
        too slow for every request: it runs once, then in each liveness check). Empty when
        unknown."""
        if not self._serving:
            self._serving = self.service_nodes() or set()
        return self._serving

    def refresh_serving(self) -> set[str] | None:
        """Looks the live service processes up again (a liveness check); None: cannot tell."""
        now = self.service_nodes()
        if now is not None:
            self._serving = now
        return now

    def server_connected(self) -> bool:
        """Whether a service process serves this instance (as last looked up)."""
        if int(self.step_service.dynamic_config.number_of_servers) == 0:
            return False
        return bool(self.serving()) or self.service_nodes() is None

    def drain(self) -> None:
        """Forgets stale `response-ready` wake-ups (a previous, timed-out request's)."""
        self.listener.try_wait()

    def close(self) -> None:
        """Releases the ports in reverse order of creation."""
        for attr in ("listener", "notifier", "client"):
            port = getattr(self, attr, None)
            if port is not None:
                port.delete()
                setattr(self, attr, None)
