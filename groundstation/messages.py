"""Every payload on the Zenoh bus, defined once.

Wire format: JSON (UTF-8), one object per sample, encoded with msgspec. Every message carries
``"type"`` (its tag, e.g. ``"telemetry"``) and a common header:

- ``v``      schema version, must equal :data:`SCHEMA_VERSION`;
- ``stamp``  send time in seconds since the Unix epoch (``time.time()`` of the sender). Wall clock,
  not monotonic, so stamps can be compared across processes on one machine (latency);
- ``seq``    per-publisher sequence number, starts at 0 and increments by one per sample;
- ``src``    publisher name (an id, see below), e.g. ``"tello_driver"``.

Frames and units (every field doc repeats the ones it uses):

- world frame is ENU, metres: x east, y north, z up; velocities m/s; accelerations m/s²;
- angles in degrees, yaw counter-clockwise positive about +z (world frame);
- battery %, temperatures °C, durations s unless the name ends in ``_ms``.

Ids (drones, targets, obstacles, mocap bodies, processes, request ids, operators) match
:data:`ID_PATTERN` (1–64 of ``A-Z a-z 0-9 _ . -``): they end up inside key expressions.

Building a message: construct it with its body fields only; the header defaults mean "not stamped
yet" (``v=0``) and :class:`groundstation.bus.Publisher` (or :func:`stamped`) fills it in.
:func:`encode` refuses an unstamped or invalid message (:class:`InvalidMessage`).

Decoding: :func:`decode` never raises on bad data. It returns ``None`` and counts the rejection
per (message type, reason) in a :class:`DecodeStats` you own (one per subscriber is typical), which
also logs at most one line per (type, reason) per ``log_interval_s``. Reasons are the ``REJECT_*``
constants. Checks, in order: payload size ≤ :data:`MAX_PAYLOAD_BYTES` (before parsing), JSON
syntax, schema (types, required fields, the ``type`` tag, list/string sizes, id patterns, numeric
ranges), then the header (version, stamp, seq) and the cross-field rules of :func:`validate`.
Every float is finite: msgspec refuses ``NaN``/``Infinity`` literals (invalid JSON) and ``1e999``
(out of range). A message built in-process can hold NaN, which msgspec would *encode* as
``null``: :func:`encode` refuses it (the round trip differs, a walk names the field).
Unknown extra fields are ignored (forward compatible within one schema version).
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable
from typing import Annotated, Any, Final, Literal, TypeVar

import msgspec

from groundstation.errors import GroundStationError

__all__ = [
    "ANY_MESSAGE_TYPES",
    "ID_PATTERN",
    "LINK_STATES",
    "MAX_ASSIGNED_DRONES",
    "MAX_LIST",
    "MAX_PAYLOAD_BYTES",
    "MAX_RANGE_SAMPLES",
    "MAX_TEXT",
    "MAX_WARNINGS",
    "MISSION_PHASES",
    "REJECT_REASONS",
    "SCHEMA_VERSION",
    "CameraRange",
    "CameraRanges",
    "CommandAck",
    "CommandAudit",
    "DecodeStats",
    "DroneCommand",
    "DroneTelemetry",
    "ExecutiveState",
    "GuardianStatus",
    "Incident",
    "InvalidMessage",
    "LatencyHops",
    "LinkCounters",
    "MarkerDetection",
    "Message",
    "Obstacle",
    "OperatorAck",
    "OperatorCommand",
    "Pose",
    "Quaternion",
    "ReplayControl",
    "ReplayStatus",
    "SensedDrone",
    "SensedPose",
    "SensingFrame",
    "SetpointCounters",
    "TargetEstimate",
    "TargetRange",
    "Vec3",
    "VelocitySetpoint",
    "VideoFrame",
    "decode",
    "decode_any",
    "encode",
    "is_valid_id",
    "stamped",
    "validate",
]

log = logging.getLogger(__name__)

SCHEMA_VERSION: Final = 1
"""Version of this schema; a payload with any other ``v`` is rejected."""

MAX_PAYLOAD_BYTES: Final = 256 * 1024
"""Payloads larger than this are rejected before parsing (bytes)."""

MAX_RANGE_SAMPLES: Final = 64
"""Most range samples per target per period (the paper's f)."""

MAX_LIST: Final = 256
"""Most entries in any list of drones, targets or obstacles."""

MAX_ASSIGNED_DRONES: Final = 256
"""Most drones in an assignment, summed over targets."""

MAX_JPEG_BYTES: Final = 150_000
"""Largest JPEG in a VideoFrame (base64 on the wire: 4/3 of it, under MAX_PAYLOAD_BYTES)."""

MAX_MARKERS: Final = 32
"""Most marker detections carried by one :class:`VideoFrame`."""

MAX_TEXT: Final = 128
"""Longest free-text string (characters)."""

MAX_WARNINGS: Final = 50
"""Most warnings carried by one :class:`ExecutiveState`."""

ID_PATTERN: Final = r"^[A-Za-z0-9_.-]{1,64}\Z"
"""Pattern every id matches. ``\\Z`` (not ``$``) so a trailing newline is refused."""

_ID_RE: Final = re.compile(ID_PATTERN)

# Rejection reasons (the second half of a DecodeStats key).
REJECT_OVERSIZE: Final = "oversize"  # payload larger than MAX_PAYLOAD_BYTES
REJECT_MALFORMED: Final = "malformed"  # not JSON / not UTF-8 / not bytes
REJECT_NONFINITE: Final = "nonfinite"  # NaN, Infinity or a number out of float range
REJECT_WRONG_TYPE: Final = "wrong_type"  # the "type" tag names another message
REJECT_BAD_ID: Final = "bad_id"  # an id does not match ID_PATTERN
REJECT_TOO_LARGE: Final = "too_large"  # a list, dict or string over its size bound
REJECT_RANGE: Final = "range"  # a number outside its documented range
REJECT_SCHEMA: Final = "schema"  # anything else msgspec refuses: wrong type, missing field
REJECT_VERSION: Final = "version"  # v != SCHEMA_VERSION (also: v missing)
REJECT_HEADER: Final = "header"  # stamp not > 0, or seq < 0
REJECT_CALLBACK: Final = "callback_error"  # used by bus: the consumer's callback raised
REJECT_INTERNAL: Final = "internal"  # a bug in the decoder itself (should never happen)
REJECT_REASONS: Final = (
    REJECT_OVERSIZE,
    REJECT_MALFORMED,
    REJECT_NONFINITE,
    REJECT_WRONG_TYPE,
    REJECT_BAD_ID,
    REJECT_TOO_LARGE,
    REJECT_RANGE,
    REJECT_SCHEMA,
    REJECT_VERSION,
    REJECT_HEADER,
    REJECT_CALLBACK,
    REJECT_INTERNAL,
)


class InvalidMessage(GroundStationError):
    """A message built in this process cannot be sent (unstamped, NaN, bad id...).

    ``reason`` is one of the ``REJECT_*`` constants.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


# ---------------------------------------------------------------------------------------------
# Constrained scalar types
# ---------------------------------------------------------------------------------------------

Id = Annotated[str, msgspec.Meta(pattern=ID_PATTERN)]
"""An id: 1–64 of ``A-Z a-z 0-9 _ . -``."""

Text = Annotated[str, msgspec.Meta(max_length=MAX_TEXT)]
"""Free text, at most MAX_TEXT characters."""

NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
"""A finite float ≥ 0."""

Count = Annotated[int, msgspec.Meta(ge=0)]
"""An integer ≥ 0."""

DroneList = Annotated[list[Id], msgspec.Meta(max_length=MAX_LIST)]
"""A list of drone ids."""

LINK_STATES: Final = ("ok", "stale", "lost")
LinkState = Literal["ok", "stale", "lost"]

DRONE_ACTIONS: Final = ("connect", "takeoff", "land", "emergency", "hover")
DroneAction = Literal["connect", "takeoff", "land", "emergency", "hover"]

MISSION_PHASES: Final = (
    "idle",
    "connect",
    "preflight",
    "takeoff",
    "assign",
    "encircle",
    "land",
    "done",
    "failsafe",
)
MissionPhase = Literal[
    "idle", "connect", "preflight", "takeoff", "assign", "encircle", "land", "done", "failsafe"
]

OPERATOR_ACTIONS: Final = (
    "connect",
    "preflight",
    "takeoff",
    "start",
    "land",
    "land_all",
    "emergency_stop",
    "reset",
)
OperatorAction = Literal[
    "connect", "preflight", "takeoff", "start", "land", "land_all", "emergency_stop", "reset"
]


# ---------------------------------------------------------------------------------------------
# Building blocks (untagged, embedded in messages)
# ---------------------------------------------------------------------------------------------


class Vec3(msgspec.Struct, frozen=True, kw_only=True):
    """A 3-vector in the world frame (ENU). Units given by the field that holds it."""

    x: float
    y: float
    z: float


class Quaternion(msgspec.Struct, frozen=True, kw_only=True):
    """Unit quaternion, world ← body rotation, scalar first (w, x, y, z)."""

    w: float
    x: float
    y: float
    z: float


class LinkCounters(msgspec.Struct, frozen=True, kw_only=True):
    """Drone link counters since the driver started."""

    state_ok: Count = 0
    """State packets parsed."""
    state_bad: Count = 0
    """State packets dropped as malformed."""
    timeouts: Count = 0
    """Commands that got no reply in time."""


class SetpointCounters(msgspec.Struct, frozen=True, kw_only=True):
    """What the driver's own envelope and setpoint intake did, per drone since it started.

    ``clamped_*`` and ``refused_*`` count rc commands (a held setpoint is re-sent at the rc rate);
    ``dropped_*`` count setpoints that arrived and were not used.
    """

    clamped_speed: Count = 0
    """Horizontal speed cut to the mission's ``vehicle.max_speed_mps``."""
    clamped_climb: Count = 0
    """Vertical speed cut to ``vehicle.max_climb_mps``."""
    clamped_accel: Count = 0
    """Change from the previous command cut to ``vehicle.max_accel_mps2`` (rate limit)."""
    clamped_altitude: Count = 0
    """Vertical speed cut so the predicted height stays in the altitude band."""
    refused_fence: Count = 0
    """Refused (hover): the predicted position left the geofence minus its margin."""
    refused_no_pose: Count = 0
    """Refused (hover): no fresh mocap pose of the drone."""
    dropped_stale: Count = 0
    """Dropped: stamp further than the watchdog's hover age from the driver's clock."""
    dropped_sequence: Count = 0
    """Dropped: out of sequence for its publisher (a replay)."""

    @property
    def clamped(self) -> int:
        return self.clamped_speed + self.clamped_climb + self.clamped_accel + self.clamped_altitude

    @property
    def refused(self) -> int:
        return self.refused_fence + self.refused_no_pose

    @property
    def dropped(self) -> int:
        return self.dropped_stale + self.dropped_sequence


class LatencyHops(msgspec.Struct, frozen=True, kw_only=True):
    """One rc datagram's latency from its mocap sample, split by hop, ms (stamps of one host's
    wall clock; each hop clipped at 0). The hops add up to the total latency sample."""

    source_ms: NonNeg
    """Mocap sample -> the range adapter has the source's frame (the mocap system's own delay; in
    the dry run the sim backend's lateness, its encode and the bus)."""
    adapter_ms: NonNeg
    """-> SensingFrame published (the range adapter's work)."""
    bus_in_ms: NonNeg
    """Frame published -> the executive's callback has it (encode, Zenoh, decode)."""
    executive_ms: NonNeg
    """-> the setpoint published (waiting for the tick, the tick, stamping)."""
    bus_out_ms: NonNeg
    """-> the driver's callback has the setpoint (encode, Zenoh, decode)."""
    driver_ms: NonNeg
    """-> the rc datagram left the driver (waking its loop, the envelope, the send)."""


GUARDIAN_STATES: Final = ("none", "ok", "gone", "stuck")
GuardianStatus = Literal["none", "ok", "gone", "stuck"]
"""The Tello guardian as the driver sees it: "none" (not configured), "ok" (its heartbeat is
delivered), "gone" (nothing bound to its socket: dead), "stuck" (its queue stays full: hung)."""


class Incident(msgspec.Struct, frozen=True, kw_only=True):
    """A gap in one drone's command stream: who stopped the drone and how it ended."""

    since_s: NonNeg | None = None
    """Wall time the drone's last command went out before the gap, s since the Unix epoch
    (None: unknown)."""
    uncommanded_s: NonNeg | None = None
    """From then until something commanded it again (a hover), s (None: unknown)."""
    by: Literal["guardian", "driver"]
    """Who stopped it: the guardian (the driver's rc stream had stopped), or the driver itself
    (resumed after a stall, or restarted and found the drone flying)."""
    cause: Text = ""
    """Why the stream stopped, as far as the driver knows ("driver stalled 3.4 s", "driver
    restarted", "rc not going out")."""
    outcome: Text = ""
    """What happened to the drone ("hovered, the driver took it back", "landed", "landing",
    "hovered, re-synced: encircle", ...)."""


class TargetRange(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """Ranges from one drone to one target within one sample period (paper Sec. II-B)."""

    target: Id
    """Target id."""
    samples: Annotated[list[NonNeg], msgspec.Meta(min_length=1, max_length=MAX_RANGE_SAMPLES)]
    """The f range samples of this period, metres (drone → target distance)."""
    q: NonNeg
    """Output-noise variance of one sample, m² (the adapter's σ²; not divided by f)."""
    bearing_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)] | None = None
    """Camera ranges only: the target's horizontal angle from the drone's forward axis, + to the
    right, deg (for facing it; the estimator uses the range alone, as the paper's DTSE)."""


class Obstacle(msgspec.Struct, frozen=True, kw_only=True):
    """An obstacle (vertical cylinder) within a drone's sensing radius."""

    id: Id
    """Obstacle id."""
    position: Vec3
    """Centre, world ENU m."""
    radius: NonNeg
    """Radius, m."""


class TargetEstimate(msgspec.Struct, frozen=True, kw_only=True):
    """The executive's state estimate of one ground target (DTSE), world ENU."""

    target: Id
    x: float
    """East position, m."""
    y: float
    """North position, m."""
    vx: float
    """East velocity, m/s."""
    vy: float
    """North velocity, m/s."""
    cov: Annotated[list[float], msgspec.Meta(min_length=16, max_length=16)]
    """4x4 covariance of (x, y, vx, vy), row-major, 16 floats (m², m²/s, m²/s²)."""
    true_x: float | None = None
    """Ground-truth east position if known (sim, mocap), m."""
    true_y: float | None = None
    """Ground-truth north position if known, m."""
    estimation_error_m: NonNeg | None = None
    """|estimate − truth| in the plane, m, if truth is known."""
    as_error_m: NonNeg | None = None
    """Anti-synchronous encirclement error of this target's pair, m."""
    lost: bool = False
    """No measurement for longer than estimator.lost_after_s: its pair is searching."""
    cov_trace_m2: NonNeg | None = None
    """Trace of the position covariance, m²."""
    nis_per_dof: NonNeg | None = None
    """Normalised innovation squared per degree of freedom, pooled over the last 2 s."""
    nis_band: Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)] | None = None
    """95 % chi-square band of nis_per_dof (lo, hi); above it for > 2 s: a warning."""


# ---------------------------------------------------------------------------------------------
# Messages (tagged)
# ---------------------------------------------------------------------------------------------


class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type"):
    """Common header of every message. Do not publish this class itself."""

    v: int = 0
    """Schema version; 0 means "not stamped yet". On the wire it must equal SCHEMA_VERSION."""
    stamp: float = 0.0
    """Send time, s since the Unix epoch (sender's ``time.time()``)."""
    seq: int = 0
    """Per-publisher sequence number, ≥ 0, +1 per sample."""
    src: str = ""
    """Publisher name (an id)."""


class DroneTelemetry(Message, frozen=True, kw_only=True, tag="telemetry"):
    """One drone's state as the driver sees it (Tello state packet + link health), ~10 Hz."""

    drone: Id
    position: Vec3 | None = None
    """Position estimate, world ENU m, if the driver has one (mocap or mission pad)."""
    velocity: Vec3
    """Velocity, world ENU m/s (Tello vgx/vgy/vgz converted by the driver)."""
    height_m: float
    """Height above the takeoff point, m (Tello ``h``)."""
    yaw_deg: float
    """Yaw, degrees, CCW positive about +z, world frame."""
    battery_pct: Annotated[int, msgspec.Meta(ge=0, le=100)]
    """Battery, %."""
    temp_low_c: float
    """Lowest motor-board temperature, °C."""
    temp_high_c: float
    """Highest motor-board temperature, °C."""
    link_age_s: NonNeg
    """Age of the last good state packet, s."""
    rtt_ms: NonNeg | None = None
    """Round trip of the last acknowledged command, ms."""
    flying: bool = False
    """True between a successful takeoff and landing."""
    link_state: LinkState = "ok"
    """``ok``, ``stale`` (state packets late) or ``lost``."""
    setpoint_age_s: NonNeg | None = None
    """Age of the newest setpoint the driver holds for this drone, s (None: none yet)."""
    rc_rate_hz: NonNeg = 0.0
    """Rate at which rc datagrams left for this drone over the last second, Hz."""
    latency_ms_p50: NonNeg | None = None
    """Mocap sample -> rc datagram leaving the driver, median over the recent window, ms."""
    latency_ms_p99: NonNeg | None = None
    """Same, 99th percentile, ms."""
    failsafe: Text = ""
    """Active failsafe step of the driver ("" none, "hover", "land", "emergency")."""
    latency_samples_ms: Annotated[list[NonNeg], msgspec.Meta(max_length=MAX_RANGE_SAMPLES)] = []
    """Latency samples (mocap sample -> rc leaving) since the previous telemetry, ms."""
    latency_hops: Annotated[list[LatencyHops], msgspec.Meta(max_length=MAX_RANGE_SAMPLES)] = []
    """The same samples split by hop, for setpoints that carry their frame's stamps."""
    incident: Incident | None = None
    """The latest gap in this drone's command stream (its own stall, a guardian takeover, or
    found flying at start), with how long the drone went uncommanded; None: none so far."""
    guardian: GuardianStatus = "none"
    """The driver's last-resort guardian process (drivers/tello/guardian.py)."""
    counters: LinkCounters = LinkCounters()
    setpoints: SetpointCounters = SetpointCounters()
    """The driver's envelope clamps and refusals and its dropped setpoints."""


class VelocitySetpoint(Message, frozen=True, kw_only=True, tag="setpoint"):
    """Velocity command for one drone, world frame, from the executive to the driver."""

    drone: Id
    vx: float
    """East velocity, m/s."""
    vy: float
    """North velocity, m/s."""
    vz: float
    """Up velocity, m/s."""
    yaw_rate_dps: float = 0.0
    """Yaw rate, deg/s, CCW positive."""
    source_stamp: NonNeg
    """``stamp`` of the mocap sample this setpoint was computed from, s (latency measurement)."""
    sample_received_s: NonNeg | None = None
    """When the range adapter got that mocap sample, s since the Unix epoch (per-hop latency)."""
    frame_published_s: NonNeg | None = None
    """``stamp`` of the SensingFrame it was computed from (the adapter published it), s."""
    frame_received_s: NonNeg | None = None
    """When the executive received that frame, s since the Unix epoch (per-hop latency)."""
    ax: float | None = None
    """East acceleration of the AS control law (its u), m/s², informational."""
    ay: float | None = None
    """North acceleration of the AS control law, m/s², informational."""


class DroneCommand(Message, frozen=True, kw_only=True, tag="drone_command"):
    """A discrete command for one drone. Sent as the payload of a query; reply: CommandAck."""

    drone: Id
    action: DroneAction
    request_id: Id


class CommandAck(Message, frozen=True, kw_only=True, tag="command_ack"):
    """The driver's answer to a DroneCommand."""

    request_id: Id
    drone: Id
    ok: bool
    error: Text = ""
    """Empty when ok; else a short reason (e.g. the Tello's error reply or "timeout")."""
    rtt_ms: NonNeg | None = None
    """Round trip of the SDK command, ms."""


class Pose(Message, frozen=True, kw_only=True, tag="pose"):
    """A rigid body's pose from motion capture (or the sim backend), world ENU."""

    body: Id
    """Rigid-body name."""
    position: Vec3
    """Position, m."""
    orientation: Quaternion | None = None
    """Orientation if tracked."""
    quality: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    """Tracking quality, 0 (worst) … 1 (best)."""
    occluded: bool = False
    """True if the body was not seen in this frame (position is the last known one)."""
    source_stamp: NonNeg = 0.0
    """Mocap frame time, s since the Unix epoch (0 if unknown)."""


class SensedPose(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """A rigid body's pose in a SensingFrame (the body fields of :class:`Pose`), world ENU.
    Fields at their default are left out on the wire (a frame is sent at the mocap rate)."""

    body: Id
    """Rigid-body name."""
    position: Vec3
    """Position, m."""
    orientation: Quaternion | None = None
    """Orientation if tracked."""
    quality: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    """Tracking quality, 0 (worst) … 1 (best)."""
    occluded: bool = False
    """True if the body was not seen in this frame (position is the last known one)."""
    source_stamp: NonNeg = 0.0
    """Mocap time of this position, s since the Unix epoch (older than the frame if occluded)."""


class SensedDrone(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """What one drone senses in one mocap frame (paper Sec. II-B); defaults left out on the wire."""

    drone: Id
    position: Vec3
    """The drone's own position, world ENU m."""
    ranges: Annotated[list[TargetRange], msgspec.Meta(max_length=MAX_LIST)] = []
    """One entry per target within the sensing radius r2."""
    obstacles: Annotated[list[Id], msgspec.Meta(max_length=MAX_LIST)] = []
    """Ids of the frame's obstacles whose surface is within r2."""


class SensingFrame(Message, frozen=True, kw_only=True, tag="sensing_frame"):
    """Everything the range adapter made of one mocap frame, published once per frame: the
    executive's one input from the mocap (complete by construction, no waiting for parts)."""

    frame: Count
    """Frame number of the mocap source."""
    source_stamp: NonNeg
    """Mocap frame time, s since the Unix epoch (the sample the latency is measured from)."""
    received_s: NonNeg = 0.0
    """When the range adapter got the source's frame, s since the Unix epoch."""
    poses: Annotated[list[SensedPose], msgspec.Meta(max_length=2 * MAX_LIST)] = []
    """Every drone and target body with a known pose (occluded ones at their last pose)."""
    drones: Annotated[list[SensedDrone], msgspec.Meta(max_length=MAX_LIST)] = []
    """Drones with a fresh accepted pose this frame (the others sense nothing)."""
    obstacles: Annotated[list[Obstacle], msgspec.Meta(max_length=MAX_LIST)] = []
    """The obstacles some drone senses (within r2 of its surface)."""


class DroneStatus(msgspec.Struct, frozen=True, kw_only=True):
    """The executive's view of one drone."""

    drone: Id
    position: Vec3 | None = None
    """Mocap position, world ENU m (None: no fresh pose)."""
    target: Id | None = None
    """Target the drone encircles (None: spare or unassigned)."""
    role: Annotated[int, msgspec.Meta(ge=-1, le=1)] = 0
    """+1: goes to s + P, -1: goes to s - P (paper Assumption 5), 0: none."""
    setpoint: Vec3 | None = None
    """Last velocity setpoint sent, world m/s."""
    status: Text = ""
    """What the drone is doing: "grounded", "flying", "landing", "lost", "failsafe: ..."."""


class ExecutiveState(Message, frozen=True, kw_only=True, tag="exec_state"):
    """The executive's mission state, published every loop (or at a lower rate)."""

    phase: MissionPhase
    assignment: Annotated[dict[Id, DroneList], msgspec.Meta(max_length=MAX_LIST)] = {}
    """CBAA result, target id → drone ids (two per target when complete)."""
    cbaa_rounds: Count = 0
    """Rounds CBAA took to reach a conflict-free assignment."""
    estimates: Annotated[list[TargetEstimate], msgspec.Meta(max_length=MAX_LIST)] = []
    """Per-target estimates and errors."""
    loop_rate_hz: NonNeg = 0.0
    """Measured control-loop rate, Hz."""
    loop_p99_ms: NonNeg = 0.0
    """99th percentile of the loop period, ms."""
    warnings: Annotated[list[Text], msgspec.Meta(max_length=MAX_WARNINGS)] = []
    """Current warnings, newest last."""
    elapsed_s: NonNeg = 0.0
    """Time since the mission started, s."""
    drones: Annotated[list[DroneStatus], msgspec.Meta(max_length=MAX_LIST)] = []
    """Per-drone view (positions, assignment, setpoints, status)."""
    obstacles: Annotated[list[Obstacle], msgspec.Meta(max_length=MAX_LIST)] = []
    """Known static obstacles (pillars: centre and radius)."""
    preset_radius_m: NonNeg = 0.0
    """rho of the preset encirclement shape, m (for drawing the circles)."""
    safety_radius_m: NonNeg = 0.0
    """r~, the drones' safety radius, m."""
    latency_ms_p50: NonNeg | None = None
    """Mocap sample -> rc leaving the driver, median over drones' recent windows, ms."""
    latency_ms_p99: NonNeg | None = None
    """Same, worst drone's 99th percentile, ms."""


class MarkerDetection(msgspec.Struct, frozen=True, kw_only=True):
    """A fiducial marker (AprilTag 36h11) the driver's video process found in a frame."""

    id: Annotated[int, msgspec.Meta(ge=0, le=586)]
    """Tag id."""
    corners: Annotated[
        list[Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]],
        msgspec.Meta(min_length=4, max_length=4),
    ]
    """The tag's corners TL, TR, BR, BL as [u, v] px in the frame's JPEG (u right, v down)."""
    range_m: NonNeg | None = None
    """Camera -> tag centre (solvePnP, IPPE square), m; None when the tag's size is unknown."""
    bearing_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)] | None = None
    """Horizontal angle of the tag centre from the optical axis, + to the right, deg."""


class CameraRange(msgspec.Struct, frozen=True, kw_only=True):
    """One target ranged by its marker in one camera frame."""

    target: Id
    """The target carrying the tag (mission `[targets.marker]`)."""
    tag: Annotated[int, msgspec.Meta(ge=0, le=586)]
    """Tag id."""
    range_m: NonNeg
    """Horizontal distance camera -> the mast's axis (the target's centre), m."""
    q_geometry: NonNeg
    """Variance of range_m from the detection geometry (tag size in px), m²; the frame delay's
    share is added where the range is used."""
    bearing_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
    """Horizontal angle of the mast's axis from the optical axis, + to the right, deg."""
    side_px: NonNeg
    """Mean side of the tag in the decoded frame, px."""


class CameraRanges(Message, frozen=True, kw_only=True, tag="camera_ranges"):
    """The targets one drone's camera ranged in one decoded frame (the driver's video process,
    every frame, also when it sees none: sensing.source = "camera")."""

    drone: Id
    arrived: NonNeg
    """When the frame's last datagram reached the ground station, s since the Unix epoch."""
    frame: Count
    """The decoder's frame index."""
    ranges: Annotated[list[CameraRange], msgspec.Meta(max_length=MAX_MARKERS)] = []


class VideoFrame(Message, frozen=True, kw_only=True, tag="video_frame"):
    """The newest decoded camera frame of one drone, JPEG-compressed (the driver's video
    process, at the mission's video.bus_rate_hz). Bytes travel as base64 in the JSON."""

    drone: Id
    jpeg: Annotated[bytes, msgspec.Meta(min_length=4, max_length=MAX_JPEG_BYTES)]
    """Baseline JPEG (RGB), as cv2.imencode writes it; scaled down to at most video.bus_width."""
    width: Annotated[int, msgspec.Meta(ge=1, le=4096)]
    """Of the JPEG, px."""
    height: Annotated[int, msgspec.Meta(ge=1, le=4096)]
    arrived: NonNeg
    """When the frame's last datagram reached the ground station, s since the Unix epoch."""
    frame: Count
    """Frames handed on by the decoder so far (this is the frame-th)."""
    fps: NonNeg = 0.0
    """Frames decoded and handed on over the last second."""
    decode_errors: Count = 0
    """Corrupt frames and decoder errors so far (each one: wait for the next key frame)."""
    frames_lost: Count = 0
    """Frames missing from the stream so far (H.264 frame_num gaps)."""
    frames_skipped: Count = 0
    """Frames dropped while waiting for a key frame after a loss or an error."""
    datagrams: Count = 0
    """Video datagrams received from the drone so far."""
    markers: Annotated[list[MarkerDetection], msgspec.Meta(max_length=MAX_MARKERS)] = []
    """Markers found in this frame (mission tag sizes give their range)."""


class BodyState(msgspec.Struct, frozen=True, kw_only=True):
    """One rigid body in a motion-capture frame."""

    name: Id
    position: Vec3
    """World ENU m."""
    orientation: Quaternion | None = None
    occluded: bool = False


class MocapFrame(Message, frozen=True, kw_only=True, tag="mocap_frame"):
    """One frame of a motion-capture system: what the sim backend publishes in the dry run in
    place of Vicon, read by the range adapter behind its pose-source interface."""

    frame: Count
    """Frame number of the source."""
    bodies: Annotated[list[BodyState], msgspec.Meta(max_length=MAX_LIST)] = []


class SimDrone(msgspec.Struct, frozen=True, kw_only=True):
    """Ground truth of one simulated Tello."""

    drone: Id
    position: Vec3
    velocity: Vec3
    phase: Text
    """The fake Tello's flight phase: "grounded", "taking_off", "flying", "landing"."""
    battery_pct: NonNeg
    emergency_stopped: bool = False
    commands_applied: Count = 0
    """SDK commands the fake drone has applied (rc excluded)."""
    takeoffs: Count = 0
    """Climbs the fake drone started (a repeated takeoff while up applies nothing)."""
    landings: Count = 0
    """Descents it started (commanded or by itself)."""
    rc: Annotated[list[int], msgspec.Meta(min_length=4, max_length=4)] = msgspec.field(
        default_factory=lambda: [0, 0, 0, 0]
    )
    """The stick command it executes (`rc a b c d` last received while flying; 0s otherwise)."""
    since_command_s: NonNeg = 0.0
    """Time since it last received any command (its 15 s auto-land timer), s."""


class SimTruth(Message, frozen=True, kw_only=True, tag="sim_truth"):
    """The simulated world as it is (dry run only): for tests, reports and the UI's truth
    markers; never read by the flight path."""

    frame: Count
    drones: Annotated[list[SimDrone], msgspec.Meta(max_length=MAX_LIST)] = []
    targets: Annotated[list[BodyState], msgspec.Meta(max_length=MAX_LIST)] = []


class OperatorCommand(Message, frozen=True, kw_only=True, tag="operator_command"):
    """An operator (UI or CLI) command to the executive. Query payload; reply: OperatorAck."""

    action: OperatorAction
    drone: Id | None = None
    """Target drone for per-drone actions (e.g. ``land``); None means all / not applicable."""
    request_id: Id
    operator: Id
    """Who asked (operator identity, an id)."""


class OperatorAck(Message, frozen=True, kw_only=True, tag="operator_ack"):
    """The executive's answer to an OperatorCommand."""

    request_id: Id
    ok: bool
    message: Text = ""


AUDIT_EVENTS: Final = ("request", "reply", "failed")
AuditEvent = Literal["request", "reply", "failed"]


class CommandAudit(Message, frozen=True, kw_only=True, tag="command_audit"):
    """A copy of one command query or of its outcome, published by the requester on
    ``keys.audit(<command key>)`` so that recorders (which see puts, not queries) keep it."""

    key: Annotated[str, msgspec.Meta(max_length=256)]
    """The command's key expression (e.g. ``gs/<fleet>/drone/<id>/command``)."""
    event: AuditEvent
    """``request`` (sent), ``reply`` (answered) or ``failed`` (timeout, no responder, error)."""
    request_id: Id | None = None
    """The command's request id, if it has one."""
    request: DroneCommand | OperatorCommand | None = None
    """The command as sent (with event ``request``)."""
    reply: CommandAck | OperatorAck | None = None
    """The validated reply (with event ``reply``)."""
    error: Text = ""
    """Why it failed (with event ``failed``)."""
    elapsed_ms: NonNeg | None = None
    """Request sent → outcome, ms (``reply`` and ``failed``)."""


REPLAY_ACTIONS: Final = ("play", "pause", "seek", "speed")
ReplayAction = Literal["play", "pause", "seek", "speed"]
MAX_REPLAY_SPEED: Final = 64.0
"""Fastest replay, x real time."""


class ReplayControl(Message, frozen=True, kw_only=True, tag="replay_control"):
    """The UI's timeline to a replay (``groundstation replay``): play, pause, seek to
    ``position_s`` or set ``speed``. Never reaches anything that flies."""

    action: ReplayAction
    position_s: Annotated[float, msgspec.Meta(ge=0.0, le=1e7)] | None = None
    """seek: the recording time to go to, s from the recording's first message."""
    speed: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_REPLAY_SPEED)] | None = None
    """speed: the new playback speed, x real time."""


class ReplayStatus(Message, frozen=True, kw_only=True, tag="replay_status"):
    """Where a replay is (several times a second, and after every ReplayControl)."""

    file: Text
    """The recording's file name."""
    position_s: NonNeg
    """Recording time now shown, s from the recording's first message."""
    duration_s: NonNeg
    """The recording's length, s."""
    speed: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_REPLAY_SPEED)]
    playing: bool
    ended: bool = False
    """The recording's end was reached (playback paused there)."""
    start_wall_s: NonNeg = 0.0
    """Wall time of the recording's first message, s since the Unix epoch."""
    late_ms: NonNeg = 0.0
    """Latest a message went out after its due time since the previous status, ms."""


INPUT_KINDS: Final = ("frame", "scan", "telemetry", "pose", "ack", "operator", "warning")
InputKind = Literal["frame", "scan", "telemetry", "pose", "ack", "operator", "warning"]
MAX_TICK_INPUTS: Final = 4096


class InputUsed(msgspec.Struct, frozen=True, kw_only=True):
    """One input the executive applied: a message (by its src and seq), an answer to one of its
    drone commands, or an operator command, with the time it was applied."""

    kind: InputKind
    key: Text
    """The drone, body or target the input is about ("" for a SensingFrame, which holds them
    all, or an operator command to all)."""
    src: Text = ""
    seq: Annotated[int, msgspec.Meta(ge=0)] = 0
    """The message's own per-publisher sequence number (scan, telemetry, pose)."""
    received_s: float = 0.0
    """When it was applied, on the executive's monotonic clock, s."""
    action: Text = ""
    """ack: the drone command answered; operator: the operator's action."""
    ok: bool = True
    """ack: the command succeeded."""
    text: Text = ""
    """ack: why it failed; operator: the operator's name; warning: the warning (from outside the
    mission logic, e.g. a recorder that stopped)."""


class ExecutiveTick(Message, frozen=True, kw_only=True, tag="exec_tick"):
    """Every input the executive applied since its previous tick, in order, and the tick's
    time: with the recorded messages, what a re-run needs to repeat the flight exactly."""

    now_s: float
    """The tick's time on the executive's monotonic clock, s."""
    wall_s: NonNeg
    """The wall-clock time of the tick, s since the Unix epoch."""
    phase: MissionPhase
    """Mission phase after the tick."""
    inputs: Annotated[list[InputUsed], msgspec.Meta(max_length=MAX_TICK_INPUTS)] = []
    inputs_dropped: Annotated[int, msgspec.Meta(ge=0)] = 0
    """Inputs beyond MAX_TICK_INPUTS not listed (a re-run of this tick is then not exact)."""
    started_s: float = 0.0
    """When the executive started, on the same clock (the preset orbit's time origin), s."""
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    """The executive's random seed (CBAA's asynchronous order)."""
    auto: bool = False
    """The mission walks its phases by itself."""


ANY_MESSAGE_TYPES: Final = (
    ExecutiveTick,
    CommandAudit,
    SensingFrame,
    MocapFrame,
    SimTruth,
    DroneTelemetry,
    VelocitySetpoint,
    DroneCommand,
    CommandAck,
    Pose,
    ExecutiveState,
    OperatorCommand,
    OperatorAck,
    VideoFrame,
    CameraRanges,
    ReplayControl,
    ReplayStatus,
)
"""Every concrete message type."""

AnyMessage = (
    CommandAudit
    | ExecutiveTick
    | SensingFrame
    | MocapFrame
    | SimTruth
    | DroneTelemetry
    | VelocitySetpoint
    | DroneCommand
    | CommandAck
    | Pose
    | ExecutiveState
    | OperatorCommand
    | OperatorAck
    | VideoFrame
    | CameraRanges
    | ReplayControl
    | ReplayStatus
)

M = TypeVar("M", bound=Message)

_ENCODER: Final = msgspec.json.Encoder()
_DECODERS: dict[Any, msgspec.json.Decoder[Any]] = {}
_DECODERS_LOCK = threading.Lock()


def _decoder(tp: Any) -> msgspec.json.Decoder[Any]:
    dec = _DECODERS.get(tp)
    if dec is None:
        with _DECODERS_LOCK:
            dec = _DECODERS.get(tp)
            if dec is None:
                dec = msgspec.json.Decoder(tp)
                _DECODERS[tp] = dec
    return dec


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def is_valid_id(value: object) -> bool:
    """True if `value` is a str matching :data:`ID_PATTERN`."""
    return isinstance(value, str) and _ID_RE.match(value) is not None


def _first_nonfinite(obj: Any, path: str) -> str | None:
    """Path of the first non-finite float inside `obj` (struct, list, dict), or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else path
    if isinstance(obj, msgspec.Struct):
        for name in obj.__struct_fields__:
            bad = _first_nonfinite(getattr(obj, name), f"{path}.{name}")
            if bad is not None:
                return bad
        return None
    if isinstance(obj, list | tuple):
        for i, item in enumerate(obj):
            bad = _first_nonfinite(item, f"{path}[{i}]")
            if bad is not None:
                return bad
        return None
    if isinstance(obj, dict):
        for k, item in obj.items():
            bad = _first_nonfinite(item, f"{path}[{k!r}]")
            if bad is not None:
                return bad
    return None


def validate(msg: Message) -> tuple[str, str] | None:
    """Checks msgspec's decoder cannot express. Returns (reason, detail) or None if valid.

    Header: version, stamp > 0 and finite, seq ≥ 0, src an id. Body: every float finite; an
    assignment holds at most MAX_ASSIGNED_DRONES drones; a SensingFrame lists each body and
    drone once and only obstacles it carries.
    """
    return _check(msg, finite=True)


def _check(msg: Message, *, finite: bool) -> tuple[str, str] | None:
    """validate(); `finite=False` skips the walk over every float (for what msgspec's JSON
    decoder made, which holds none: it refuses NaN/Infinity and out-of-range numbers)."""
    if msg.v != SCHEMA_VERSION:
        return REJECT_VERSION, f"v={msg.v!r}, expected {SCHEMA_VERSION}"
    if not (math.isfinite(msg.stamp) and msg.stamp > 0.0):
        return REJECT_HEADER, f"stamp={msg.stamp!r} must be finite and > 0"
    if msg.seq < 0:
        return REJECT_HEADER, f"seq={msg.seq} must be >= 0"
    if not is_valid_id(msg.src):
        return REJECT_BAD_ID, f"src={msg.src[:80]!r} is not an id"
    if finite:
        bad = _first_nonfinite(msg, "$")
        if bad is not None:
            return REJECT_NONFINITE, f"non-finite number at {bad}"
    if isinstance(msg, SensingFrame):
        problem = _check_frame(msg)
        if problem is not None:
            return problem
    if isinstance(msg, ExecutiveState):
        n = sum(len(d) for d in msg.assignment.values())
        if n > MAX_ASSIGNED_DRONES:
            return REJECT_TOO_LARGE, f"assignment holds {n} drones > {MAX_ASSIGNED_DRONES}"
    return None


def _check_frame(frame: SensingFrame) -> tuple[str, str] | None:
    """A body or drone listed once; every obstacle a drone senses is in the frame."""
    bodies = [p.body for p in frame.poses]
    if len(set(bodies)) != len(bodies):
        return REJECT_SCHEMA, "a body appears twice in poses"
    drones = [d.drone for d in frame.drones]
    if len(set(drones)) != len(drones):
        return REJECT_SCHEMA, "a drone appears twice in drones"
    known = {o.id for o in frame.obstacles}
    for d in frame.drones:
        if not known.issuperset(d.obstacles):
            return REJECT_SCHEMA, f"{d.drone} senses an obstacle the frame does not list"
    return None


def _classify_validation_error(text: str) -> str:
    """Map a msgspec ValidationError text to a REJECT_* reason."""
    if "Number out of range" in text:
        return REJECT_NONFINITE
    if "matching regex" in text:
        return REJECT_BAD_ID
    if "of length <=" in text:
        return REJECT_TOO_LARGE
    if "of length >=" in text:
        return REJECT_SCHEMA
    if "at `$.type`" in text and "Invalid value" in text:
        return REJECT_WRONG_TYPE
    if (">=" in text or "<=" in text) and "Expected `" in text:
        return REJECT_RANGE
    return REJECT_SCHEMA


_NONFINITE_NEAR_RE: Final = re.compile(rb"(?:^|[\s:,\[])[-+]?(?:nan|inf)", re.IGNORECASE)
_BYTE_POS_RE: Final = re.compile(r"\(byte (\d+)\)")


def _classify_decode_error(text: str, data: bytes) -> str:
    """Map a msgspec DecodeError to a reason; a NaN/Infinity literal counts as nonfinite."""
    found = _BYTE_POS_RE.search(text)
    if found is not None:
        pos = int(found.group(1))
        if _NONFINITE_NEAR_RE.search(data[max(0, pos - 12) : pos + 12]) is not None:
            return REJECT_NONFINITE
    return REJECT_MALFORMED


# ---------------------------------------------------------------------------------------------
# Stats and logging
# ---------------------------------------------------------------------------------------------


class DecodeStats:
    """Counts accepted and rejected payloads per (message type, reason); rate-limited logs.

    Thread-safe (Zenoh calls subscribers from its own threads). One instance per subscriber or
    per process, as you like; there is no module-level instance.

    Args:
        name: shown in log lines (e.g. the subscriber's key expression).
        log_interval_s: at most one log line per (type, reason) per this many seconds.
        clock: monotonic clock in seconds (injected for tests).
        logger: where log lines go.
    """

    def __init__(
        self,
        name: str = "",
        *,
        log_interval_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.log_interval_s = float(log_interval_s)
        self._clock = clock
        self._log = logger or log
        self._lock = threading.Lock()
        self._accepted: dict[str, int] = {}
        self._rejected: dict[tuple[str, str], int] = {}
        self._last_log: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}
        self.log_lines = 0
        """Number of log lines emitted (for tests of the rate limit)."""

    def accept(self, type_name: str) -> None:
        """Count one accepted payload of `type_name`."""
        with self._lock:
            self._accepted[type_name] = self._accepted.get(type_name, 0) + 1

    def reject(self, type_name: str, reason: str, detail: str = "") -> None:
        """Count one rejected payload and log it unless (type, reason) logged recently."""
        key = (type_name, reason)
        with self._lock:
            self._rejected[key] = self._rejected.get(key, 0) + 1
            now = self._clock()
            last = self._last_log.get(key)
            if last is not None and now - last < self.log_interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last_log[key] = now
            suppressed = self._suppressed.pop(key, 0)
            total = self._rejected[key]
            self.log_lines += 1
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        self._log.warning(
            "%s: rejected %s payload: %s%s%s [total %d]",
            self.name or "decode",
            type_name,
            reason,
            f" ({detail})" if detail else "",
            more,
            total,
        )

    def accepted(self, type_name: str | None = None) -> int:
        """Accepted payloads of `type_name`, or of all types."""
        with self._lock:
            if type_name is None:
                return sum(self._accepted.values())
            return self._accepted.get(type_name, 0)

    def rejected(self, type_name: str | None = None, reason: str | None = None) -> int:
        """Rejected payloads matching `type_name` and `reason` (None matches any)."""
        with self._lock:
            return sum(
                n
                for (t, r), n in self._rejected.items()
                if (type_name is None or t == type_name) and (reason is None or r == reason)
            )

    def snapshot(self) -> dict[str, Any]:
        """Plain-dict copy: ``{"accepted": {type: n}, "rejected": {"type/reason": n}}``."""
        with self._lock:
            return {
                "accepted": dict(self._accepted),
                "rejected": {f"{t}/{r}": n for (t, r), n in self._rejected.items()},
            }


# ---------------------------------------------------------------------------------------------
# Encode / decode
# ---------------------------------------------------------------------------------------------


def stamped(msg: M, *, src: str, seq: int, stamp: float | None = None) -> M:
    """Copy of `msg` with the header filled in (v=SCHEMA_VERSION, stamp=time.time() if None)."""
    return msgspec.structs.replace(
        msg,
        v=SCHEMA_VERSION,
        stamp=time.time() if stamp is None else stamp,
        seq=seq,
        src=src,
    )


def encode(msg: Message) -> bytes:
    """JSON bytes of a stamped, valid message.

    Raises:
        InvalidMessage: unstamped header, non-finite float, bad id, or too large.
    """
    if not isinstance(msg, ANY_MESSAGE_TYPES):
        raise InvalidMessage(REJECT_SCHEMA, f"not a message type: {type(msg).__name__}")
    problem = _check(msg, finite=False)
    if problem is not None:
        raise InvalidMessage(*problem)
    data = _ENCODER.encode(msg)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise InvalidMessage(REJECT_OVERSIZE, f"{len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    # Constraints (id patterns, sizes, ranges) are only checked by the decoder: round-trip to be
    # sure the receiver will accept what we send. msgspec writes NaN and infinities as null, so
    # the copy differs from the message if it held one (then the walk names it; a copy that
    # differs only because a tuple came back as a list is fine).
    try:
        back = _decoder(type(msg)).decode(data)
    except msgspec.ValidationError as exc:
        bad = _first_nonfinite(msg, "$")
        if bad is not None:
            raise InvalidMessage(REJECT_NONFINITE, f"non-finite number at {bad}") from None
        raise InvalidMessage(_classify_validation_error(str(exc)), str(exc)) from None
    if back != msg:
        bad = _first_nonfinite(msg, "$")
        if bad is not None:
            raise InvalidMessage(REJECT_NONFINITE, f"non-finite number at {bad}")
    return data


def _as_bytes(data: object) -> bytes | None:
    if isinstance(data, bytes):
        return data
    if isinstance(data, bytearray | memoryview):
        return bytes(data)
    to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        try:
            out = to_bytes()
        except Exception:
            return None
        return out if isinstance(out, bytes) else None
    return None


def _decode_as(data: object, tp: Any, type_name: str, stats: DecodeStats | None) -> Any:
    def reject(reason: str, detail: str) -> None:
        if stats is not None:
            stats.reject(type_name, reason, detail)
        else:
            log.debug("rejected %s payload: %s (%s)", type_name, reason, detail)

    try:
        raw = _as_bytes(data)
        if raw is None:
            reject(REJECT_MALFORMED, f"payload is {type(data).__name__}, not bytes")
            return None
        if len(raw) > MAX_PAYLOAD_BYTES:
            reject(REJECT_OVERSIZE, f"{len(raw)} bytes > {MAX_PAYLOAD_BYTES}")
            return None
        try:
            msg = _decoder(tp).decode(raw)
        except msgspec.ValidationError as exc:
            text = str(exc)
            reject(_classify_validation_error(text), text[:200])
            return None
        except msgspec.DecodeError as exc:
            text = str(exc)
            reject(_classify_decode_error(text, raw), text[:200])
            return None
        problem = _check(msg, finite=False)  # the JSON decoder let no non-finite number in
        if problem is not None:
            reject(*problem)
            return None
        if stats is not None:
            stats.accept(type(msg).__name__)
        return msg
    except Exception as exc:  # never raise into a loop, whatever msgspec does
        reject(REJECT_INTERNAL, repr(exc)[:200])
        return None


def decode(data: object, expected_type: type[M], stats: DecodeStats | None = None) -> M | None:
    """Decode `data` (bytes or zenoh.ZBytes) as `expected_type`; None if it is not valid.

    Never raises. A rejection is counted (and rate-limit logged) in `stats`; without `stats` it is
    only logged at DEBUG level.
    """
    return _decode_as(data, expected_type, expected_type.__name__, stats)


def decode_any(data: object, stats: DecodeStats | None = None) -> Message | None:
    """Decode any message type (dispatch on the ``type`` tag); None if not valid. Never raises.

    Rejections are counted under the type name ``"any"``.
    """
    return _decode_as(data, AnyMessage, "any", stats)


# ---------------------------------------------------------------------------------------------
# Fault injection (the sim backend's ``sim/fault`` queryable; dry runs and tests only)
# ---------------------------------------------------------------------------------------------

FaultAction = Literal[
    "mute",
    "unmute",
    "reply_delay",
    "reply_error",
    "loss",
    "jitter",
    "battery",
    "garbage_state",
    "mocap_dropout",
    "clear",
]
"""What a fault does; ``sim_backend/backend.py`` documents each action and its ``value``."""

FAULT_ACTIONS: Final = FaultAction.__args__


class FaultRequest(Message, frozen=True, kw_only=True, tag="fault_request"):
    """One fault to inject into the sim backend's world."""

    action: FaultAction
    drone: Id | None = None
    """Drone id (for mocap_dropout also a target id); None: every drone."""
    value: float | None = None
    """The action's parameter: s, %, probability or count, by action."""


class FaultReply(Message, frozen=True, kw_only=True, tag="fault_reply"):
    """The sim backend's answer to a FaultRequest."""

    ok: bool
    action: Annotated[str, msgspec.Meta(max_length=MAX_TEXT)] = ""
    drones: Annotated[list[Id], msgspec.Meta(max_length=MAX_LIST)] = []
    """Ids the fault was applied to (drones, or bodies' owners for mocap_dropout)."""
    error: Annotated[str, msgspec.Meta(max_length=MAX_TEXT)] = ""
    """Empty when ok; else why nothing was changed."""


ANY_MESSAGE_TYPES = (*ANY_MESSAGE_TYPES, FaultRequest, FaultReply)  # type: ignore[misc]
AnyMessage = AnyMessage | FaultRequest | FaultReply  # type: ignore[misc]
__all__ += ["FAULT_ACTIONS", "FaultAction", "FaultReply", "FaultRequest"]
