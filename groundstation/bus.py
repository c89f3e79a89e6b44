"""Zenoh sessions and small typed pub/sub, query and liveliness helpers.

How processes find each other (multicast scouting is OFF everywhere)
--------------------------------------------------------------------
**Peers (one machine, no authentication).** One process is the *hub*: it opens
``BusConfig.hub()`` and listens on a fixed loopback port (``tcp/127.0.0.1:7447`` by default,
:data:`DEFAULT_HUB_PORT`). Every other process opens the default ``BusConfig()``: a peer that
listens on ``tcp/127.0.0.1:0`` (a free port the OS picks) and *connects* to the hub. Gossip
scouting (on by default, unicast over the hub link) tells each peer the others' locators, so the
peers then open direct links to each other: a full mesh on loopback, which is what Zenoh's default
peer-to-peer routing needs. Consequences, all tested in ``tests/test_bus.py``:

- start order does not matter: a peer retries the hub (every ``connect_retry_s`` at first, backing
  off to 1 s) until it is up;
- once the mesh is built, the hub may exit: the other peers keep talking directly;
- any process can be the hub, and ``groundstation router`` listening on the hub port works as
  well (peers then also route through it);
- two hubs on one port: the second ``open_session`` raises :class:`BusError`;
- ``open_session`` in peer mode may block up to Zenoh's ``scouting/delay`` (0.5 s) while it
  discovers; set ``overrides={"scouting/delay": 50}`` (ms) where start-up time matters.

**The launcher's bus (``groundstation demo | dryrun | run``).** Authenticated: the launcher's hub
is a router with usrpwd and the ACL of :mod:`groundstation.acl`, and every process it starts is
its client (``--bus-mode client``) with its role's identity in ``GS_BUS_USER`` /
``GS_BUS_PASSWORD``. Peers would link to each other directly, so each would have to accept the
others' credentials; clients talk only through the one router that holds them.

**Multi-machine (client mode).** Run ``groundstation router`` (a Zenoh session in router mode, see
:mod:`groundstation.router`) and open every process with
``BusConfig(mode="client", connect=["tcp/<router-host>:7447"], listen=[])``; a client talks only
through its router. Optional ``user``/``password`` use Zenoh's usrpwd authentication against a
router that has a credentials dictionary.

Threads
-------
Zenoh calls subscriber and queryable callbacks on its own threads. :func:`subscribe` decodes and
validates there and calls your callback; nothing raised by decode or by your callback escapes into
Zenoh (it is logged, rate-limited, and counted in the subscription's :class:`DecodeStats` under
reason ``callback_error``). Keep callbacks short (hand work to a queue). :func:`serve` answers
queries on a worker thread of its own, so a slow handler (a Tello takeoff) never blocks Zenoh.

Always close sessions (``with open_session(cfg) as s:``): a session with a callback subscriber can
hang interpreter exit otherwise (zenoh starts a non-daemon Python thread for callbacks). As a
safety net, sessions opened by :func:`open_session` that are still open when the main thread
finishes are closed by a hook that runs before the interpreter joins threads.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import json
import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Generic, TypeVar

import zenoh

from groundstation import keys
from groundstation import messages as m
from groundstation.errors import ConfigError, GroundStationError

__all__ = [
    "DEFAULT_HUB_ENDPOINT",
    "DEFAULT_HUB_PORT",
    "LOOPBACK_ANY_PORT",
    "AliveWatch",
    "BusConfig",
    "BusError",
    "Publisher",
    "Requester",
    "Server",
    "Subscription",
    "alive_now",
    "declare_alive",
    "declare_raw_publisher",
    "open_session",
    "serve",
    "subscribe",
    "subscribe_raw",
    "validate_endpoint",
    "wait_for_peers",
    "watch_alive",
]

log = logging.getLogger(__name__)

DEFAULT_HUB_PORT: Final = 7447
"""Loopback TCP port of the embedded hub (and of ``groundstation router``'s default)."""

DEFAULT_HUB_ENDPOINT: Final = f"tcp/127.0.0.1:{DEFAULT_HUB_PORT}"
LOOPBACK_ANY_PORT: Final = "tcp/127.0.0.1:0"

MODES: Final = ("peer", "client")

_M = TypeVar("_M", bound=m.Message)
_Req = TypeVar("_Req", bound=m.Message)
_Rep = TypeVar("_Rep", bound=m.Message)


class BusError(GroundStationError):
    """A Zenoh session could not be opened or used (port taken, router unreachable, auth)."""


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

_PROTOCOLS_WITH_PORT: Final = ("tcp", "udp", "tls", "quic", "ws")
_PROTOCOLS_OTHER: Final = ("unixsock-stream", "unixpipe", "serial", "vsock")
_ENDPOINT_RE: Final = re.compile(r"^([a-z][a-z0-9-]*)/([^#?]+)([#?].*)?\Z")


def validate_endpoint(endpoint: object, field_name: str) -> str:
    """Check a Zenoh endpoint such as ``tcp/127.0.0.1:7447``; raise ConfigError(field_name)."""
    if not isinstance(endpoint, str):
        raise ConfigError(field_name, f"endpoint must be a string, got {type(endpoint).__name__}")
    mt = _ENDPOINT_RE.match(endpoint)
    if mt is None:
        raise ConfigError(field_name, f"{endpoint!r} is not <protocol>/<address>")
    proto, address = mt.group(1), mt.group(2)
    if proto in _PROTOCOLS_WITH_PORT:
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(field_name, f"{endpoint!r}: expected {proto}/<host>:<port 0-65535>")
    elif proto not in _PROTOCOLS_OTHER:
        raise ConfigError(field_name, f"{endpoint!r}: unknown protocol {proto!r}")
    return endpoint


def _endpoint_list(value: object, field_name: str) -> list[str]:
    if isinstance(value, str) or not isinstance(value, Iterable):
        raise ConfigError(field_name, "must be a list of endpoints")
    return [validate_endpoint(e, f"{field_name}[{i}]") for i, e in enumerate(value)]


@dataclass
class BusConfig:
    """How a process joins the bus. Validated on construction (ConfigError names the field).

    Defaults are the embedded peer: listen on a free loopback port, connect to the hub at
    :data:`DEFAULT_HUB_ENDPOINT`, multicast scouting off, gossip on.
    """

    mode: str = "peer"
    """``peer`` (embedded default) or ``client`` (multi-machine, through a router)."""
    connect: list[str] = field(default_factory=lambda: [DEFAULT_HUB_ENDPOINT])
    """Endpoints to connect to: the hub (peer) or router(s) (client)."""
    listen: list[str] = field(default_factory=lambda: [LOOPBACK_ANY_PORT])
    """Endpoints to listen on (peers only; clients must leave this empty)."""
    multicast_scouting: bool = False
    """UDP multicast discovery; off by default (noisy, often blocked, leaks to the LAN)."""
    gossip: bool = True
    """Unicast gossip discovery through existing links (how peers find each other)."""
    user: str | None = None
    """Zenoh usrpwd user name (with `password`)."""
    password: str | None = None
    """Zenoh usrpwd password (with `user`)."""
    connect_retry_s: float = 0.2
    """First retry period when a connect endpoint is not up yet, s (backs off to 1 s)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Raw Zenoh config paths (``"transport/unicast/lowlatency"``) → JSON values, applied last."""

    prefix: str = field(default="bus", repr=False, compare=False)
    """Prefix of field names in ConfigError messages."""

    def __post_init__(self) -> None:
        self.validate()

    def _f(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def validate(self) -> None:
        """Raise ConfigError naming the first bad field."""
        if self.mode not in MODES:
            raise ConfigError(self._f("mode"), f"{self.mode!r} is not one of {MODES}")
        self.connect = _endpoint_list(self.connect, self._f("connect"))
        self.listen = _endpoint_list(self.listen, self._f("listen"))
        for name in ("multicast_scouting", "gossip"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(self._f(name), "must be true or false")
        if self.mode == "client":
            if self.listen:
                raise ConfigError(self._f("listen"), "a client does not listen; leave it empty")
            if not self.connect and not self.multicast_scouting:
                raise ConfigError(
                    self._f("connect"), "a client needs a router endpoint (multicast is off)"
                )
        if self.mode == "peer" and not self.connect and not self.listen:
            raise ConfigError(self._f("listen"), "a peer with no listen and no connect is alone")
        for name in ("user", "password"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise ConfigError(self._f(name), "must be a non-empty string")
            if isinstance(value, str) and any(c in value for c in ":\r\n"):
                raise ConfigError(self._f(name), "must not contain ':' or newlines")
        if (self.user is None) != (self.password is None):
            missing = "password" if self.password is None else "user"
            raise ConfigError(self._f(missing), "user and password go together")
        retry = self.connect_retry_s
        if isinstance(retry, bool) or not isinstance(retry, int | float) or not 0 < retry <= 60:
            raise ConfigError(self._f("connect_retry_s"), "must be a number in (0, 60] seconds")
        if not isinstance(self.overrides, Mapping) or not all(
            isinstance(k, str) and k for k in self.overrides
        ):
            raise ConfigError(self._f("overrides"), "must map zenoh config paths to values")
        for k, v in self.overrides.items():
            try:
                json.dumps(v)
            except (TypeError, ValueError):
                raise ConfigError(self._f(f"overrides.{k}"), "value is not JSON") from None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, prefix: str = "bus") -> BusConfig:
        """Build from a mapping (e.g. a TOML ``[bus]`` table). Unknown keys are errors."""
        if not isinstance(data, Mapping):
            raise ConfigError(prefix or "bus", "must be a table")
        names = {f.name for f in dataclasses.fields(cls)} - {"prefix"}
        for key in data:
            if key not in names:
                where = f"{prefix}.{key}" if prefix else str(key)
                raise ConfigError(where, f"unknown bus setting (known: {', '.join(sorted(names))})")
        kwargs = dict(data)
        for key in ("connect", "listen"):
            if key in kwargs:
                kwargs[key] = _endpoint_list(kwargs[key], f"{prefix}.{key}" if prefix else key)
        if "overrides" in kwargs and isinstance(kwargs["overrides"], Mapping):
            kwargs["overrides"] = dict(kwargs["overrides"])
        return cls(**kwargs, prefix=prefix)

    @classmethod
    def hub(cls, port: int = DEFAULT_HUB_PORT, **kwargs: Any) -> BusConfig:
        """The embedded hub peer: listens on ``tcp/127.0.0.1:<port>``, connects to nothing."""
        return cls(mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[], **kwargs)

    @classmethod
    def peer(cls, hub_port: int = DEFAULT_HUB_PORT, **kwargs: Any) -> BusConfig:
        """An embedded peer of the hub at ``tcp/127.0.0.1:<hub_port>`` (the default config)."""
        return cls(
            mode="peer", listen=[LOOPBACK_ANY_PORT], connect=[f"tcp/127.0.0.1:{hub_port}"], **kwargs
        )

    @classmethod
    def client(cls, routers: list[str], **kwargs: Any) -> BusConfig:
        """A client of the given router endpoint(s)."""
        return cls(mode="client", listen=[], connect=list(routers), **kwargs)

    def to_zenoh(self) -> zenoh.Config:
        """The equivalent ``zenoh.Config``."""
        self.validate()
        cfg = zenoh.Config()
        ins = cfg.insert_json5
        ins("mode", json.dumps(self.mode))
        ins("connect/endpoints", json.dumps(self.connect))
        ins("listen/endpoints", json.dumps(self.listen))
        ins("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        ins("scouting/gossip/enabled", json.dumps(self.gossip))
        retry_ms = max(1, int(self.connect_retry_s * 1000))
        ins(
            "connect/retry",
            json.dumps(
                {
                    "period_init_ms": retry_ms,
                    "period_max_ms": max(retry_ms, 1000),
                    "period_increase_factor": 2,
                }
            ),
        )
        # A congested link waits this long before dropping a sample (Zenoh's default, 1 ms,
        # loses samples whenever the receiver is descheduled on a loaded machine).
        ins(
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            json.dumps(WAIT_BEFORE_DROP_US),
        )
        if self.user is not None and self.password is not None:
            ins("transport/auth/usrpwd/user", json.dumps(self.user))
            ins("transport/auth/usrpwd/password", json.dumps(self.password))
        for key, value in self.overrides.items():
            try:
                ins(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise ConfigError(self._f(f"overrides.{key}"), str(exc)) from None
        return cfg

    def describe(self) -> str:
        """One line for logs (no password)."""
        auth = f" user={self.user}" if self.user else ""
        return f"{self.mode} listen={self.listen} connect={self.connect}{auth}"


WAIT_BEFORE_DROP_US = 20_000  # see BusConfig.to_zenoh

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


# ---------------------------------------------------------------------------------------------
# Rate-limited logging for the helpers
# ---------------------------------------------------------------------------------------------


class _RateLimitedLog:
    def __init__(self, interval_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: Any, exc_info: bool = False) -> None:
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                return
            self._last[key] = now
        log.warning(msg, *args, exc_info=exc_info)


# ---------------------------------------------------------------------------------------------
# Publish / subscribe
# ---------------------------------------------------------------------------------------------


class Publisher(Generic[_M]):
    """Publishes messages of one type on one key, stamping the header.

    Each :meth:`put` sets ``v``, ``stamp`` (``clock()``, default ``time.time()``, s), ``seq``
    (0, 1, 2, … per publisher; only sent messages consume a number) and ``src``, then encodes.

    Args:
        session: an open session.
        key: the key expression (from :mod:`groundstation.keys`).
        msg_type: the message class this publisher sends (checked on put).
        src: publisher name (an id), e.g. the process name.
        clock: wall clock in seconds since the epoch.
        express: send without batching (lower latency, e.g. setpoints).
        priority / congestion_control: Zenoh QoS (defaults: DATA, DROP).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msg_type: type[_M],
        *,
        src: str,
        clock: Callable[[], float] = time.time,
        express: bool | None = None,
        priority: zenoh.Priority | None = None,
        congestion_control: zenoh.CongestionControl | None = None,
        log_interval_s: float = 10.0,
    ) -> None:
        if not m.is_valid_id(src):
            raise ConfigError("src", f"{src!r} is not a valid publisher name")
        self.key = key
        self.msg_type = msg_type
        self.src = src
        self._clock = clock
        self._seq = 0
        self._lock = threading.Lock()
        self._rl = _RateLimitedLog(log_interval_s)
        self.sent = 0
        """Messages handed to Zenoh."""
        self.failed = 0
        """Messages refused (invalid) or not sent (session closed)."""
        self._pub = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            express=express,
            priority=priority,
            congestion_control=congestion_control,
        )

    @property
    def next_seq(self) -> int:
        """Sequence number of the next message."""
        return self._seq

    def put(self, msg: _M) -> bool:
        """Stamp, encode and publish `msg`. Returns False (logged, counted) if it was not sent."""
        if not isinstance(msg, self.msg_type):
            self.failed += 1
            self._rl.warning(
                "type",
                "%s: refusing %s on a %s publisher",
                self.key,
                type(msg).__name__,
                self.msg_type.__name__,
            )
            return False
        with self._lock:
            try:
                data = m.encode(m.stamped(msg, src=self.src, seq=self._seq, stamp=self._clock()))
            except m.InvalidMessage as exc:
                self.failed += 1
                self._rl.warning(
                    exc.reason, "%s: not publishing invalid message: %s", self.key, exc
                )
                return False
            try:
                self._pub.put(data)
            except zenoh.ZError as exc:
                self.failed += 1
                self._rl.warning("zenoh", "%s: put failed: %s", self.key, exc)
                return False
            self._seq += 1
            self.sent += 1
            return True

    def has_subscribers(self) -> bool:
        """True if Zenoh knows of a matching subscriber right now."""
        status: Any = self._pub.matching_status
        return bool(getattr(status, "matching", status))

    def wait_for_subscribers(self, timeout_s: float = 5.0) -> bool:
        """Wait until a matching subscriber exists (event-driven). False on timeout."""
        matched = threading.Event()

        def on_status(st: Any) -> None:
            if getattr(st, "matching", False):
                matched.set()

        listener = self._pub.declare_matching_listener(on_status)
        try:
            if self.has_subscribers():
                return True
            return matched.wait(timeout_s)
        finally:
            with contextlib.suppress(Exception):
                listener.undeclare()

    def close(self) -> None:
        """Undeclare the publisher."""
        with contextlib.suppress(Exception):
            self._pub.undeclare()

    def __enter__(self) -> Publisher[_M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscription(Generic[_M]):
    """A subscriber that hands validated messages to a callback. Create with :func:`subscribe`.

    Attributes:
        stats: decode/callback counters of this subscription.
        seq_gaps: messages missing according to each src's seq (sum over sources).
        seq_regressions: times a src's seq went backwards (restart, reordering, duplicate).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msg_type: type[_M],
        callback: Callable[..., object],
        stats: m.DecodeStats | None,
        *,
        with_key: bool,
    ) -> None:
        self.key = key
        self.msg_type = msg_type
        self.stats = stats if stats is not None else m.DecodeStats(key)
        self.seq_gaps = 0
        self.seq_regressions = 0
        self._last_seq: dict[str, int] = {}
        self._seq_lock = threading.Lock()
        self._callback = callback
        self._with_key = with_key
        self._type_name = msg_type.__name__
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: nothing may escape.
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            msg = m.decode(sample.payload, self.msg_type, self.stats)
            if msg is None:
                return
            with self._seq_lock:
                last = self._last_seq.get(msg.src)
                if last is not None:
                    if msg.seq > last + 1:
                        self.seq_gaps += msg.seq - last - 1
                    elif msg.seq <= last:
                        self.seq_regressions += 1
                self._last_seq[msg.src] = msg.seq
            if self._with_key:
                self._callback(msg, str(sample.key_expr))
            else:
                self._callback(msg)
        except Exception as exc:
            self.stats.reject(self._type_name, m.REJECT_CALLBACK, repr(exc)[:200])
            log.debug("%s: callback failed", self.key, exc_info=True)

    def close(self) -> None:
        """Undeclare the subscriber."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> Subscription[_M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe(
    session: zenoh.Session,
    key: str,
    msg_type: type[_M],
    callback: Callable[..., object],
    stats: m.DecodeStats | None = None,
    *,
    with_key: bool = False,
) -> Subscription[_M]:
    """Subscribe to `key` (may be a wildcard); call ``callback(msg)`` for each valid message.

    With ``with_key=True`` the callback is ``callback(msg, key_str)``. Bad payloads and callback
    exceptions are counted in `stats` (a new :class:`DecodeStats` if None) and logged, never
    raised into Zenoh's thread.
    """
    return Subscription(session, key, msg_type, callback, stats, with_key=with_key)


class RawSubscription:
    """A subscriber that hands ``(key, payload bytes)`` of every put to a callback, undecoded
    (recorders). Create with :func:`subscribe_raw`. Nothing raised escapes into Zenoh."""

    def __init__(
        self, session: zenoh.Session, key: str, callback: Callable[[str, bytes], object]
    ) -> None:
        self.key = key
        self.callback_errors = 0
        self._callback = callback
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind == zenoh.SampleKind.PUT:
                self._callback(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:
            self.callback_errors += 1
            log.debug("%s: raw callback failed", self.key, exc_info=True)

    def close(self) -> None:
        """Undeclare the subscriber."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> RawSubscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe_raw(
    session: zenoh.Session, key: str, callback: Callable[[str, bytes], object]
) -> RawSubscription:
    """Subscribe to `key` (may be a wildcard); ``callback(key_str, payload)`` for every put."""
    return RawSubscription(session, key, callback)


def declare_raw_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher of payloads exactly as given, not stamped (a replay's recorded samples)."""
    return session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)


# ---------------------------------------------------------------------------------------------
# Query / reply (commands with an acknowledgement)
# ---------------------------------------------------------------------------------------------


def wait_for_queryable(session: zenoh.Session, key: str, timeout_s: float = 5.0) -> bool:
    """Wait until this session knows a queryable matching `key` (event-driven, a matching
    listener on a querier). False on timeout."""
    matched = threading.Event()

    def on_status(st: Any) -> None:
        if getattr(st, "matching", False):
            matched.set()

    querier = session.declare_querier(key)
    try:
        listener = querier.declare_matching_listener(on_status)
        try:
            status: Any = querier.matching_status
            if bool(getattr(status, "matching", status)):
                return True
            return matched.wait(timeout_s)
        finally:
            with contextlib.suppress(Exception):
                listener.undeclare()
    finally:
        with contextlib.suppress(Exception):
            querier.undeclare()


class Requester(Generic[_Req, _Rep]):
    """Sends request messages as Zenoh queries and returns the (validated) reply.

    Stamps requests like :class:`Publisher` (``src``, per-requester ``seq``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        request_type: type[_Req],
        reply_type: type[_Rep],
        *,
        src: str,
        timeout_s: float = 5.0,
        stats: m.DecodeStats | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not m.is_valid_id(src):
            raise ConfigError("src", f"{src!r} is not a valid requester name")
        self.key = key
        self.request_type = request_type
        self.reply_type = reply_type
        self.src = src
        self.timeout_s = timeout_s
        self.stats = stats if stats is not None else m.DecodeStats(key)
        self._session = session
        self._clock = clock
        self._seq = 0
        self._lock = threading.Lock()
        audit_key = keys.audit(key)
        self._audit = (
            Publisher(session, audit_key, m.CommandAudit, src=src, clock=clock)
            if audit_key is not None
            else None
        )

    def _publish_audit(self, msg: _Req, event: str, **fields: Any) -> None:
        """Copy the request or its outcome to the audit key (recorders see puts, not queries)."""
        if self._audit is None:
            return
        rid = getattr(msg, "request_id", None)
        if event == "request" and isinstance(msg, m.DroneCommand | m.OperatorCommand):
            fields["request"] = msg
        if not isinstance(fields.get("reply"), m.CommandAck | m.OperatorAck):
            fields.pop("reply", None)
        self._audit.put(
            m.CommandAudit(
                key=self.key[:256],
                event=event,
                request_id=rid if m.is_valid_id(rid) else None,
                **fields,
            )
        )

    def request_result(
        self, msg: _Req, *, timeout_s: float | None = None
    ) -> tuple[_Rep | None, str]:
        """Send `msg`; return (reply, "") or (None, why): timeout, no responder, error, invalid."""
        if not isinstance(msg, self.request_type):
            return None, f"not a {self.request_type.__name__}"
        with self._lock:
            seq = self._seq
            self._seq += 1
        try:
            sent = m.stamped(msg, src=self.src, seq=seq, stamp=self._clock())
            data = m.encode(sent)
        except m.InvalidMessage as exc:
            return None, f"invalid request: {exc}"
        timeout = self.timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        self._publish_audit(sent, "request")
        rep, why = self._query(data, timeout)
        elapsed_ms = (time.monotonic() - t0) * 1e3
        if rep is not None:
            self._publish_audit(sent, "reply", reply=rep, elapsed_ms=elapsed_ms)
        else:
            self._publish_audit(sent, "failed", error=why[: m.MAX_TEXT], elapsed_ms=elapsed_ms)
        return rep, why

    def _query(self, data: bytes, timeout: float) -> tuple[_Rep | None, str]:
        errors: list[str] = []
        try:
            replies = self._session.get(
                self.key,
                payload=data,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                timeout=timeout,
            )
            for reply in replies:
                ok = reply.ok
                if ok is not None:
                    rep = m.decode(ok.payload, self.reply_type, self.stats)
                    if rep is not None:
                        return rep, ""
                    errors.append("invalid reply")
                else:
                    err = reply.err
                    text = err.payload.to_string() if err is not None else "?"
                    errors.append(f"error reply: {text[:200]}")
        except zenoh.ZError as exc:
            return None, f"query failed: {exc}"
        except Exception as exc:  # e.g. undecodable error text
            return None, f"query failed: {exc!r}"
        if errors:
            return None, "; ".join(errors)
        return None, "no reply (timeout or no responder)"

    def close(self) -> None:
        """Undeclare the audit publisher."""
        if self._audit is not None:
            self._audit.close()

    def wait_for_server(self, timeout_s: float = 5.0) -> bool:
        """Wait until a queryable matching the key is known (event-driven). False on timeout."""
        return wait_for_queryable(self._session, self.key, timeout_s)

    def request(self, msg: _Req, *, timeout_s: float | None = None) -> _Rep | None:
        """Send `msg`; return the first valid reply or None (timeout, no responder, error)."""
        rep, why = self.request_result(msg, timeout_s=timeout_s)
        if rep is None:
            log.info("%s: request %s failed: %s", self.key, type(msg).__name__, why)
        return rep


_STOP: Final = object()


class Server(Generic[_Req, _Rep]):
    """Answers queries on a key with ``handler(request) -> reply``. Create with :func:`serve`.

    Queries are queued by Zenoh's thread and handled by `workers` worker threads (one by
    default: in arrival order; more where a slow request must not hold up an urgent one, e.g. a
    drone's takeoff and its emergency stop). A payload
    that fails validation gets an error reply (and is counted in `stats`); a handler exception
    gets an error reply ``handler error: …`` (counted as ``callback_error``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        request_type: type[_Req],
        handler: Callable[[_Req], _Rep],
        *,
        src: str,
        stats: m.DecodeStats | None = None,
        clock: Callable[[], float] = time.time,
        max_pending: int = 64,
        workers: int = 1,
    ) -> None:
        if not m.is_valid_id(src):
            raise ConfigError("src", f"{src!r} is not a valid server name")
        if workers < 1:
            raise ConfigError("workers", f"must be >= 1, got {workers}")
        self.key = key
        self.request_type = request_type
        self.src = src
        self.stats = stats if stats is not None else m.DecodeStats(key)
        self.handled = 0
        self._handler = handler
        self._clock = clock
        self._seq = 0
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_pending)
        self._closed = threading.Event()
        self._rl = _RateLimitedLog(10.0)
        self._seq_lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._work, name=f"serve:{key}:{k}", daemon=True)
            for k in range(workers)
        ]
        for thread in self._threads:
            thread.start()
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        # Zenoh thread: only enqueue.
        try:
            if self._closed.is_set():
                self._reply_err(query, "server closing")
                return
            self._queue.put_nowait(query)
        except queue.Full:
            self._reply_err(query, "server busy")
        except Exception:
            log.exception("%s: cannot queue query", self.key)

    @staticmethod
    def _reply_err(query: zenoh.Query, text: str) -> None:
        try:
            query.reply_err(text)
        except Exception:
            log.debug("reply_err failed", exc_info=True)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _reply_key(self, query: zenoh.Query) -> str:
        qkey = str(query.key_expr)
        return qkey if "*" not in qkey else self.key

    def _work(self) -> None:
        while True:
            query = self._queue.get()
            if query is _STOP:
                return
            self._handle(query)

    def _handle(self, query: zenoh.Query) -> None:
        type_name = self.request_type.__name__
        try:
            req = m.decode(query.payload, self.request_type, self.stats)
            if req is None:
                self._reply_err(query, f"invalid {type_name}")
                return
            try:
                rep = self._handler(req)
            except Exception as exc:
                self.stats.reject(type_name, m.REJECT_CALLBACK, repr(exc)[:200])
                self._rl.warning("handler", "%s: handler failed", self.key, exc_info=True)
                self._reply_err(query, f"handler error: {exc!r}"[:200])
                return
            try:
                with self._seq_lock:  # a number is used only by a reply that encodes
                    data = m.encode(
                        m.stamped(rep, src=self.src, seq=self._seq, stamp=self._clock())
                    )
                    self._seq += 1
            except m.InvalidMessage as exc:
                self._rl.warning(
                    "reply", "%s: handler returned an invalid reply: %s", self.key, exc
                )
                self._reply_err(query, f"invalid reply: {exc}"[:200])
                return
            query.reply(self._reply_key(query), data, encoding=zenoh.Encoding.APPLICATION_JSON)
            self.handled += 1
        except Exception:
            self._rl.warning("serve", "%s: answering a query failed", self.key, exc_info=True)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop answering: undeclare, let the worker finish the current query, refuse the rest."""
        if self._closed.is_set():
            return
        self._closed.set()
        with contextlib.suppress(Exception):
            self._queryable.undeclare()
        pending: list[Any] = []
        while True:
            try:
                pending.append(self._queue.get_nowait())
            except queue.Empty:
                break
        for q in pending:
            if q is not _STOP:
                self._reply_err(q, "server closing")
        for _ in self._threads:
            self._queue.put(_STOP)
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> Server[_Req, _Rep]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(
    session: zenoh.Session,
    key: str,
    request_type: type[_Req],
    handler: Callable[[_Req], _Rep],
    *,
    src: str,
    stats: m.DecodeStats | None = None,
    workers: int = 1,
) -> Server[_Req, _Rep]:
    """Declare a queryable on `key` answering ``handler(request)`` (see :class:`Server`)."""
    return Server(session, key, request_type, handler, src=src, stats=stats, workers=workers)


# ---------------------------------------------------------------------------------------------
# Liveliness
# ---------------------------------------------------------------------------------------------


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (e.g. ``keys.alive(fleet, "executive")``).

    It disappears when undeclared, when the session closes, or when the process dies (the link
    drops). **Keep a reference** to the returned token: it is undeclared when garbage-collected.
    Use as a context manager or call ``undeclare()``.
    """
    return session.liveliness().declare_token(key)


class AliveWatch:
    """Reports liveliness tokens joining and leaving. Create with :func:`watch_alive`.

    ``alive`` is the current set of token keys (thread-safe copy via :meth:`current`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        on_change: Callable[[str, bool], object] | None,
        *,
        history: bool,
    ) -> None:
        self.key_expr = key_expr
        self._on_change = on_change
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self.callback_errors = 0
        self._sub = session.liveliness().declare_subscriber(
            key_expr, self._on_sample, history=history
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            joined = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                if joined:
                    self._alive.add(key)
                else:
                    self._alive.discard(key)
            if self._on_change is not None:
                self._on_change(key, joined)
        except Exception:
            self.callback_errors += 1
            log.warning("%s: liveliness callback failed", self.key_expr, exc_info=True)

    def current(self) -> set[str]:
        """Keys of the tokens alive right now (as far as this watch has heard)."""
        with self._lock:
            return set(self._alive)

    def close(self) -> None:
        """Undeclare the liveliness subscriber."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> AliveWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def watch_alive(
    session: zenoh.Session,
    key_expr: str,
    on_change: Callable[[str, bool], object] | None = None,
    *,
    history: bool = True,
) -> AliveWatch:
    """Watch liveliness tokens under `key_expr`; ``on_change(key, alive)`` on join/leave.

    With ``history=True`` tokens already alive are reported as joins on declaration.
    """
    return AliveWatch(session, key_expr, on_change, history=history)


def alive_now(session: zenoh.Session, key_expr: str, timeout_s: float = 2.0) -> set[str]:
    """One-shot query of the liveliness tokens alive under `key_expr`."""
    found: set[str] = set()
    try:
        for reply in session.liveliness().get(key_expr, timeout=timeout_s):
            ok = reply.ok
            if ok is not None:
                found.add(str(ok.key_expr))
    except zenoh.ZError as exc:
        log.warning("liveliness query %s failed: %s", key_expr, exc)
    return found
