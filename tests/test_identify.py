"""Vehicle identification: the fit on the fake Tello's own dynamics (lag, dead time, gain)."""

import tomllib

import msgspec
import numpy as np
import pytest

from groundstation.algorithms.identify import (
    IdentificationError,
    VelocityFit,
    excitation,
    fit_velocity_response,
    pieces_between,
)
from groundstation.scenario import VehicleSpec
from sim_backend.tello_model import Phase, TelloModel, TelloModelParams


def fly_model(
    params: TelloModelParams,
    u: np.ndarray,
    dt: float,
    rng: np.random.Generator,
    mocap_hz: float = 50.0,
    jitter_s: float = 0.02,
    noise_m: float = 0.002,
    refused: frozenset[int] = frozenset(),
):
    """Fly the Tello model with rc from the (K, 2) setpoints, each arriving up to jitter_s after
    k dt (those numbered in `refused` replaced by a hover, as the driver's envelope does);
    sample its position like a mocap at j / mocap_hz with noise_m of white noise."""
    model = TelloModel(params, position=(0.0, 0.0, 1.0))
    model._phase = Phase.FLYING  # already airborne (the takeoff is not what is identified)
    t_cmd = np.arange(len(u)) * dt + rng.uniform(0.0, jitter_s, len(u))
    t_meas = np.arange(1, int(len(u) * dt * mocap_hz) + 1) / mocap_hz
    events = sorted(
        [(t, 0, k) for k, t in enumerate(t_cmd)] + [(t, 1, j) for j, t in enumerate(t_meas)]
    )
    pos, now = np.zeros((len(t_meas), 2)), 0.0
    for t, kind, i in events:
        model.step(t - now)
        now = t
        if kind == 0:
            model.note_command()  # as the fake Tello does for every command it receives
            vx, vy = (0.0, 0.0) if i in refused else u[i]
            model.rc(round(vx * 100), round(vy * 100), 0, 0)
        else:
            pos[i] = model.position[:2]
    return t_cmd, t_meas, pos + rng.normal(0.0, noise_m, pos.shape)


@pytest.mark.parametrize(
    "lag, dead, gain", [(0.25, 0.0, 1.0), (0.4, 0.08, 1.0), (0.15, 0.12, 0.8), (0.6, 0.033, 1.1)]
)
def test_fit_recovers_the_fake_tellos_truth_without_bias(lag, dead, gain):
    # Commands at jittered instants (no grid the fit could share), 50 Hz mocap with 2 mm
    # noise, three noise seeds: the dead time within 2.5 ms of the truth each time (the
    # velocity from central differences used to fit 5 ms short), lag and gain within 2 %.
    params = TelloModelParams(tau_s=lag, dead_time_s=dead, gain=gain)
    u = excitation(0.4, 1.5, 2.0, 0.05)
    for seed in range(3):
        t_cmd, t_meas, pos = fly_model(params, u, 0.05, np.random.default_rng(seed))
        fit = fit_velocity_response([(t_cmd, u[:, a], t_meas, pos[:, a]) for a in (0, 1)])
        assert abs(fit.dead_time_s - dead) <= 0.0025, (seed, fit)
        assert fit.lag_s == pytest.approx(lag, rel=0.02), (seed, fit)
        assert fit.gain == pytest.approx(gain, rel=0.02), (seed, fit)
        assert fit.rmse_m < 0.003  # the noise, nothing the model leaves out
    assert np.max(np.abs(pos[-1])) < 0.1  # the excitation brings the drone back


def test_a_drift_and_a_moving_start_do_not_bias_the_fit():
    # Real drones drift while they hover and are moving when the record starts: the fit has
    # a start velocity and a constant drift of its own for each axis.
    params = TelloModelParams(tau_s=0.4, dead_time_s=0.08)
    u = excitation(0.4, 1.5, 2.0, 0.05)
    t_cmd, t_meas, pos = fly_model(params, u, 0.05, np.random.default_rng(7))
    moved = pos + np.array([0.03, -0.02]) * t_meas[:, None]  # 3 / 2 cm/s of drift
    fit = fit_velocity_response([(t_cmd, u[:, a], t_meas[20:], moved[20:, a]) for a in (0, 1)])
    assert abs(fit.dead_time_s - 0.08) <= 0.0025 and fit.lag_s == pytest.approx(0.4, rel=0.02)


def test_stretches_the_driver_cut_are_left_out_and_the_rest_fits_unbiased():
    # The driver hovered the drone for three commands in two of the ramps (no fresh pose):
    # fitted as if it had flown them, the dead time is 40 ms long; with the record split around
    # the cuts (the telemetry windows they fell in), each piece starting afresh, it is not.
    params = TelloModelParams(tau_s=0.4, dead_time_s=0.08)
    u = excitation(0.4, 1.5, 2.0, 0.05)
    moving = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1))
    refused = frozenset(int(k) + j for k in moving[[3, 20]] for j in range(3))
    t_cmd, t_meas, pos = fly_model(params, u, 0.05, np.random.default_rng(3), refused=refused)
    whole = fit_velocity_response([(t_cmd, u[:, a], t_meas, pos[:, a]) for a in (0, 1)])
    assert abs(whole.dead_time_s - 0.08) > 0.02
    windows = [(t_cmd[k] - 0.06, t_cmd[k] + 0.04) for k in sorted(refused)]
    pieces = pieces_between(t_meas, windows, 0.5, 1.0)
    assert len(pieces) == 3 and all(np.all(np.diff(i) == 1) for i in pieces)
    segments = [(t_cmd, u[:, a], t_meas[i], pos[i, a]) for i in pieces for a in (0, 1)]
    fit = fit_velocity_response(segments)
    assert abs(fit.dead_time_s - 0.08) <= 0.0025 and fit.lag_s == pytest.approx(0.4, rel=0.02)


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
    with pytest.raises(IdentificationError, match="must increase"):
        fit_velocity_response([(t[::-1], np.sin(t), t, flat)])


def test_the_section_is_a_vehicle_the_mission_accepts_with_both_parts_of_the_dead_time():
    fit = VelocityFit(gain=0.97, lag_s=0.41, dead_time_s=0.08, rmse_m=0.001, samples=2000)
    section = fit.mission_section(latency_s=0.0062)
    vehicle = msgspec.convert(tomllib.loads(section)["vehicle"], VehicleSpec)
    assert (vehicle.lag_s, vehicle.gain, vehicle.compensate) == (0.41, 0.97, True)
    assert vehicle.dead_time_s == pytest.approx(0.086)  # what the controller predicts over
    assert "own dead time 0.080 s (rc datagram -> response)" in section
    assert "setpoint -> rc latency measured 6.2 ms" in section
