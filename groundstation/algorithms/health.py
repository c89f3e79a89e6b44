"""Health of the estimates and of the drones' own sensing. Pure, no clock.

Estimator: is each target's filter consistent with what it measures?

A consistent Kalman filter's normalised innovation squared (NIS, `TargetEstimator.nis`) is
chi-square with as many degrees of freedom as rows. Over a sliding window the pooled NIS / dof
must stay inside the two-sided 95 % band of chi2(D) / D, D the window's total dof. A window
that stays above the band for longer than `alarm_after_s` raises an alarm: the innovations are
larger than the filter believes, the estimate is diverging (or over-confident), and the operator
sees it before the drones chase it. Below the band the filter is only conservative: reported
(the value and the band), not alarmed.

Drones: does each one move where its own velocity says (`TrackMonitor`)? The driver turns the
Tello's velocity into the world frame, and world setpoints into sticks, by the Tello's yaw
aligned with the mocap heading; a rigid body whose x axis is not the drone's forward turns both
by the same angle, which no check on the ground can see. In flight it shows: the mocap track
and the Tello's reported velocity point apart by that angle (so does a Tello whose own velocity
estimate has failed).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

Z_95 = 1.959963984540054  # two-sided 95 %


# chi2(k) quantiles at 2.5 % and 97.5 % for small k, where Wilson-Hilferty is poor.
_SMALL_DOF = {
    1: (0.0009820691, 5.023886),
    2: (0.05063562, 7.377759),
    3: (0.2157953, 9.348404),
    4: (0.4844186, 11.14329),
    5: (0.8312116, 12.8325),
    6: (1.237344, 14.44938),
    7: (1.689869, 16.01276),
    8: (2.179731, 17.53455),
    9: (2.700389, 19.02277),
    10: (3.246973, 20.48318),
}


def chi2_band_per_dof(dof: int) -> tuple[float, float]:
    """(lo, hi) of chi2(dof) / dof at 2.5 % and 97.5 %: exact for dof <= 10, Wilson-Hilferty
    beyond (within 1 %)."""
    if dof <= 0:
        return (math.nan, math.nan)
    if dof in _SMALL_DOF:
        lo, hi = _SMALL_DOF[dof]
        return (lo / dof, hi / dof)
    a = 2.0 / (9.0 * dof)
    lo, hi = ((max(1.0 - a + z * math.sqrt(a), 0.0)) ** 3 for z in (-Z_95, Z_95))
    return (lo, hi)


@dataclass
class TargetHealth:
    nis_per_dof: float | None  # pooled over the window; None without updates
    band: tuple[float, float] | None
    outside_s: float  # how long the window has been above the band
    alarm: bool


class NisMonitor:
    """Sliding-window NIS per target; feed it each tick's (now, nis, dof)."""

    def __init__(self, n_targets: int, window_s: float = 2.0, alarm_after_s: float = 2.0) -> None:
        self.window_s = window_s
        self.alarm_after_s = alarm_after_s
        self._samples = [collections.deque() for _ in range(n_targets)]
        self._outside_since: list[float | None] = [None] * n_targets

    def update(self, now: float, nis: np.ndarray, dof: np.ndarray) -> list[TargetHealth]:
        out = []
        for j, window in enumerate(self._samples):
            if dof[j] > 0 and np.isfinite(nis[j]):
                window.append((now, float(nis[j]), int(dof[j])))
            while window and now - window[0][0] > self.window_s:
                window.popleft()
            total = sum(d for _, _, d in window)
            if total == 0:
                self._outside_since[j] = None
                out.append(TargetHealth(None, None, 0.0, False))
                continue
            value = sum(v for _, v, _ in window) / total
            band = chi2_band_per_dof(total)
            if value <= band[1]:
                self._outside_since[j] = None
            elif self._outside_since[j] is None:
                self._outside_since[j] = now
            since = self._outside_since[j]
            outside = 0.0 if since is None else now - since
            out.append(TargetHealth(value, band, outside, outside > self.alarm_after_s))
        return out


@dataclass(frozen=True)
class TrackParams:
    max_angle_deg: float = 45.0  # track and reported velocity further apart than this ...
    alarm_after_s: float = 1.0  # ... for this long: alarm
    window_s: float = 0.5  # the track's velocity: displacement over this long
    min_speed_mps: float = 0.25  # slower (track or velocity): no angle, the timer restarts


class TrackMonitor:
    """Per drone, the angle between its mocap track and its reported velocity; feed it each
    tick's (now, xy (N, 2) m, reported velocity (N, 2) m/s, flying (N,)), NaN where unknown."""

    def __init__(self, n_drones: int, params: TrackParams | None = None) -> None:
        self.params = params or TrackParams()
        self._track: list[collections.deque] = [collections.deque() for _ in range(n_drones)]
        self._apart_since: list[float | None] = [None] * n_drones
        self.histogram = np.zeros(181, dtype=np.int64)  # every angle measured, 1 deg bins

    def update(
        self, now: float, xy: np.ndarray, velocity: np.ndarray, flying: np.ndarray
    ) -> list[tuple[float | None, bool]]:
        """Per drone: (angle in deg or None, alarm)."""
        p = self.params
        out: list[tuple[float | None, bool]] = []
        xy_rows, v_rows = np.asarray(xy).tolist(), np.asarray(velocity).tolist()
        rows = zip(self._track, xy_rows, v_rows, flying, strict=True)
        for i, (track, (x, y), (vx, vy), up) in enumerate(rows):
            if not (up and math.isfinite(x + y + vx + vy)):
                track.clear()
                self._apart_since[i] = None
                out.append((None, False))
                continue
            track.append((now, x, y, vx, vy))
            while len(track) > 1 and now - track[1][0] >= p.window_s:
                track.popleft()  # keep one sample at least window_s old
            angle = self._angle(track)
            if angle is None or angle <= p.max_angle_deg:
                self._apart_since[i] = None
            elif self._apart_since[i] is None:
                self._apart_since[i] = now
            since = self._apart_since[i]
            if angle is not None:
                self.histogram[min(round(angle), 180)] += 1
            out.append((angle, since is not None and now - since >= p.alarm_after_s))
        return out

    def _angle(self, track: collections.deque) -> float | None:
        p = self.params
        t0, x0, y0, _, _ = track[0]
        t1, x1, y1, _, _ = track[-1]
        span = t1 - t0
        if not 0.8 * p.window_s <= span <= 2.0 * p.window_s:  # too short, or across a stall
            return None
        tx, ty = (x1 - x0) / span, (y1 - y0) / span
        vx = sum(s[3] for s in track) / len(track)
        vy = sum(s[4] for s in track) / len(track)
        if math.hypot(tx, ty) < p.min_speed_mps or math.hypot(vx, vy) < p.min_speed_mps:
            return None
        return abs(math.degrees(math.atan2(tx * vy - ty * vx, tx * vx + ty * vy)))

    def figures(self) -> dict[str, float | int | None]:
        """The angles measured so far: how many, p50, p95 and max (deg, to 1 deg)."""
        n = int(self.histogram.sum())
        if n == 0:
            return {"samples": 0, "p50": None, "p95": None, "max": None}
        cum = np.cumsum(self.histogram)
        return {
            "samples": n,
            "p50": float(np.searchsorted(cum, 0.5 * n)),
            "p95": float(np.searchsorted(cum, 0.95 * n)),
            "max": float(np.flatnonzero(self.histogram)[-1]),
        }
