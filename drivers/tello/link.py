"""Tello fleet link: every drone of a fleet in one process, through djitellopy 2.5.0 (unchanged).

What djitellopy gives and what this module replaces
---------------------------------------------------
djitellopy keeps process-wide module globals: one command socket (`client_socket`, bound to
`('', 8889)`), a `drones` dict keyed by IP, and two receiver threads started by the first
`Tello()`. Its traps, and the guard here:

* Bind address. The wildcard bind collides with fake Tellos on `127.0.0.N:8889`. `open()` binds
  the command socket itself (to `127.0.0.1` when every drone address is loopback, else the
  wildcard; port configurable, the drone replies to whatever port sent) and, before the first
  `Tello` is made, assigns it to `djitellopy.tello.client_socket` with
  `threads_initialized = True`, so djitellopy never binds its own sockets or starts its threads.
  That is the only djitellopy setup (module globals, unavoidable); `close()` undoes it. One link
  per process at a time.
* Receiver threads that die on one malformed packet (`except Exception: break`). They are
  never started; this module runs one receiver thread (a `selectors` loop over the command and
  state sockets) that validates every datagram (`parse_state_fields`), counts and drops bad
  ones, and feeds good state into djitellopy's `drones[ip]['state']` so `Tello.get_*()` works.
* `send_command_with_return` returns an error *string* on timeout, polls every 0.1 s, only takes
  int timeouts (`@enforce_types`) and never clears replies, so a late reply is taken for the
  next command. Requests here use djitellopy's `Tello.send_command_without_return` to send and
  their own wait: event driven, float timeouts, `CommandTimeout` / `CommandRejected`.
  Stale replies: the buffer is cleared before each send; a command that timed out (or a
  fire-and-forget keepalive) leaves an "owed" reply, and the next request on that drone first
  waits (at most `stale_window_s`) for it and discards it; a reply that does not fit the command
  (e.g. `ok` to `battery?`, or `unknown command: <other>`) is discarded too.
* `send_rc_control` silently drops rc within 1 ms of the previous one and rejects numpy ints;
  `send_rc` here casts to int, clamps to -100..100 and turns NaN/inf into a hover.

Units and frames: world frame x east, y north, z up (m, m/s); yaw as the Tello reports it
(deg, clockwise positive, 0 = power-on heading, assumed to be world +y). Angular rates given to
`send_velocity` are world-frame, counter-clockwise positive (deg/s). Timeouts are real time
(`time.monotonic`); the injected `clock` stamps state packets and rc and drives keepalive.
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import math
import re
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import djitellopy.tello as _djt
import numpy as np
from djitellopy import Tello

from groundstation.errors import (
    CommandRejected,
    CommandTimeout,
    ConfigError,
    GroundStationError,
    LinkError,
)

if TYPE_CHECKING:
    from groundstation.scenario import Scenario

log = logging.getLogger(__name__)

MILLI_G_TO_MPS2 = 9.80665e-3
TOF_OUT_OF_RANGE_CM = 6553
# Serialises the process-wide djitellopy setup (its module globals) between links.
_DJITELLOPY_SETUP_LOCK = threading.Lock()

# ---- state packet parsing ----------------------------------------------------------------------
_INT_RANGES: dict[str, tuple[int, int]] = {
    "mid": (-2, 8),
    "x": (-10000, 10000),
    "y": (-10000, 10000),
    "z": (-10000, 10000),
    "pitch": (-180, 180),
    "roll": (-180, 180),
    "yaw": (-360, 360),
    "vgx": (-1000, 1000),
    "vgy": (-1000, 1000),
    "vgz": (-1000, 1000),
    "templ": (-50, 150),
    "temph": (-50, 150),
    "tof": (0, 65535),
    "h": (-10000, 10000),
    "bat": (0, 100),
    "time": (0, 10_000_000),
}
_FLOAT_RANGES: dict[str, tuple[float, float]] = {
    "baro": (-1000.0, 10000.0),
    "agx": (-20000.0, 20000.0),
    "agy": (-20000.0, 20000.0),
    "agz": (-20000.0, 20000.0),
}
_REQUIRED = frozenset(
    "pitch roll yaw vgx vgy vgz templ temph tof h bat baro time agx agy agz".split()
)
_INT_RE = re.compile(r"[+-]?\d+")
_MPRY_RE = re.compile(r"[+-]?\d+,[+-]?\d+,[+-]?\d+")
MAX_STATE_BYTES = 1024


def parse_state_fields(data: bytes) -> dict[str, int | float | str] | None:
    """Validate one state datagram; the fields with djitellopy's types, or None if malformed.

    Malformed: not ASCII, a field without `:`, an unknown or repeated key, a missing SDK key
    (mid/x/y/z/mpry are optional: SDK 1.3 drones omit them), a non-numeric, non-finite or
    out-of-range value.
    """
    if not data or len(data) > MAX_STATE_BYTES:
        return None
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        return None
    fields: dict[str, int | float | str] = {}
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        key, sep, value = part.partition(":")
        if not sep or key in fields:
            return None
        if key in _INT_RANGES:
            if not _INT_RE.fullmatch(value):
                return None
            iv = int(value)
            lo, hi = _INT_RANGES[key]
            if not lo <= iv <= hi:
                return None
            fields[key] = iv
        elif key in _FLOAT_RANGES:
            try:
                fv = float(value)
            except ValueError:
                return None
            lo_f, hi_f = _FLOAT_RANGES[key]
            if not (math.isfinite(fv) and lo_f <= fv <= hi_f):
                return None
            fields[key] = fv
        elif key == "mpry":
            if not _MPRY_RE.fullmatch(value):
                return None
            fields[key] = value
        else:
            return None
    if not _REQUIRED <= fields.keys():
        return None
    return fields


@dataclass(frozen=True, slots=True)
class TelloState:
    """One validated state packet in SI units.

    Velocities are in the drone's power-on frame, NED-like (vgx forward, vgy right, vgz down);
    `velocity_world_mps` maps them to the world frame assuming the drone was powered on facing
    world +y. Accelerations: body (forward, right, down) specific force, m/s^2 (~(0, 0, -9.8)
    at rest).
    """

    received_at: float  # link clock (s)
    pitch_deg: float
    roll_deg: float
    yaw_deg: float  # clockwise positive, 0 = power-on heading
    vgx_mps: float
    vgy_mps: float
    vgz_mps: float
    temp_low_c: float
    temp_high_c: float
    tof_m: float | None  # None: out of range
    height_m: float  # above the takeoff point
    battery_pct: float
    baro_m: float
    motor_time_s: float
    accel_mps2: tuple[float, float, float]
    mission_pad_id: int  # -2: detection off, -1: none seen
    mission_pad_xyz_m: tuple[float, float, float] | None

    @classmethod
    def from_fields(cls, f: Mapping[str, int | float | str], received_at: float) -> TelloState:
        mid = int(f.get("mid", -2))
        pad = (
            (float(f["x"]) / 100.0, float(f["y"]) / 100.0, float(f["z"]) / 100.0)
            if mid >= 0 and {"x", "y", "z"} <= f.keys()
            else None
        )
        tof = int(f["tof"])
        return cls(
            received_at=received_at,
            pitch_deg=float(f["pitch"]),
            roll_deg=float(f["roll"]),
            yaw_deg=float(f["yaw"]),
            vgx_mps=float(f["vgx"]) / 10.0,
            vgy_mps=float(f["vgy"]) / 10.0,
            vgz_mps=float(f["vgz"]) / 10.0,
            temp_low_c=float(f["templ"]),
            temp_high_c=float(f["temph"]),
            tof_m=None if tof >= TOF_OUT_OF_RANGE_CM else tof / 100.0,
            height_m=float(f["h"]) / 100.0,
            battery_pct=float(f["bat"]),
            baro_m=float(f["baro"]),
            motor_time_s=float(f["time"]),
            accel_mps2=(
                float(f["agx"]) * MILLI_G_TO_MPS2,
                float(f["agy"]) * MILLI_G_TO_MPS2,
                float(f["agz"]) * MILLI_G_TO_MPS2,
            ),
            mission_pad_id=mid,
            mission_pad_xyz_m=pad,
        )

    def age_s(self, now: float) -> float:
        """Seconds since this packet arrived (now on the link clock)."""
        return now - self.received_at

    @property
    def velocity_world_mps(self) -> tuple[float, float, float]:
        """(east, north, up) m/s, assuming the power-on heading was world +y."""
        return (self.vgy_mps, self.vgx_mps, -self.vgz_mps)

    @property
    def temp_c(self) -> float:
        return 0.5 * (self.temp_low_c + self.temp_high_c)


def on_the_ground(st: TelloState) -> bool:
    """The drone's own state shows it on the ground: height <= 0.1 m and ToF <= 0.3 m."""
    return st.height_m <= 0.1 and (st.tof_m is None or st.tof_m <= 0.3)


def parse_state_packet(data: bytes, received_at: float) -> TelloState | None:
    """Validate and convert one state datagram; None if malformed."""
    fields = parse_state_fields(data)
    return None if fields is None else TelloState.from_fields(fields, received_at)


# ---- reply matching ----------------------------------------------------------------------------
_QUERY_REPLY = {
    "battery?": re.compile(r"\d+"),
    "speed?": re.compile(r"\d+(\.\d+)?"),
    "time?": re.compile(r"\d+s"),
    "height?": re.compile(r"-?\d+dm"),
    "temp?": re.compile(r"-?\d+~-?\d+C"),
    "attitude?": re.compile(r"pitch:.*"),
    "baro?": re.compile(r"-?\d+(\.\d+)?"),
    "acceleration?": re.compile(r"agx:.*"),
    "tof?": re.compile(r"\d+mm"),
    "wifi?": re.compile(r"\d+"),
    "sdk?": re.compile(r"\d+"),
    "sn?": re.compile(r"(?=.*[A-Za-z])[A-Za-z0-9]+"),
}


def _is_failure(reply: str) -> bool:
    low = reply.lower()
    return low.startswith(("error", "unknown command", "out of range"))


def reply_fits(command: str, reply: str) -> bool:
    """Could `reply` be the drone's answer to `command`? (Used to discard stale replies.)"""
    low = reply.lower()
    if low.startswith("unknown command"):
        echoed = reply.partition(":")[2].strip()
        return echoed in ("", command.strip())
    if _is_failure(reply):
        return True
    verb = command.split()[0]
    if verb.endswith("?"):
        pattern = _QUERY_REPLY.get(verb)
        if pattern is not None:
            return pattern.fullmatch(reply) is not None and low != "ok"
        return low != "ok"
    return low == "ok"


# ---- rc ----------------------------------------------------------------------------------------
def to_stick(value: object) -> int | None:
    """One rc value as a Python int clamped to -100..100; None if NaN/inf.

    Accepts Python and numpy ints and floats (floats are rounded); anything else is a TypeError.
    """
    if isinstance(value, bool | np.bool_):
        raise TypeError("rc value must be a number, got bool")
    if isinstance(value, int | np.integer):
        x = int(value)
    elif isinstance(value, float | np.floating):
        f = float(value)
        if not math.isfinite(f):
            return None
        x = round(f)
    else:
        raise TypeError(f"rc value must be a number, got {type(value).__name__}")
    return max(-100, min(100, x))


def velocity_to_rc(
    vx: float,
    vy: float,
    vz: float,
    yaw_rate_dps: float = 0.0,
    *,
    yaw_deg: float = 0.0,
    stick_per_mps: float = 100.0,
    stick_per_mps_z: float = 100.0,
    stick_per_dps: float = 1.0,
) -> tuple[int, int, int, int] | None:
    """World velocity (m/s, x east, y north, z up) and yaw rate (deg/s, counter-clockwise
    positive) -> rc (a right, b forward, c up, d clockwise), for a drone at Tello yaw `yaw_deg`.

    Saturation keeps the horizontal direction (both horizontal sticks scaled together).
    None if any input is not finite.
    """
    vals = (float(vx), float(vy), float(vz), float(yaw_rate_dps), float(yaw_deg))
    if not all(math.isfinite(v) for v in vals):
        return None
    psi = math.radians(vals[4])
    v_right = vals[0] * math.cos(psi) - vals[1] * math.sin(psi)
    v_fwd = vals[0] * math.sin(psi) + vals[1] * math.cos(psi)
    a = v_right * stick_per_mps
    b = v_fwd * stick_per_mps
    m = max(abs(a), abs(b))
    if m > 100.0:
        a, b = a * 100.0 / m, b * 100.0 / m
    c = max(-100.0, min(100.0, vals[2] * stick_per_mps_z))
    d = max(-100.0, min(100.0, -vals[3] * stick_per_dps))
    return (round(a), round(b), round(c), round(d))


# ---- per-drone bookkeeping ---------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one drone link."""

    state_ok: int
    state_malformed: int
    commands_sent: int  # every datagram sent, rc and keepalives included
    rc_sent: int
    rc_rejected: int  # rc with NaN/inf, replaced by a hover
    replies: int  # replies matched to a request
    replies_received: int  # every reply datagram from this drone
    timeouts: int  # request attempts without a reply
    rejected: int  # requests answered with an error
    stale_replies: int  # late or unmatched replies discarded
    malformed_replies: int  # non-UTF-8 replies
    keepalives_sent: int
    last_rtt_ms: float | None  # last request round trip


@dataclass(frozen=True, slots=True)
class _Owed:
    command: str
    deadline: float  # time.monotonic


@dataclass(frozen=True, slots=True)
class _Target:
    vx: float
    vy: float
    vz: float
    yaw_rate_dps: float
    set_at: float  # link clock


class _Drone:
    def __init__(self, drone_id: str, ip: str) -> None:
        self.id = drone_id
        self.ip = ip
        self.tello: Tello | None = None
        self.request_lock = threading.Lock()  # one request in flight per drone
        self.cond = threading.Condition()  # guards everything below
        self.replies: collections.deque[tuple[float, str]] = collections.deque(maxlen=64)
        self.owed: collections.deque[_Owed] = collections.deque(maxlen=64)
        self.state: TelloState | None = None
        self.flying = False
        self.target: _Target | None = None
        self.last_command_at = -math.inf
        self.interrupts = 0  # emergencies sent past a request in flight
        self.last_rtt_ms: float | None = None
        self.n: collections.Counter[str] = collections.Counter()


class TelloFleetLink:
    """Thread-safe link to a fleet of Tellos: requests, rc, state, keepalive.

    `drones` maps drone id -> IPv4 address. Use as a context manager; `open()` binds the sockets
    and starts the one receiver thread, `close()` stops it (it does not land anything).
    Ports: `command_port` (local; replies come back to it) and `state_port` (where the drones send
    state, 8890 unless changed with the SDK `port` command); 0 picks a free port (tests).
    """

    def __init__(
        self,
        drones: Mapping[str, str],
        *,
        command_timeout_s: float = 1.0,
        motion_timeout_s: float = 20.0,
        retries: int = 2,
        stale_window_s: float = 1.0,
        keepalive_interval_s: float = 5.0,
        target_timeout_s: float = 1.0,
        stick_per_mps: float = 100.0,
        stick_per_mps_z: float = 100.0,
        stick_per_dps: float = 1.0,
        rotate_by_reported_yaw: bool = True,
        clock: Callable[[], float] = time.monotonic,
        command_port: int = 8889,
        state_port: int = 8890,
        drone_port: int = 8889,
        bind_host: str | None = None,
        djitellopy_log_level: int = logging.WARNING,
    ) -> None:
        if not drones:
            raise ConfigError("drones", "at least one drone is needed")
        ips: dict[str, str] = {}
        for drone_id, ip in drones.items():
            try:
                ipaddress.IPv4Address(ip)
            except ValueError as exc:
                raise ConfigError("drones", f"{drone_id}: {ip!r} is not an IPv4 address") from exc
            if ip in ips:
                raise ConfigError("drones", f"{drone_id} and {ips[ip]} share address {ip}")
            ips[ip] = drone_id
        for name, value in (
            ("command_timeout_s", command_timeout_s),
            ("motion_timeout_s", motion_timeout_s),
            ("keepalive_interval_s", keepalive_interval_s),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(name, "must be a positive number")
        if keepalive_interval_s >= 14.0:
            raise ConfigError("keepalive_interval_s", "must stay well below the 15 s auto-land")
        if retries < 0:
            raise ConfigError("retries", "must be >= 0")
        self.command_timeout_s = float(command_timeout_s)
        self.motion_timeout_s = float(motion_timeout_s)
        self.retries = int(retries)
        self.stale_window_s = float(stale_window_s)
        self.keepalive_interval_s = float(keepalive_interval_s)
        self.target_timeout_s = float(target_timeout_s)
        self.stick_per_mps = float(stick_per_mps)
        self.stick_per_mps_z = float(stick_per_mps_z)
        self.stick_per_dps = float(stick_per_dps)
        self.rotate_by_reported_yaw = rotate_by_reported_yaw
        self._clock = clock
        self._command_port = command_port
        self._state_port = state_port
        self._drone_port = drone_port
        self._bind_host = bind_host if bind_host is not None else choose_bind_host(ips)
        self._drones = {drone_id: _Drone(drone_id, ip) for drone_id, ip in drones.items()}
        self._by_ip = {d.ip: d for d in self._drones.values()}
        self._cmd_sock: socket.socket | None = None
        self._state_sock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._rx_thread: threading.Thread | None = None
        self._open = False
        self._closing = False
        self._rx_lock = threading.Lock()
        self.unknown_source_packets = 0
        self.receiver_errors = 0
        logging.getLogger("djitellopy").setLevel(djitellopy_log_level)

    # ---- lifecycle ---------------------------------------------------------------------------
    def open(self) -> TelloFleetLink:
        """Bind the sockets, set djitellopy up, start the receiver thread."""
        if self._open:
            return self
        if self._closing:
            raise LinkError("link was closed; make a new one")
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        st = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self._bind_host, self._command_port))
            st.bind((self._bind_host, self._state_port))
        except OSError as exc:
            cmd.close()
            st.close()
            raise LinkError(
                f"cannot bind {self._bind_host or '0.0.0.0'}:{self._command_port}/"
                f"{self._state_port} (another link or Tello program running?): {exc}"
            ) from exc
        cmd.setblocking(False)
        st.setblocking(False)
        try:
            self._install_djitellopy(cmd)
        except BaseException:
            cmd.close()
            st.close()
            raise
        self._cmd_sock, self._state_sock = cmd, st
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._open = True
        self._rx_thread = threading.Thread(target=self._rx_loop, name="tello-link-rx", daemon=True)
        self._rx_thread.start()
        return self

    def _install_djitellopy(self, cmd_sock: socket.socket) -> None:
        with _DJITELLOPY_SETUP_LOCK:
            if getattr(_djt, "threads_initialized", False):
                raise LinkError(
                    "djitellopy is already set up in this process (another TelloFleetLink or "
                    "a bare Tello()); only one link per process"
                )
            _djt.client_socket = cmd_sock
            _djt.threads_initialized = True  # Tello() must not bind sockets or start threads
            try:
                for d in self._drones.values():
                    tello = Tello(host=d.ip)
                    tello.address = (d.ip, self._drone_port)
                    d.tello = tello
            except BaseException:
                self._uninstall_djitellopy(locked=True)
                raise

    def _uninstall_djitellopy(self, locked: bool = False) -> None:
        if not locked:
            with _DJITELLOPY_SETUP_LOCK:
                self._uninstall_djitellopy(locked=True)
            return
        for d in self._drones.values():
            _djt.drones.pop(d.ip, None)
            d.tello = None
        if hasattr(_djt, "client_socket"):
            del _djt.client_socket
        _djt.threads_initialized = False

    def close(self) -> None:
        """Stop the receiver, close the sockets, undo the djitellopy setup. Does not land."""
        if not self._open:
            self._closing = True
            return
        self._closing = True
        self._wake()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=5.0)
        for d in self._drones.values():
            with d.cond:
                d.cond.notify_all()
        self._uninstall_djitellopy()
        for s in (self._cmd_sock, self._state_sock, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._open = False

    def __enter__(self) -> TelloFleetLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- introspection -----------------------------------------------------------------------
    @property
    def drone_ids(self) -> list[str]:
        return list(self._drones)

    @property
    def command_address(self) -> tuple[str, int]:
        """Local (host, port) of the command socket."""
        return self._sock().getsockname()

    @property
    def state_address(self) -> tuple[str, int]:
        """Local (host, port) where state packets are received ('0.0.0.0' for the wildcard)."""
        if self._state_sock is None:
            raise LinkError("link is not open")
        return self._state_sock.getsockname()

    @property
    def receiver_alive(self) -> bool:
        return self._rx_thread is not None and self._rx_thread.is_alive()

    def state(self, drone_id: str) -> TelloState | None:
        """Latest valid state packet, or None before the first."""
        d = self._drone(drone_id)
        with d.cond:
            return d.state

    def wait_for_state(
        self, drone_id: str, timeout_s: float, newer_than: float | None = None
    ) -> TelloState:
        """Wait (real time) for a state packet received after `newer_than` (link clock)."""
        d = self._drone(drone_id)

        def ready() -> bool:
            return d.state is not None and (newer_than is None or d.state.received_at > newer_than)

        with d.cond:
            if not d.cond.wait_for(lambda: ready() or self._closing, timeout_s) or not ready():
                raise LinkError(f"{drone_id}: no state packet within {timeout_s} s")
            assert d.state is not None
            return d.state

    def stats(self, drone_id: str) -> LinkStats:
        d = self._drone(drone_id)
        with d.cond:
            n = d.n
            return LinkStats(
                state_ok=n["state_ok"],
                state_malformed=n["state_malformed"],
                commands_sent=n["commands_sent"],
                rc_sent=n["rc_sent"],
                rc_rejected=n["rc_rejected"],
                replies=n["replies"],
                replies_received=n["replies_received"],
                timeouts=n["timeouts"],
                rejected=n["rejected"],
                stale_replies=n["stale_replies"],
                malformed_replies=n["malformed_replies"],
                keepalives_sent=n["keepalives_sent"],
                last_rtt_ms=d.last_rtt_ms,
            )

    def wait_for(
        self, drone_id: str, predicate: Callable[[LinkStats], bool], timeout_s: float
    ) -> bool:
        """Wait (real time) until predicate(stats(drone_id)) holds; re-checked on every packet."""
        d = self._drone(drone_id)
        with d.cond:
            return d.cond.wait_for(lambda: predicate(self.stats(drone_id)), timeout_s)

    def is_flying(self, drone_id: str) -> bool:
        """The link's belief: True from the moment takeoff is sent until land ok / emergency."""
        d = self._drone(drone_id)
        with d.cond:
            return d.flying

    def adopt(self, drone_id: str) -> None:
        """Take a drone found airborne (a restarted driver) as flying: kept alive, rc accepted."""
        d = self._drone(drone_id)
        with d.cond:
            d.flying = True

    # ---- requests ----------------------------------------------------------------------------
    def connect(self, drone_id: str) -> None:
        """Enter SDK mode (`command`); returns on `ok`."""
        self._command(self._drone(drone_id), "command", self.command_timeout_s)

    def takeoff(self, drone_id: str) -> None:
        """Automatic takeoff; returns on `ok` (sent when the climb ends), else raises."""
        d = self._drone(drone_id)
        with d.cond:
            was_flying = d.flying
            d.flying = True  # from now on it may be airborne: keep it alive
        try:
            self._command(d, "takeoff", self.motion_timeout_s)
        except CommandRejected:
            with d.cond:
                d.flying = was_flying
            raise

    def land(self, drone_id: str) -> None:
        """Automatic landing; returns on `ok` (sent on touchdown), else raises.

        On a lossy link the `ok` can be lost after touchdown (and a repeated `land` is refused):
        a drone whose own state then shows it on the ground (height <= 0.1 m, ToF <= 0.3 m) has
        landed too.
        """
        d = self._drone(drone_id)
        try:
            self._command(d, "land", self.motion_timeout_s)
        except LinkError:
            if not self._wait_grounded(d, self.motion_timeout_s):
                raise
            log.warning("%s: land not acknowledged, but its state shows it on the ground", d.id)
        with d.cond:
            d.flying = False
            d.target = None

    def _wait_grounded(self, d: _Drone, timeout_s: float) -> bool:
        def grounded() -> bool:
            st = d.state
            return st is not None and self._clock() - st.received_at < 0.5 and on_the_ground(st)

        with d.cond:
            return d.cond.wait_for(grounded, timeout_s)

    def emergency(self, drone_id: str) -> None:
        """Stop the motors. Sent at once even if another request is waiting; then waits for ok."""
        d = self._drone(drone_id)
        with d.cond:
            d.flying = False
            d.target = None
        if d.request_lock.locked():
            log.warning("%s: emergency while a request is in flight: sent immediately", d.id)
            with d.cond:
                d.interrupts += 1  # the waiting request gives up (LinkError)
                d.cond.notify_all()
            self._send(d, "emergency")
        self._command(d, "emergency", self.command_timeout_s)

    def query(self, drone_id: str, question: str) -> str:
        """A read command such as `battery?`; returns the reply text (stripped)."""
        if not question.endswith("?") or len(question.split()) != 1:
            raise ValueError(f"not a read command: {question!r}")
        d = self._drone(drone_id)
        reply = self._request(d, question, self.command_timeout_s)
        if _is_failure(reply):
            with d.cond:
                d.n["rejected"] += 1
            raise CommandRejected(f"{d.id}: {question!r} answered {reply!r}")
        return reply

    def start_video(self, drone_id: str, video_port: int) -> None:
        """Stream video to this host's `video_port`: SDK 3.0 `port <state port> <video port>`
        (what djitellopy's `set_network_ports` sends; its `change_vs_udp` hardcodes state port
        8890), then `streamon`. A drone without SDK 3.0 refuses `port`: CommandRejected, and no
        `streamon` (it would stream to 11111, where every such drone's stream would mix)."""
        d = self._drone(drone_id)
        state_port = self.state_address[1]
        self._command(d, f"port {state_port} {int(video_port)}", self.command_timeout_s)
        self._command(d, "streamon", self.command_timeout_s)

    def stop_video(self, drone_id: str) -> None:
        """`streamoff`."""
        self._command(self._drone(drone_id), "streamoff", self.command_timeout_s)

    def connect_all(self, ids: Iterable[str] | None = None) -> dict[str, LinkError | None]:
        """connect() on several drones in parallel; id -> None or the LinkError raised."""
        return self._for_all(self.connect, ids)

    def takeoff_all(self, ids: Iterable[str] | None = None) -> dict[str, LinkError | None]:
        return self._for_all(self.takeoff, ids)

    def land_all(self, ids: Iterable[str] | None = None) -> dict[str, LinkError | None]:
        return self._for_all(self.land, ids)

    def emergency_all(self, ids: Iterable[str] | None = None) -> dict[str, LinkError | None]:
        return self._for_all(self.emergency, ids)

    # ---- rc ----------------------------------------------------------------------------------
    def send_rc(self, drone_id: str, a: object, b: object, c: object, d: object) -> float:
        """Fire-and-forget `rc a b c d` (right, forward, up, yaw clockwise; -100..100).

        Values are cast to int and clamped; if any is NaN/inf a hover (`rc 0 0 0 0`) is sent and
        counted in `rc_rejected`. Returns the link-clock time the datagram left.
        """
        drone = self._drone(drone_id)
        vals = [to_stick(v) for v in (a, b, c, d)]
        if any(v is None for v in vals):
            with drone.cond:
                drone.n["rc_rejected"] += 1
                first = drone.n["rc_rejected"] == 1
            (log.warning if first else log.debug)(
                "%s: non-finite rc %r replaced by a hover", drone_id, (a, b, c, d)
            )
            vals = [0, 0, 0, 0]
        t = self._send(drone, "rc {} {} {} {}".format(*vals))
        with drone.cond:
            drone.n["rc_sent"] += 1
        return t

    def send_velocity(
        self, drone_id: str, vx: float, vy: float, vz: float, yaw_rate_dps: float = 0.0
    ) -> float:
        """World velocity (m/s) and yaw rate (deg/s, counter-clockwise) as rc; see velocity_to_rc.

        The world->body rotation uses the drone's reported yaw (if `rotate_by_reported_yaw` and
        a state packet exists), else yaw 0. Returns the time the datagram left.
        """
        d = self._drone(drone_id)
        yaw = 0.0
        if self.rotate_by_reported_yaw:
            with d.cond:
                if d.state is not None:
                    yaw = d.state.yaw_deg
        rc = velocity_to_rc(
            vx,
            vy,
            vz,
            yaw_rate_dps,
            yaw_deg=yaw,
            stick_per_mps=self.stick_per_mps,
            stick_per_mps_z=self.stick_per_mps_z,
            stick_per_dps=self.stick_per_dps,
        )
        if rc is None:
            return self.send_rc(drone_id, math.nan, 0, 0, 0)
        return self.send_rc(drone_id, *rc)

    def set_velocity_target(
        self, drone_id: str, vx: float, vy: float, vz: float, yaw_rate_dps: float = 0.0
    ) -> None:
        """Latest velocity setpoint (world, m/s, deg/s) that rc_tick()/run_rc_loop() send."""
        d = self._drone(drone_id)
        with d.cond:
            d.target = _Target(float(vx), float(vy), float(vz), float(yaw_rate_dps), self._clock())

    def clear_velocity_target(self, drone_id: str) -> None:
        d = self._drone(drone_id)
        with d.cond:
            d.target = None

    def rc_tick(self, now: float | None = None) -> int:
        """Send each flying drone's velocity target once (a hover if it is older than
        `target_timeout_s`). Returns how many rc were sent."""
        now = self._clock() if now is None else now
        sent = 0
        for d in self._drones.values():
            with d.cond:
                flying, target = d.flying, d.target
            if not flying or target is None:
                continue
            try:
                if now - target.set_at > self.target_timeout_s:
                    self.send_rc(d.id, 0, 0, 0, 0)
                else:
                    self.send_velocity(d.id, target.vx, target.vy, target.vz, target.yaw_rate_dps)
                sent += 1
            except LinkError as exc:
                log.warning("%s: rc not sent: %s", d.id, exc)
        return sent

    def keepalive(self, now: float | None = None) -> list[str]:
        """Keep flying drones from auto-landing (15 s without a command).

        For each drone the link believes flying whose last datagram (rc included) is older than
        `keepalive_interval_s` on the link clock, send a fire-and-forget `battery?` (its reply
        is discarded by the next request). Call from the owner's loop. Returns the ids served.
        """
        now = self._clock() if now is None else now
        served: list[str] = []
        for d in self._drones.values():
            with d.cond:
                due = d.flying and now - d.last_command_at >= self.keepalive_interval_s
            if not due or not d.request_lock.acquire(blocking=False):
                continue  # a request in flight counts as a command
            try:
                with d.cond:
                    window = self.command_timeout_s + self.stale_window_s
                    d.owed.append(_Owed("battery?", time.monotonic() + window))
                self._send(d, "battery?")
                with d.cond:
                    d.n["keepalives_sent"] += 1
                served.append(d.id)
            except LinkError as exc:
                log.warning("%s: keepalive not sent: %s", d.id, exc)
            finally:
                d.request_lock.release()
        return served

    def run_rc_loop(self, stop_event: threading.Event, rate_hz: float = 20.0) -> None:
        """Until stop_event: rc_tick() and keepalive() at a fixed rate (paced in real time)."""
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        while not stop_event.is_set():
            try:
                self.rc_tick()
                self.keepalive()
            except Exception:  # the loop must not die
                log.exception("rc loop error")
            next_t += period
            wait = next_t - time.monotonic()
            if wait < 0.0:
                next_t = time.monotonic()
                wait = 0.0
            stop_event.wait(wait)

    # ---- internals ---------------------------------------------------------------------------
    def _drone(self, drone_id: str) -> _Drone:
        try:
            return self._drones[drone_id]
        except KeyError:
            raise ConfigError("drone_id", f"unknown drone {drone_id!r}") from None

    def _sock(self) -> socket.socket:
        if not self._open or self._closing or self._cmd_sock is None:
            raise LinkError("link is not open")
        return self._cmd_sock

    def _send(self, d: _Drone, command: str) -> float:
        self._sock()
        tello = d.tello
        if tello is None:
            raise LinkError("link is not open")
        try:
            tello.send_command_without_return(command)  # djitellopy: client_socket.sendto
        except OSError as exc:
            raise LinkError(f"{d.id}: send failed: {exc}") from exc
        t = self._clock()
        with d.cond:
            d.last_command_at = t
            d.n["commands_sent"] += 1
        return t

    def _command(self, d: _Drone, command: str, timeout_s: float) -> None:
        reply = self._request(d, command, timeout_s)
        if reply.lower() != "ok":
            with d.cond:
                d.n["rejected"] += 1
            raise CommandRejected(f"{d.id}: {command!r} answered {reply!r}")

    def _request(self, d: _Drone, command: str, timeout_s: float) -> str:
        attempts = 1 + self.retries
        for attempt in range(1, attempts + 1):
            reply = self._request_once(d, command, timeout_s, retry=attempt > 1)
            if reply is not None:
                if attempt > 1:  # the other attempt's reply may still come: owe it
                    with d.cond:
                        d.owed.append(_Owed(command, time.monotonic() + self.stale_window_s))
                return reply
            if attempt < attempts:
                log.info("%s: no reply to %r, retry %d/%d", d.id, command, attempt, self.retries)
        raise CommandTimeout(
            f"{d.id}: no reply to {command!r} after {attempts} attempt(s) of {timeout_s} s"
        )

    def _request_once(
        self, d: _Drone, command: str, timeout_s: float, retry: bool = False
    ) -> str | None:
        with d.request_lock:
            with d.cond:
                if retry:  # a late reply to an earlier attempt of this command answers it too
                    kept = [o for o in d.owed if o.command != command]
                    d.owed.clear()
                    d.owed.extend(kept)
                self._drain(d)
            with d.cond:
                interrupts = d.interrupts
            t0 = time.monotonic()
            self._send(d, command)
            deadline = t0 + timeout_s
            with d.cond:
                while True:
                    if d.interrupts != interrupts:
                        d.owed.append(_Owed(command, time.monotonic() + self.stale_window_s))
                        raise LinkError(f"{d.id}: {command!r} interrupted by emergency")
                    while d.replies:
                        t_rx, text = d.replies.popleft()
                        if reply_fits(command, text):
                            d.n["replies"] += 1
                            d.last_rtt_ms = (t_rx - t0) * 1000.0
                            return text
                        d.n["stale_replies"] += 1
                        log.debug("%s: discarded stale reply %r to %r", d.id, text, command)
                    if self._closing:
                        raise LinkError("link closed")
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        d.n["timeouts"] += 1
                        d.owed.append(_Owed(command, time.monotonic() + self.stale_window_s))
                        return None
                    d.cond.wait(remaining)

    def _drain(self, d: _Drone) -> None:
        """With d.cond held: wait for owed replies (bounded), then drop every buffered reply."""
        while True:
            now = time.monotonic()
            while d.owed and d.owed[0].deadline <= now:
                d.owed.popleft()
            if not d.owed:
                break
            if d.replies:
                d.replies.popleft()
                d.owed.popleft()
                d.n["stale_replies"] += 1
                continue
            if self._closing:
                raise LinkError("link closed")
            d.cond.wait(d.owed[0].deadline - now)
        while d.replies:
            d.replies.popleft()
            d.n["stale_replies"] += 1

    def _for_all(
        self, fn: Callable[[str], None], ids: Iterable[str] | None
    ) -> dict[str, LinkError | None]:
        id_list = list(self._drones if ids is None else ids)
        for i in id_list:
            self._drone(i)
        if not id_list:
            return {}
        results: dict[str, LinkError | None] = {}
        with ThreadPoolExecutor(max_workers=len(id_list)) as pool:
            futures = {i: pool.submit(fn, i) for i in id_list}
        for i, fut in futures.items():
            exc = fut.exception()
            if exc is not None and not isinstance(exc, LinkError):
                raise exc
            results[i] = exc
        return results

    def _wake(self) -> None:
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"\0")
            except OSError:
                pass

    # ---- receiver thread ---------------------------------------------------------------------
    def _rx_loop(self) -> None:
        assert self._cmd_sock and self._state_sock and self._wake_r
        sel = selectors.DefaultSelector()
        sel.register(self._cmd_sock, selectors.EVENT_READ, "cmd")
        sel.register(self._state_sock, selectors.EVENT_READ, "state")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        try:
            while not self._closing:
                try:
                    for key, _ in sel.select(0.5):
                        if key.data == "cmd":
                            self._read(self._cmd_sock, self._on_reply)
                        elif key.data == "state":
                            self._read(self._state_sock, self._on_state)
                        else:
                            self._read(self._wake_r, None)
                except Exception:  # never die: count, log, carry on
                    self.receiver_errors += 1
                    log.exception("tello link receiver error")
        finally:
            sel.close()

    def _read(
        self, sock: socket.socket, handler: Callable[[bytes, tuple[str, int]], None] | None
    ) -> None:
        for _ in range(256):  # bounded, so one busy socket cannot starve the others
            try:
                data, addr = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if not self._closing:
                    self.receiver_errors += 1
                    log.debug("recv error: %s", exc)
                return
            if handler is not None:
                try:
                    handler(data, addr)
                except Exception:
                    self.receiver_errors += 1
                    log.exception("error handling a datagram from %s", addr)

    def _on_reply(self, data: bytes, addr: tuple[str, int]) -> None:
        t = time.monotonic()
        d = self._by_ip.get(addr[0])
        if d is None:
            self.unknown_source_packets += 1
            return
        try:
            text = data.decode("utf-8").strip()
        except UnicodeDecodeError:
            with d.cond:
                d.n["malformed_replies"] += 1
            return
        with d.cond:
            d.replies.append((t, text))
            d.n["replies_received"] += 1
            d.cond.notify_all()

    def _on_state(self, data: bytes, addr: tuple[str, int]) -> None:
        t = self._clock()
        d = self._by_ip.get(addr[0])
        if d is None:
            self.unknown_source_packets += 1
            return
        fields = parse_state_fields(data)
        if fields is None:
            with d.cond:
                d.n["state_malformed"] += 1
            return
        st = TelloState.from_fields(fields, t)
        with d.cond:
            d.state = st
            d.n["state_ok"] += 1
            d.cond.notify_all()
        entry = _djt.drones.get(d.ip)
        if entry is not None:
            entry["state"] = fields  # what Tello.get_battery() etc. read


def choose_bind_host(ips: Iterable[str]) -> str:
    """'127.0.0.1' if every drone address is loopback, '' (wildcard) if none is."""
    kinds = {ipaddress.IPv4Address(ip).is_loopback for ip in ips}
    if kinds == {True}:
        return "127.0.0.1"
    if kinds == {False}:
        return ""
    raise ConfigError("drones", "mixes loopback and network addresses; use one link per kind")


def drone_addresses(mission: Scenario, loopback_base: int | None) -> dict[str, str]:
    """id -> IPv4. Dry run: 127.0.0.(base + i) like the fake Tellos; else the mission's."""
    if loopback_base is not None:
        return {d.id: f"127.0.0.{loopback_base + i}" for i, d in enumerate(mission.drones)}
    missing = [f"drones[{i}].address" for i, d in enumerate(mission.drones) if not d.address]
    if missing:
        raise GroundStationError(f"{missing[0]}: every drone needs an address for a real flight")
    return {d.id: d.address for d in mission.drones}  # type: ignore[misc]
