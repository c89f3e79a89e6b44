"""Vehicle identification: the fit on the fake Tello's own dynamics (exact, lag, dead time)."""

import numpy as np
import pytest

from groundstation.algorithms.identify import (
    IdentificationError,
    excitation,
    fit_velocity_response,
)
from sim_backend.tello_model import Phase, TelloModel, TelloModelParams


def fly_model(params: TelloModelParams, u: np.ndarray, dt: float, mocap_hz: float = 100.0):
    """Fly the Tello model with rc from the (K, 2) setpoints; sample its position like a mocap."""
    model = TelloModel(params, position=(0.0, 0.0, 1.0))
    model._phase = Phase.FLYING  # already airborne (the takeoff is not what is identified)
    t_cmd, t_meas, pos = [], [], []
    h = 1.0 / mocap_hz
    t = 0.0
    sub = round(dt / h)
    assert abs(sub * h - dt) < 1e-9, "the mocap period must divide the command period"
    for k, (vx, vy) in enumerate(u):
        model.note_command()  # as the fake Tello does for every command it receives
        model.rc(round(vx * 100), round(vy * 100), 0, 0)
        t_cmd.append(k * dt)
        for _ in range(sub):
            model.step(h)
            t += h
            t_meas.append(t)
            pos.append(model.position[:2])
    pos = np.array(pos)
    t_meas = np.array(t_meas)
    vel = np.gradient(pos, t_meas, axis=0)
    return np.array(t_cmd), t_meas, vel, pos


@pytest.mark.parametrize(
    "lag, dead, gain", [(0.25, 0.0, 1.0), (0.4, 0.08, 1.0), (0.15, 0.12, 0.8), (0.6, 0.05, 1.1)]
)
def test_fit_recovers_the_fake_tellos_truth_within_15_percent(lag, dead, gain):
    params = TelloModelParams(tau_s=lag, dead_time_s=dead, gain=gain)
    u = excitation(0.4, 1.5, 2.0, 0.05)
    t_cmd, t_meas, vel, pos = fly_model(params, u, 0.05)
    fit = fit_velocity_response(
        [(t_cmd, u[:, 0], t_meas, vel[:, 0]), (t_cmd, u[:, 1], t_meas, vel[:, 1])]
    )
    assert fit.lag_s == pytest.approx(lag, rel=0.15)
    assert fit.gain == pytest.approx(gain, rel=0.05)
    # Dead time: within 15 % or two 10 ms mocap samples (the model applies rc on its steps).
    assert abs(fit.dead_time_s - dead) <= max(0.15 * dead, 0.02)
    assert np.max(np.abs(pos[-1])) < 0.1  # the excitation brings the drone back


def test_an_rc_takes_effect_dead_time_after_it_arrived_whatever_the_step_size():
    # A command arriving 3 ms after the model's current time, 80 ms dead time, lag 0.3 s: the
    # model splits its steps at the due instant, so stepping by 1 ms, 10 ms or 0.2 s at once
    # ends in the same state, the exact first-order response from t = 0.083 s.
    ends = []
    for h in (0.001, 0.01, 0.2):
        model = TelloModel(TelloModelParams(tau_s=0.3, dead_time_s=0.08), position=(0, 0, 1))
        model._phase = Phase.FLYING
        model.rc(50, 0, 0, 0, arrived_after_s=0.003)
        for _ in range(round(0.2 / h)):
            model.step(h)
        ends.append(np.concatenate([model.position, model.velocity]))
    v_cmd = 50 / TelloModelParams().stick_per_mps
    s = 0.2 - 0.083
    assert ends[0][3] == pytest.approx(v_cmd * (1 - np.exp(-s / 0.3)), rel=1e-9)
    assert np.allclose(ends[0], ends[1], atol=1e-12) and np.allclose(ends[0], ends[2], atol=1e-12)


def test_excitation_respects_the_acceleration_limit_and_amplitude():
    u = excitation(0.4, 1.0, 2.0, 0.05)
    assert np.max(np.abs(np.diff(u, axis=0))) <= 2.0 * 0.05 + 1e-12
    assert np.max(np.abs(u)) == pytest.approx(0.4)
    assert np.allclose(u[-1], 0.0)


def test_bad_recordings_are_refused_with_a_reason():
    t = np.arange(0, 5, 0.05)
    flat = np.zeros_like(t)
    with pytest.raises(IdentificationError, match="barely changed"):
        fit_velocity_response([(t, flat, t, flat)])
    with pytest.raises(IdentificationError, match="less than 2 s"):
        fit_velocity_response([(t[:10], np.ones(10), t[:10], np.ones(10))])
    bad = flat.copy()
    bad[3] = np.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        fit_velocity_response([(t, np.sin(t), t, bad)])
