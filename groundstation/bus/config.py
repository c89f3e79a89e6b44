"""Bus configuration: endpoints, modes, authentication, and the Zenoh config they make."""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import zenoh

from groundstation.errors import ConfigError, GroundStationError

DEFAULT_HUB_PORT: Final = 7447
"""Loopback TCP port of the embedded hub (and of ``groundstation router``'s default)."""

DEFAULT_HUB_ENDPOINT: Final = f"tcp/127.0.0.1:{DEFAULT_HUB_PORT}"
LOOPBACK_ANY_PORT: Final = "tcp/127.0.0.1:0"

MODES: Final = ("peer", "client")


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
