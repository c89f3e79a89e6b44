"""Opening and closing Zenoh sessions; waiting for peers."""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import threading
from collections.abc import Iterable
from typing import Any, Final

import zenoh

from groundstation.bus.config import (
    DEFAULT_HUB_PORT,
    LOOPBACK_ANY_PORT,
    BusConfig,
    BusError,
    validate_endpoint,
)

log = logging.getLogger("groundstation.bus")

# ---------------------------------------------------------------------------------------------
# Sessions
# ---------------------------------------------------------------------------------------------

_open_sessions: list[zenoh.Session] = []
_open_lock = threading.Lock()
_log_init = False


def _track(session: zenoh.Session) -> None:
    with _open_lock:
        _open_sessions[:] = [s for s in _open_sessions if not _is_closed(s)]
        _open_sessions.append(session)


def _is_closed(session: zenoh.Session) -> bool:
    try:
        return bool(session.is_closed())
    except Exception:
        return True


def _close_leftover_sessions() -> None:
    with _open_lock:
        leftovers = list(_open_sessions)
        _open_sessions.clear()
    for s in leftovers:
        if not _is_closed(s):
            with contextlib.suppress(Exception):
                s.close()


# A callback subscriber makes zenoh start a non-daemon Python thread, and the interpreter joins
# those *before* running atexit hooks, so a plain atexit hook would never run. threading's
# (private, stable since 3.9) pre-join hook runs first; fall back to atexit without it.
_register_pre_join = getattr(threading, "_register_atexit", None)
if callable(_register_pre_join):
    _register_pre_join(_close_leftover_sessions)
else:  # pragma: no cover
    atexit.register(_close_leftover_sessions)


ENV_USER: Final = "GS_BUS_USER"
ENV_PASSWORD: Final = "GS_BUS_PASSWORD"


def process_config(
    mode: str | None,
    connect: Iterable[str],
    *,
    default_mode: str = "peer",
    default_connect: Iterable[str] = (),
    hub_port: int = DEFAULT_HUB_PORT,
) -> BusConfig:
    """The BusConfig of one ground-station process from its CLI flags and its mission.

    Peer (default): connect to the hub on 127.0.0.1:`hub_port` (or the given endpoints).
    Client: connect only to the given router(s). Credentials for a router with usrpwd come from
    the environment (``GS_BUS_USER``, ``GS_BUS_PASSWORD``), never from the command line, where
    any local user could read them.
    """
    mode = mode or default_mode
    endpoints = list(connect) or list(default_connect)
    for i, endpoint in enumerate(endpoints):
        validate_endpoint(endpoint, f"--connect[{i}]")
    user = os.environ.get(ENV_USER) or None
    password = os.environ.get(ENV_PASSWORD) or None
    if mode == "client":
        return BusConfig.client(endpoints, user=user, password=password)
    if not endpoints:
        endpoints = [f"tcp/127.0.0.1:{hub_port}"]
    return BusConfig(mode="peer", connect=endpoints, listen=[LOOPBACK_ANY_PORT])


def open_session(cfg: BusConfig | None = None) -> zenoh.Session:
    """Open a Zenoh session (default: embedded peer). Use it as a context manager.

    Raises:
        BusError: Zenoh refused (listen port taken, router unreachable in client mode, auth).
    """
    global _log_init
    cfg = cfg if cfg is not None else BusConfig()
    if not _log_init:
        _log_init = True
        with contextlib.suppress(Exception):
            zenoh.try_init_log_from_env()  # only if RUST_LOG is set
    zcfg = cfg.to_zenoh()
    try:
        session = zenoh.open(zcfg)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open zenoh session ({cfg.describe()}): {exc}") from None
    _track(session)
    log.debug("zenoh session %s opened: %s", session.zid(), cfg.describe())
    return session


def wait_for_peers(session: zenoh.Session, count: int = 1, timeout_s: float = 5.0) -> bool:
    """Wait until `session` has at least `count` open transports (peers or routers).

    Returns False on timeout. Uses transport events, no polling.
    """
    lock = threading.Lock()
    present: set[str] = set()
    done = threading.Event()

    def on_event(ev: Any) -> None:
        try:
            zid = str(ev.transport.zid)
            with lock:
                if ev.kind == zenoh.SampleKind.PUT:
                    present.add(zid)
                else:
                    present.discard(zid)
                if len(present) >= count:
                    done.set()
        except Exception:  # never into zenoh's thread
            log.exception("transport event handler failed")

    listener = session.info.declare_transport_events_listener(on_event, history=True)
    try:
        return done.wait(timeout_s)
    finally:
        with contextlib.suppress(Exception):
            listener.undeclare()
