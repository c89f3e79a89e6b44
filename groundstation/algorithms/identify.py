"""Vehicle identification: the velocity response of a drone to velocity setpoints. Pure numpy.

Model (per horizontal axis): dv/dt = (K u(t - d) - v) / tau, with u the commanded velocity
(held between commands), v the drone's velocity, K the gain, tau the lag (time constant) and d
the dead time from the command times given to the response. `excitation` makes a safe setpoint
sequence (steps out and back, rate limited, so the drone ends where it started);
`fit_velocity_response` fits (K, tau, d) to the mocap positions of what was flown, by least
squares: K (and each segment's start position, start velocity and drift) in closed form, over a
grid of (tau, d) zoomed in around the best pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.errors import GroundStationError


class IdentificationError(GroundStationError):
    """The recorded flight cannot identify the vehicle (too short, no excitation, bad data)."""


@dataclass(frozen=True)
class VelocityFit:
    gain: float  # K: speed reached per speed commanded
    lag_s: float  # tau
    dead_time_s: float  # d, from the command times the fit was given
    rmse_m: float  # position residual of the fit
    samples: int  # measurements used

    def mission_section(self, latency_s: float = 0.0) -> str:
        """The [vehicle] lines an operator pastes into the mission file. `latency_s`: the
        measured setpoint -> rc latency when the fit's command times were the rc datagrams':
        the controller predicts over the two together (its dead_time_s)."""
        return (
            "[vehicle]  # measured by groundstation identify\n"
            f"lag_s = {self.lag_s:.3f}\n"
            f"gain = {self.gain:.3f}\n"
            "# dead_time_s is what the controller predicts over (setpoint -> response):\n"
            f"# the drone's own dead time {self.dead_time_s:.3f} s (rc datagram -> response)\n"
            f"# + the setpoint -> rc latency measured {latency_s * 1e3:.1f} ms (bus and driver)\n"
            f"dead_time_s = {self.dead_time_s + latency_s:.3f}\n"
            "compensate = true\n"
        )


def excitation(
    amplitude_mps: float, hold_s: float, max_accel_mps2: float, dt_s: float
) -> np.ndarray:
    """(K, 2) velocity setpoints at dt_s: +x, back, -x, back, then the same on y, each a
    rate-limited step held `hold_s`, with pauses between; net displacement ~0."""
    if not (amplitude_mps > 0 and hold_s > 0 and max_accel_mps2 > 0 and dt_s > 0):
        raise IdentificationError("excitation needs positive amplitude, hold, accel and dt")
    levels = []
    for axis in (0, 1):
        for sign in (1.0, -1.0):
            v = np.zeros(2)
            v[axis] = sign * amplitude_mps
            levels += [(v, hold_s), (-v, hold_s), (np.zeros(2), hold_s)]
    out, cur = [], np.zeros(2)
    step = max_accel_mps2 * dt_s
    for want, hold in [(np.zeros(2), hold_s), *levels]:
        for _ in range(round(hold / dt_s)):
            cur = cur + np.clip(want - cur, -step, step)
            out.append(cur.copy())
    return np.array(out)


def pieces_between(
    t: np.ndarray, cuts: Sequence[tuple[float, float]], settle_s: float, min_s: float
) -> list[np.ndarray]:
    """Indices of the runs of the times t (increasing) outside every [a, b + settle_s] of
    `cuts` (where the drone did not get what was commanded), each run at least min_s long.
    Fitted as separate segments, each starts afresh: its own start velocity takes up the cut."""
    keep = np.ones(len(t), dtype=bool)
    for a, b in cuts:
        keep &= (t < a) | (t > b + settle_s)
    run = np.cumsum(np.diff(keep.astype(int), prepend=0) == 1)  # numbers the kept runs
    pieces = [np.flatnonzero(keep & (run == i)) for i in np.unique(run[keep])]
    return [i for i in pieces if t[i[-1]] - t[i[0]] >= min_s]


def _step_positions(s: np.ndarray, lag: float) -> np.ndarray:
    """Position (m) s seconds after a unit velocity step of a first-order lag from rest (0 for
    s <= 0): s - lag (1 - exp(-s / lag))."""
    s = np.maximum(s, 0.0)
    return s - lag * -np.expm1(-s / lag)


@dataclass(frozen=True)
class _Segment:
    t_meas: np.ndarray  # (N,) measurement times, s
    p: np.ndarray  # (N,) measured positions, m
    t_cmd: np.ndarray  # (J,) times the command changed (the first: the value held before)
    du: np.ndarray  # (J,) the change, m/s (the first: the value itself)


def _segment(t_cmd, u, t_meas, p) -> _Segment:
    t_cmd, u, t_meas, p = (np.asarray(x, dtype=float) for x in (t_cmd, u, t_meas, p))
    if len(t_cmd) < 2 or len(t_meas) < 2 or len(u) != len(t_cmd) or len(p) != len(t_meas):
        raise IdentificationError("a segment has fewer than two samples (or mismatched arrays)")
    if not all(np.all(np.isfinite(x)) for x in (t_cmd, u, t_meas, p)):
        raise IdentificationError("non-finite samples in the recording")
    if np.any(np.diff(t_cmd) <= 0) or np.any(np.diff(t_meas) <= 0):
        raise IdentificationError("sample times must increase")
    du = np.diff(u, prepend=0.0)
    keep = du != 0.0
    keep[0] = True
    # The first command is taken as held since long before the record (the drone hovering).
    t_changes = t_cmd[keep].copy()
    t_changes[0] = -np.inf
    return _Segment(t_meas, p, t_changes, du[keep])


def _columns(seg: _Segment, lag: float, dead: float) -> tuple[np.ndarray, np.ndarray]:
    """The model's position at seg.t_meas, split into what multiplies the gain (the response to
    the commands delayed by `dead`, from rest at t_meas[0]) and the segment's own unknowns:
    the position and velocity at t_meas[0] and a constant velocity offset (drift)."""
    t0 = seg.t_meas[0]
    s = seg.t_meas - t0
    # Changes before t0 (and the held first value) act as if they happened at t0: the
    # drone's state there is the free initial velocity (and position).
    start = np.maximum(seg.t_cmd + dead, t0)
    # (Products by einsum, not BLAS: its threads fight on a busy machine at these sizes.)
    y = np.einsum("nj,j->n", _step_positions(seg.t_meas[:, None] - start[None, :], lag), seg.du)
    decay = lag * -np.expm1(-s / lag)
    own = np.stack([np.ones_like(s), decay, s - decay], axis=1)
    return y, own


def _solve(segments: list[_Segment], lag: float, dead: float) -> tuple[float, float]:
    """Least squares over (K, per-segment start position, start velocity, drift): (sse, K)."""
    n = [len(seg.t_meas) for seg in segments]
    a = np.zeros((sum(n), 1 + 3 * len(segments)))
    b = np.concatenate([seg.p for seg in segments])
    row = 0
    for i, seg in enumerate(segments):
        y, own = _columns(seg, lag, dead)
        a[row : row + n[i], 0] = y
        a[row : row + n[i], 1 + 3 * i : 4 + 3 * i] = own
        row += n[i]
    # Normal equations, columns scaled to unit norm (the drift column grows with time).
    scale = np.sqrt(np.einsum("ni,ni->i", a, a))
    a /= np.where(scale > 0, scale, 1.0)
    x, *_ = np.linalg.lstsq(np.einsum("ni,nj->ij", a, a), np.einsum("ni,n->i", a, b))
    r = np.einsum("ni,i->n", a, x) - b
    return float(np.dot(r, r)), float(x[0] / scale[0])


def _golden(f, lo: float, hi: float, tol: float):
    """Golden-section search for the x in [lo, hi] minimising f(x)[0]: (x, f(x))."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc[0] < fd[0]:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return (c, fc) if fc[0] < fd[0] else (d, fd)


def fit_velocity_response(
    segments: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    *,
    max_dead_time_s: float = 0.4,
    lag_range_s: tuple[float, float] = (0.02, 2.0),
) -> VelocityFit:
    """Fit (K, tau, d) to segments of (t_cmd, u, t_meas, p): command times (s) and commanded
    velocity along one axis (m/s, held until the next), measurement times and measured
    position along the same axis (m). All segments share one model.

    The positions are fitted as they are (no differentiation, whose smoothing biased the dead
    time), against the model integrated exactly at the measurement instants: each command
    change is a delayed first-order step, so dead time and lag are continuous, not gridded.
    """
    segs = [_segment(*seg) for seg in segments]
    overlap = sum(
        max(0.0, min(t_cmd[-1], t_meas[-1]) - max(t_cmd[0], t_meas[0]))
        for t_cmd, _, t_meas, _ in segments
    )
    if overlap < 2.0:
        raise IdentificationError("less than 2 s of overlapping commands and measurements")
    if max(float(np.ptp(np.cumsum(s.du))) for s in segs) < 0.05:
        raise IdentificationError("the commands barely changed: nothing to identify")

    # A coarse grid, then golden-section searches: over d around the best grid point, each d
    # with the best tau found the same way around the grid's (log tau).
    lags = np.geomspace(*lag_range_s, 16)
    step = 0.02
    deads = np.arange(0.0, max_dead_time_s + 1e-9, step)
    grid = np.array([[_solve(segs, float(lag), float(d))[0] for lag in lags] for d in deads])
    i, j = np.unravel_index(int(np.argmin(grid)), grid.shape)
    ratio = (lags[1] / lags[0]) ** 2  # two grid steps: lag and dead time trade off
    lo_lag = np.log(max(lags[j] / ratio, lag_range_s[0]))
    hi_lag = np.log(min(lags[j] * ratio, lag_range_s[1]))

    def best_lag(d: float) -> tuple[float, float, float]:
        log_lag, (sse, gain) = _golden(
            lambda x: _solve(segs, float(np.exp(x)), d), lo_lag, hi_lag, 3e-4
        )
        return sse, float(np.exp(log_lag)), gain

    lo_d, hi_d = max(deads[i] - step, 0.0), min(deads[i] + step, max_dead_time_s)
    dead, (sse, lag, gain) = _golden(best_lag, lo_d, hi_d, 2e-5)
    n = sum(len(s.t_meas) for s in segs)
    return VelocityFit(float(gain), float(lag), float(dead), float(np.sqrt(sse / n)), n)
