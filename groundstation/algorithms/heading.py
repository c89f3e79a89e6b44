"""Headings: angle helpers, and turning each drone to face its target for camera ranging (the AS
control law leaves yaw free).

Pure numpy, no clocks. Headings are ENU: radians counter-clockwise from +x (east); yaw rates in
deg/s, counter-clockwise positive (the VelocitySetpoint's convention).
"""

from __future__ import annotations

import numpy as np


def wrap_deg(a: float) -> float:
    """An angle in degrees, brought within [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def heading_of_quaternion(w: float, x: float, y: float, z: float) -> float:
    """ENU heading (rad) of a body's forward (+x) axis, from its world <- body quaternion."""
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def circular_median_deg(values: list[float]) -> float:
    """The value with the least total wrapped distance to the others (deg): one outlier (a
    flipped solve, a stale sample) among several moves it not at all."""
    return min(values, key=lambda a: sum(abs(wrap_deg(b - a)) for b in values))


def face_target_yaw_rate(
    drone_xy: np.ndarray,
    heading: np.ndarray,
    target_xy: np.ndarray,
    drone_v: np.ndarray,
    target_v: np.ndarray,
    *,
    gain_per_s: float = 3.0,
    max_dps: float = 90.0,
) -> np.ndarray:
    """(N,) yaw rates (deg/s) turning drone i (xy (N, 2), heading (N,) rad) toward target_xy
    (N, 2): the bearing's own rate (feed-forward, from the relative velocity (N, 2) m/s) plus
    `gain_per_s` times the heading error, clipped to +-max_dps. NaN inputs give 0."""
    r = target_xy - drone_xy
    dist2 = np.maximum(np.sum(r * r, axis=1), 1e-6)
    bearing = np.arctan2(r[:, 1], r[:, 0])
    error = np.angle(np.exp(1j * (bearing - heading)))  # wrapped to (-pi, pi]
    rel_v = target_v - drone_v
    bearing_rate = (r[:, 0] * rel_v[:, 1] - r[:, 1] * rel_v[:, 0]) / dist2
    rate = np.degrees(bearing_rate + gain_per_s * error)
    return np.where(np.isfinite(rate), np.clip(rate, -max_dps, max_dps), 0.0)
