"""The driver's own flight envelope: the last line of defence, whatever the bus says.

Every velocity the driver is about to send as ``rc`` passes :meth:`DroneEnvelope.command`:

1. no fresh, unoccluded mocap pose of the drone -> refused (hover): no position, no fence check;
2. horizontal speed capped at ``max_speed_mps`` (norm), vertical at ``max_climb_mps``;
3. the change from the previous command limited to ACCEL_HEADROOM x ``max_accel_mps2`` times
   the time since the command last changed (rate limiting: an acceleration bound on what the
   drone is told; headroom because the executive's separation filter may rightly step harder
   than its own rate limit, and arrivals jitter). A re-send of the same command does not restart
   that time: the driver's fixed-rate re-send just before a new setpoint would otherwise leave
   it almost no credit, and cut a ramp step by step;
4. vertical velocity clamped so the height predicted ``lookahead_s`` (+ pose age) ahead stays in
   the altitude band;
5. refused (hover) if the position predicted that far ahead leaves the geofence minus its
   margin while moving outwards (moving back in is always allowed).

The numbers come from the mission (:meth:`EnvelopeLimits.from_mission`): ``[vehicle]`` through
``Scenario.vehicle_limits()`` and ``[safety]`` through ``Scenario.geofence()``, the same ones the
executive's pipeline uses. Pure: no I/O, no clock (the caller passes ``now``, any monotonic
clock), like :mod:`drivers.tello.watchdog`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from groundstation.scenario import Scenario

Vec = tuple[float, float, float]

CLAMP_REASONS: Final = ("speed", "climb", "accel", "altitude")
REFUSE_REASONS: Final = ("no_pose", "fence")

MAX_STEP_S: Final = 0.1
"""Longest gap the rate limiter credits: after a pause the first step is still small."""
ACCEL_HEADROOM: Final = 2.0
"""The driver bounds acceleration at this multiple of the mission's (the executive's is exact)."""
ACCEL_JITTER_S: Final = 0.02
"""Rate-limit cuts smaller than max_accel * this are arrival jitter, not counted as clamps."""
NO_FENCE_BAND_M: Final = (0.0, 3.0)
"""Altitude band (m) of a mission without a geofence (the default fence's heights)."""


@dataclass(frozen=True)
class EnvelopeLimits:
    """What a drone may be told. Speeds m/s, acceleration m/s², positions world ENU m."""

    max_speed_mps: float
    max_climb_mps: float
    max_accel_mps2: float  # the driver's bound (ACCEL_HEADROOM x the mission's)
    altitude_band_m: tuple[float, float]
    fence_xy: tuple[float, float, float, float] | None  # xmin, xmax, ymin, ymax, margin applied
    pose_max_age_s: float
    lookahead_s: float

    @classmethod
    def from_mission(cls, mission: Scenario, *, lookahead_s: float) -> EnvelopeLimits:
        """The mission's limits. `lookahead_s`: how long one command may act unrefreshed (the
        watchdog's hover age)."""
        lim = mission.vehicle_limits()
        fence = mission.geofence()
        margin = mission.safety.fence_margin_m
        if fence is None:
            band, xy = NO_FENCE_BAND_M, None
        else:
            band = (fence[4] + margin, fence[5] - margin)
            xy = (fence[0] + margin, fence[1] - margin, fence[2] + margin, fence[3] - margin)
        return cls(
            max_speed_mps=lim.max_speed_mps,
            max_climb_mps=lim.max_climb_mps,
            max_accel_mps2=ACCEL_HEADROOM * lim.max_accel_mps2,
            altitude_band_m=band,
            fence_xy=xy,
            pose_max_age_s=mission.safety.mocap_hold_s,
            lookahead_s=lookahead_s,
        )


@dataclass(frozen=True)
class EnvelopeDecision:
    velocity: Vec
    """What to send, world ENU m/s (zero when refused)."""
    clamped: tuple[str, ...] = ()
    """Which limits cut the request (of CLAMP_REASONS)."""
    refused: str = ""
    """Why the request was refused ("" if not; else one of REFUSE_REASONS): hover instead."""


class DroneEnvelope:
    """The envelope of one drone; remembers the last command (and when it changed) for the rate
    limiter."""

    def __init__(self, limits: EnvelopeLimits) -> None:
        self.limits = limits
        self._last: Vec = (0.0, 0.0, 0.0)
        self._last_at: float | None = None

    def hold(self, now: float) -> None:
        """The driver sent a hover (rc 0 0 0 0) at `now`."""
        self._sent((0.0, 0.0, 0.0), now)

    def _sent(self, velocity: Vec, now: float) -> None:
        if self._last_at is None or velocity != self._last:
            self._last, self._last_at = velocity, now

    def command(
        self, now: float, want: Vec, position: Vec | None, pose_age_s: float | None
    ) -> EnvelopeDecision:
        """The velocity to send for the request `want`, given the newest pose (None: none)."""
        lim = self.limits
        if position is None or pose_age_s is None or not pose_age_s <= lim.pose_max_age_s:
            self.hold(now)
            return EnvelopeDecision((0.0, 0.0, 0.0), refused="no_pose")
        clamped: list[str] = []
        vx, vy, vz = want
        speed = math.hypot(vx, vy)
        if speed > lim.max_speed_mps:
            vx, vy = vx * lim.max_speed_mps / speed, vy * lim.max_speed_mps / speed
            clamped.append("speed")
        if abs(vz) > lim.max_climb_mps:
            vz = math.copysign(lim.max_climb_mps, vz)
            clamped.append("climb")
        dt = MAX_STEP_S if self._last_at is None else min(max(now - self._last_at, 0.0), MAX_STEP_S)
        lx, ly, lz = self._last
        dx, dy, dz = vx - lx, vy - ly, vz - lz
        step = math.sqrt(dx * dx + dy * dy + dz * dz)
        allowed = lim.max_accel_mps2 * dt
        if step > allowed:
            k = allowed / step
            vx, vy, vz = lx + dx * k, ly + dy * k, lz + dz * k
            if step - allowed > lim.max_accel_mps2 * ACCEL_JITTER_S:
                clamped.append("accel")
        horizon = lim.lookahead_s + pose_age_s
        x, y, z = position
        low, high = lim.altitude_band_m
        if vz > 0 and z + horizon * vz > high:
            vz = max(0.0, (high - z) / horizon)
            clamped.append("altitude")
        elif vz < 0 and z + horizon * vz < low:
            vz = min(0.0, (low - z) / horizon)
            clamped.append("altitude")
        if lim.fence_xy is not None and _leaves(lim.fence_xy, x, y, vx, vy, horizon):
            self.hold(now)
            return EnvelopeDecision((0.0, 0.0, 0.0), tuple(clamped), refused="fence")
        self._sent((vx, vy, vz), now)
        return EnvelopeDecision((vx, vy, vz), tuple(clamped))


def _leaves(
    fence: tuple[float, float, float, float], x: float, y: float, vx: float, vy: float, h: float
) -> bool:
    """True if (x, y) + h (vx, vy) ends outside the fence on an axis it moves outwards on."""
    xmin, xmax, ymin, ymax = fence
    px, py = x + h * vx, y + h * vy
    return (
        (px > xmax and vx > 0)
        or (px < xmin and vx < 0)
        or (py > ymax and vy > 0)
        or (py < ymin and vy < 0)
    )
