"""World velocity -> Tello rc stick values (`rc a b c d`, ints in -100..100). Pure."""

from __future__ import annotations

import math

import numpy as np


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
