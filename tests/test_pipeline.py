"""The executive's core (groundstation.pipeline): what it adds to the paper's parts."""

import numpy as np
import pytest

from groundstation.algorithms.dtse import RangeFrame
from groundstation.pipeline import build_pipeline
from groundstation.scenario import load_scenario
from groundstation.sensing import sense_ranges


def orbit_rate_after_steps(sets: list[str], position_std_m: float) -> float:
    """paper-sec5's pipeline, one target whose position std is held at position_std_m (no ranges
    after the assignment, the track kept from going lost): the rate (rad/s) at which its pair's
    preset shape turns, from the shape's phase over 10 steps."""
    sc = load_scenario("paper-sec5", sets)
    pipe = build_pipeline(sc)
    rng = np.random.default_rng(0)
    pos = np.array([d.position for d in sc.drones], dtype=float)
    targets = np.array([t.position for t in sc.targets], dtype=float)
    frame = RangeFrame(
        sense_ranges(pos, targets, sc.sensing.r2_m, 0.005, 10, rng), pos[:, :2], np.full(6, 0.005)
    )
    pipe.assign(pos, frame, rng)
    frame.samples[:] = np.nan
    est = pipe.estimator
    lead = []
    for k in range(10):
        est.initialised[:] = True
        est.zeta[:] = np.diag([position_std_m**2, position_std_m**2, 0.01, 0.01])
        est.since_update_s[:] = 0.0  # tracked, not lost
        no_obstacles = np.zeros((0, 2)), np.zeros(0)
        pipe.step(k * sc.dt_s, sc.dt_s, pos, np.zeros_like(pos), frame, *no_obstacles)
        lead.append(pipe.orbit_lead_rad[0])
    return sc.encirclement_params().omega_rad_s + (lead[-1] - lead[0]) / (9 * sc.dt_s)


def test_an_uncertain_targets_pair_turns_faster_up_to_the_fastest_orbit():
    sc = load_scenario("paper-sec5")
    w = sc.encirclement_params().omega_rad_s  # the paper's 38.4 s orbit
    fastest = 2 * np.pi / sc.controller.fastest_orbit_s
    # A tight estimate: the paper's rate.
    assert orbit_rate_after_steps([], 0.3) == pytest.approx(w)
    # 1 m std: twice as fast (std / excite_above_m = 0.5 m; the step's prediction adds a little
    # to the std); 5 m: capped at one turn in 8 s.
    assert orbit_rate_after_steps([], 1.0) == pytest.approx(2 * w, rel=0.02)
    assert orbit_rate_after_steps([], 5.0) == pytest.approx(fastest)
    # The aid off (fastest orbit no faster than the paper's): the paper's rate whatever the std.
    assert orbit_rate_after_steps(["controller.fastest_orbit_s=40"], 5.0) == pytest.approx(w)


def one_velocity_step(sets: list[str], data_age_s: float) -> np.ndarray:
    """paper-experiment's velocity pipeline, one step from the start layout with the drones
    moving: its (N, 3) setpoints when the frame is data_age_s old."""
    sc = load_scenario("paper-experiment", sets)
    pipe = build_pipeline(sc, path_model="velocity")
    rng = np.random.default_rng(1)
    pos = np.array([d.position for d in sc.drones], dtype=float)
    targets = np.array([t.position for t in sc.targets], dtype=float)
    q = np.full(len(pos), 0.005)
    frame = RangeFrame(sense_ranges(pos, targets, sc.sensing.r2_m, 0.005, 4, rng), pos[:, :2], q)
    pipe.assign(pos, frame, rng)
    vel = np.tile([0.2, -0.1, 0.0], (len(pos), 1))
    obstacles = np.zeros((0, 2)), np.zeros(0)
    out = pipe.step(3.0, sc.dt_s, pos, vel, frame, *obstacles, data_age_s=data_age_s)
    return out.velocity_setpoint


def test_compensation_predicts_over_the_datas_age_as_over_the_dead_time():
    # The law acts on the state the setpoint meets: mocap data 40 ms old under a 60 ms dead
    # time is the same as fresh data under 100 ms; without compensation (the paper's law) the
    # age changes nothing.
    comp = ["vehicle.compensate=true", "vehicle.lag_s=0.3"]
    aged = one_velocity_step([*comp, "vehicle.dead_time_s=0.06"], 0.04)
    fresh = one_velocity_step([*comp, "vehicle.dead_time_s=0.10"], 0.0)
    assert np.abs(aged - one_velocity_step([*comp, "vehicle.dead_time_s=0.06"], 0.0)).max() > 1e-3
    np.testing.assert_allclose(aged, fresh, atol=1e-12)
    plain = one_velocity_step([], 0.0)
    np.testing.assert_array_equal(one_velocity_step([], 0.04), plain)
