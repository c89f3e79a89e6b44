"""Health: the estimator's NIS window and its chi-square band; each drone's mocap track against
its own reported velocity (virtual clocks)."""

import numpy as np
import pytest
from scipy.stats import chi2

from groundstation.algorithms.health import NisMonitor, TrackMonitor, chi2_band_per_dof


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 10, 11, 14, 40, 200])
def test_band_matches_scipys_chi_square_quantiles(dof):
    lo, hi = chi2_band_per_dof(dof)
    want = chi2.ppf([0.025, 0.975], dof) / dof
    assert lo == pytest.approx(want[0], rel=0.01)
    assert hi == pytest.approx(want[1], rel=0.01)


def test_consistent_filter_raises_no_alarm_and_a_diverging_one_does_after_two_seconds():
    rng = np.random.default_rng(3)
    mon = NisMonitor(3, window_s=2.0, alarm_after_s=2.0)
    alarms, first_alarm = [], None
    for k in range(400):  # 20 s at 20 Hz
        now = k * 0.05
        good = rng.chisquare(1)
        bad = rng.chisquare(1) * (1.0 if now < 10.0 else 25.0)  # innovations 5x too large
        shy = rng.chisquare(1) * 0.1  # a conservative filter: below the band, no alarm
        h = mon.update(now, np.array([good, bad, shy]), np.array([1, 1, 1]))
        alarms.append(h[0].alarm or h[2].alarm)
        if h[1].alarm and first_alarm is None:
            first_alarm = now
    assert not any(alarms[40:])
    assert first_alarm is not None and 12.0 <= first_alarm <= 14.5


def test_no_updates_means_no_verdict():
    mon = NisMonitor(1)
    h = mon.update(0.0, np.array([np.nan]), np.array([0]))[0]
    assert h.nis_per_dof is None and not h.alarm


def fly_circle(turn_deg: float, speed_mps: float = 0.5, seconds: float = 20.0, seed: int = 0):
    """Two drones on 1 m circles at `speed_mps`, 20 Hz ticks. Drone 0 reports its velocity as a
    Tello does (0.1 m/s steps, 10 Hz, 0.1 s late) turned by `turn_deg`; drone 1 the same but
    not turned. Mocap positions carry 1 mm noise. Returns the monitor and each tick's output."""
    rng = np.random.default_rng(seed)
    mon = TrackMonitor(2)
    outputs = []
    w = speed_mps / 1.0
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    reported = np.zeros((2, 2))
    for k in range(int(seconds * 20)):
        t = k / 20
        phase = w * t + np.array([0.0, np.pi])
        xy = np.stack([np.cos(phase), np.sin(phase)], axis=1) + rng.normal(0, 0.001, (2, 2))
        if k % 2 == 0:  # a new state packet, 0.1 s old
            late = w * (t - 0.1) + np.array([0.0, np.pi])
            v = speed_mps * np.stack([-np.sin(late), np.cos(late)], axis=1)
            v[0] = [c * v[0, 0] - s * v[0, 1], s * v[0, 0] + c * v[0, 1]]
            reported = np.round(v, 1)
        outputs.append((t, mon.update(t, xy, reported, np.array([True, True]))))
    return mon, outputs


def first_alarm(outputs, i):
    return next((t for t, out in outputs if out[i][1]), None)


def test_a_drone_whose_track_and_velocity_point_60_deg_apart_alarms_within_two_seconds():
    mon, outputs = fly_circle(60.0)
    t = first_alarm(outputs, 0)
    assert t is not None and 1.0 <= t <= 2.0, t
    angles = [out[0][0] for _, out in outputs if out[0][0] is not None]
    assert 50 < float(np.median(angles)) < 70
    assert first_alarm(outputs, 1) is None  # its neighbour reports true
    assert mon.figures()["samples"] > 0


@pytest.mark.parametrize("seed", range(5))
def test_a_true_tello_velocity_at_quarter_speed_never_alarms(seed):
    """Quantised, sampled and late as a Tello's: the honest drone stays well inside 45 deg, also
    at the slowest speed that counts; 30 deg off is not alarmed either."""
    for turn in (0.0, 30.0):
        _, outputs = fly_circle(turn, speed_mps=0.3, seed=seed)
        assert first_alarm(outputs, 0) is None and first_alarm(outputs, 1) is None
        honest = [out[1][0] for _, out in outputs if out[1][0] is not None]
        assert honest and max(honest) < 25, max(honest)


def test_hovering_or_landed_drones_give_no_angle():
    mon = TrackMonitor(1)
    for k in range(100):  # hovering: 2 cm/s, its velocity turned 180 deg
        out = mon.update(k / 20, np.array([[0.001 * k, 0.0]]), np.array([[-0.02, 0.0]]), [True])
        assert out == [(None, False)]
    for k in range(100):  # landed: not flying
        out = mon.update(5 + k / 20, np.array([[0.05 * k, 0.0]]), np.array([[-1.0, 0.0]]), [False])
        assert out == [(None, False)]
    assert mon.figures() == {"samples": 0, "p50": None, "p95": None, "max": None}
