"""AS encirclement controller (eq. 14-17), the vehicle adapter and the separation filter."""

from dataclasses import replace

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from groundstation.algorithms.encirclement import (
    EncirclementParams,
    VehicleLimits,
    acceleration_law,
    preset_shape,
    velocity_setpoint,
)
from groundstation.algorithms.safety import braking_filter, separation_filter
from sim_backend.world import DroneFleetState, double_integrator_step

PARAMS = EncirclementParams(horizon_s=0.8)


def test_attraction_alone_is_dead_beat_onto_the_preset_shape():
    # Eq. 14 on eq. 1 with exact estimates: x+ = s + t nu +- P, so eq. 15 gives zero AS error.
    pos = np.array([[3.0, -1.0, 2.0], [-2.0, 4.0, 2.0]])
    vel = np.array([[0.3, 0.1, 0.0], [-0.2, 0.5, 0.0]])
    s, nu = np.array([[0.5, 0.5]]), np.array([[0.2, -0.1]])
    f = acceleration_law(
        4.0,
        pos,
        vel,
        np.array([0, 0]),
        np.array([1.0, -1.0]),
        s,
        nu,
        np.array([True]),
        np.zeros((0, 2)),
        np.zeros(0),
        EncirclementParams(horizon_s=0.8, r_safe_m=0.01),
    )
    t = 0.8
    nxt = pos + t * vel + 0.5 * t * t * f.u
    s_next = s[0] + t * nu[0]
    shape = preset_shape(4.0, PARAMS)
    np.testing.assert_allclose(nxt[0, :2], s_next + shape, atol=1e-12)
    np.testing.assert_allclose(nxt[1, :2], s_next - shape, atol=1e-12)
    assert np.linalg.norm((nxt[0, :2] - s_next) + (nxt[1, :2] - s_next)) < 1e-12
    np.testing.assert_allclose(nxt[:, 2], 2.0, atol=1e-12)


def test_preset_shape_is_continuous_in_time():
    # P(k t_orbit) equals eq. 4's rho [sin(nu k pi), cos(nu k pi)] for every k.
    for k in range(0, 50, 7):
        expected = 0.5 * np.array([np.sin(k * np.pi / 24), np.cos(k * np.pi / 24)])
        np.testing.assert_allclose(preset_shape(k * 0.8, PARAMS), expected, atol=1e-12)


def test_repulsion_opposing_attraction_is_not_capped():
    # Obstacle between the drone and its target: repulsion points away from the target.
    p = EncirclementParams(horizon_s=0.8, eps_cap=0.001)
    pos = np.array([[0.0, 0.0, 2.0]])
    f = acceleration_law(
        0.0,
        pos,
        np.zeros((1, 3)),
        np.array([0]),
        np.array([1.0]),
        np.array([[3.0, 0.0]]),
        np.zeros((1, 2)),
        np.array([True]),
        np.array([[0.25, 0.0]]),
        np.zeros(1),
        p,
    )
    assert f.repulsive[0, 0] < 0 and not f.repulsive_capped[0]
    assert np.linalg.norm(f.repulsive[0]) > p.eps_cap
    # Obstacle behind the drone: repulsion would push it into the target, so it is capped.
    f = acceleration_law(
        0.0,
        pos,
        np.zeros((1, 3)),
        np.array([0]),
        np.array([1.0]),
        np.array([[3.0, 0.0]]),
        np.zeros((1, 2)),
        np.array([True]),
        np.array([[-0.25, 0.0]]),
        np.zeros(1),
        p,
    )
    assert f.repulsive_capped[0]
    assert np.linalg.norm(f.repulsive[0]) <= p.eps_cap + 1e-12


layouts = st.integers(min_value=0, max_value=2**32 - 1)


@given(layouts, st.floats(min_value=0.05, max_value=3.0))
def test_forces_are_finite_and_capped_forces_within_eps(seed, eps):
    rng = np.random.default_rng(seed)
    n, m, o = 8, 3, 5
    pos = np.concatenate([rng.uniform(-2, 2, (n, 2)), np.full((n, 1), 2.0)], axis=1)
    vel = rng.normal(0, 1, (n, 3))
    p = EncirclementParams(horizon_s=float(rng.uniform(0.05, 1.0)), eps_cap=eps)
    args = (
        float(rng.uniform(0, 100)),
        pos,
        vel,
        rng.integers(-1, m, n),
        rng.choice([-1.0, 1.0], n),
        rng.uniform(-2, 2, (m, 2)),
        rng.normal(0, 0.5, (m, 2)),
        rng.random(m) < 0.8,
        rng.uniform(-2, 2, (o, 2)),
        rng.uniform(0, 0.3, o),
    )
    f = acceleration_law(*args, p)
    for arr in (f.attractive, f.interaction, f.repulsive, f.u):
        assert np.all(np.isfinite(arr))
    # The cap rule of Sec. III-B, checked against the raw forces of the uncapped law.
    raw = acceleration_law(*args, replace(p, cap_forces=False))
    at, gi, gr = raw.attractive, raw.interaction, raw.repulsive
    for i in range(n):
        in_nz, re_nz = bool(np.any(gi[i] != 0)), bool(np.any(gr[i] != 0))
        in_at, re_at, re_in = gi[i] @ at[i] >= 0, gr[i] @ at[i] >= 0, gr[i] @ gi[i] >= 0
        want_in = in_nz and in_at and (re_in if re_nz else True)
        want_re = re_nz and re_at and (re_in if in_nz else True)
        assert f.interaction_capped[i] == want_in and f.repulsive_capped[i] == want_re
        for capped, got, r in (
            (want_in, f.interaction[i], gi[i]),
            (want_re, f.repulsive[i], gr[i]),
        ):
            norm = np.linalg.norm(r)
            expect = r * min(1.0, eps / norm) if capped and norm > 0 else r
            np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-15)


@given(layouts)
def test_velocity_setpoint_never_exceeds_the_limits(seed):
    rng = np.random.default_rng(seed)
    n = 6
    limits = VehicleLimits(
        max_speed_mps=float(rng.uniform(0.1, 3)),
        max_accel_mps2=float(rng.uniform(0.1, 5)),
        max_climb_mps=float(rng.uniform(0.1, 1)),
    )
    u = rng.normal(0, 50, (n, 3))
    u[rng.random((n, 3)) < 0.05] = np.nan
    prev = rng.normal(0, 2, (n, 3))
    dt = float(rng.uniform(0.01, 0.5))
    out = velocity_setpoint(u, rng.normal(0, 1, (n, 3)), prev, 0.6, dt, limits)
    assert np.all(np.isfinite(out))
    assert np.all(np.linalg.norm(out[:, :2], axis=1) <= limits.max_speed_mps + 1e-9)
    assert np.all(np.abs(out[:, 2]) <= limits.max_climb_mps + 1e-9)
    # Rows whose previous setpoint was inside the envelope change by at most a_max dt.
    inside = (np.linalg.norm(prev[:, :2], axis=1) <= limits.max_speed_mps) & (
        np.abs(prev[:, 2]) <= limits.max_climb_mps
    )
    finite = np.all(np.isfinite(u), axis=1)
    step = np.linalg.norm(out - prev, axis=1)
    assert np.all(step[inside & finite] <= limits.max_accel_mps2 * dt + 1e-9)
    assert np.all(out[~finite] == 0.0) or not (~finite).any()


@given(layouts, st.sampled_from(["velocity", "double_integrator"]))
def test_separation_filter_keeps_predicted_paths_apart(seed, model):
    rng = np.random.default_rng(seed)
    n, d_min, t = 6, 0.45, 0.8
    # Start separated by at least d_min, drones heading anywhere.
    pos = np.zeros((n, 3))
    k = 0
    while k < n:
        cand = rng.uniform(-1.5, 1.5, 2)
        if k == 0 or np.min(np.linalg.norm(pos[:k, :2] - cand, axis=1)) >= d_min:
            pos[k, :2] = cand
            k += 1
    vel = rng.normal(0, 0.5, (n, 3)) if model == "double_integrator" else np.zeros((n, 3))
    want = rng.normal(0, 1.0, (n, 3))
    out, report = separation_filter(
        pos,
        vel,
        want,
        t,
        d_min,
        np.zeros((0, 2)),
        np.zeros(0),
        0.25,
        model=model,
        substeps=1 if model == "double_integrator" else 4,
        iterations=200,
    )
    if model == "velocity":
        ends = [pos[:, :2] + s * out[:, :2] for s in np.linspace(t / 4, t, 4)]
    else:
        ends = [pos[:, :2] + t * out[:, :2]]
    assert report.unresolved_pairs == 0
    for e in ends:
        dist = np.linalg.norm(e[:, None] - e[None], axis=2) + np.eye(n) * 9
        assert dist.min() >= d_min - 1e-6
    assert np.all(np.isfinite(out))


def _path_clearances(path, obs_xy, obs_r):
    """Smallest pair separation and obstacle-surface clearance over (S, N, 3) positions."""
    n = path.shape[1]
    sep = np.linalg.norm(path[:, :, None, :2] - path[:, None, :, :2], axis=3) + np.eye(n) * 99
    clear = np.linalg.norm(path[:, :, None, :2] - obs_xy[None, None], axis=3) - obs_r
    return sep.min(), clear.min()


@given(layouts)
def test_braking_filter_keeps_double_integrator_paths_apart_step_after_step(seed):
    # Closed loop on eq. 1 with adversarial wishes (random, and straight at a neighbour or a
    # pillar): with u held over each period, every point of every path (16 a period, the
    # filter's check points; the batch sim checks 8 of them) stays clear, on every step.
    rng = np.random.default_rng(seed)
    n, t, d_drone, d_obs = 6, 0.8, 0.45, 0.25
    obs_xy = rng.uniform(-1.5, 1.5, (3, 2))
    obs_r = np.full(3, 0.15)
    pos = np.zeros((n, 3))
    k = 0
    while k < n:
        cand = rng.uniform(-2.0, 2.0, 2)
        apart = k == 0 or np.min(np.linalg.norm(pos[:k, :2] - cand, axis=1)) >= d_drone
        if apart and np.min(np.linalg.norm(obs_xy - cand, axis=1) - obs_r) >= d_obs:
            pos[k, :2] = cand
            k += 1
    fleet = DroneFleetState(position=pos, velocity=np.zeros((n, 3)))
    for _ in range(40):
        want = rng.normal(0, 1.5, (n, 3))
        aim = rng.integers(0, n + 3, n)  # a neighbour's position or a pillar's centre
        goal = np.where(aim[:, None] < n, fleet.position[np.minimum(aim, n - 1), :2], 0.0)
        goal = np.where(aim[:, None] >= n, obs_xy[np.maximum(aim - n, 0)], goal)
        charge = rng.random(n) < 0.5
        want[charge, :2] = (goal[charge] - fleet.position[charge, :2]) / t
        want[:, 2] = 0.0
        v_bar, report = braking_filter(
            fleet.position, fleet.velocity, want, t, d_drone, obs_xy, obs_r, d_obs
        )
        assert report.unresolved_pairs == 0
        u = 2.0 * (v_bar - fleet.velocity) / t
        path = double_integrator_step(fleet, u, t, 16)
        sep, clear = _path_clearances(path, obs_xy, obs_r)
        assert sep >= d_drone - 1e-6 and clear >= d_obs - 1e-6


def test_braking_filter_slides_a_drone_around_a_pillar():
    # A drone at rest asked to fly through a pillar to a point just off its axis gets there:
    # the projection turns it aside, the brake only holds it back.
    t, goal = 0.8, np.array([1.2, 0.1])
    obs_xy, obs_r = np.array([[0.0, 0.0]]), np.array([0.2])
    fleet = DroneFleetState(position=np.array([[-1.2, 0.0, 2.0]]), velocity=np.zeros((1, 3)))
    closest = np.inf
    for _ in range(30):
        want = np.zeros((1, 3))
        want[0, :2] = (goal - fleet.position[0, :2]) / t
        want[0, :2] *= min(1.0, 1.0 / np.linalg.norm(want[0, :2]))  # 1 m/s at most
        v_bar, _ = braking_filter(
            fleet.position, fleet.velocity, want, t, 0.45, obs_xy, obs_r, 0.25
        )
        path = double_integrator_step(fleet, 2.0 * (v_bar - fleet.velocity) / t, t, 16)
        closest = min(closest, _path_clearances(path, obs_xy, obs_r)[1])
    assert np.linalg.norm(fleet.position[0, :2] - goal) < 0.1
    assert closest >= 0.25 - 1e-6


@given(layouts)
def test_geofence_keeps_the_predicted_position_inside_and_flags_breaches(seed):
    from groundstation.algorithms.safety import geofence_filter

    rng = np.random.default_rng(seed)
    fence, margin, horizon = (-3.0, 3.0, -2.0, 2.0, 0.0, 3.0), 0.3, 1.0
    n = 12
    pos = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(0, 3, n)])
    v = rng.normal(0, 2, (n, 3))
    out, breach = geofence_filter(pos, v, horizon, fence, margin)
    lo = np.array([fence[0] + margin, fence[2] + margin, fence[4]])
    hi = np.array([fence[1] - margin, fence[3] - margin, fence[5] - margin])
    inside = np.all((pos >= lo) & (pos <= hi), axis=1)
    end = pos + horizon * out
    assert np.all((end[inside] >= lo - 1e-9) & (end[inside] <= hi + 1e-9))
    # Outside the shrunk fence a drone may only move back towards it, never further out.
    assert np.all(np.abs(out) <= np.abs(v) + 1e-12)
    outer = np.any(
        (pos[:, :2] < [fence[0], fence[2]]) | (pos[:, :2] > [fence[1], fence[3]]), axis=1
    )
    assert np.array_equal(breach & outer, outer)


def _forces_on(pos, target_of, targets, target_vel, obstacles, params, tau=0.0):
    n = len(pos)
    return acceleration_law(
        tau,
        np.array(pos, dtype=float),
        np.zeros((n, 3)),
        np.array(target_of),
        np.ones(n),
        np.array(targets, dtype=float).reshape(-1, 2),
        np.array(target_vel, dtype=float).reshape(-1, 2),
        np.ones(len(targets), dtype=bool),
        np.array(obstacles, dtype=float).reshape(-1, 2),
        np.zeros(len(obstacles)),
        params,
    )


RAW = EncirclementParams(horizon_s=0.8, cap_forces=False)  # gamma1 0.05, gamma2 0.005, r~ 0.2


def test_interaction_force_by_hand_eq15():
    # Two drones 0.5 m apart, no target: r-bar = r~ + dr = 0.3, window 2r~ < d <= 2 r-bar.
    # -2 gamma1 r~ p / ((2r~ - d) d^2) = -2 (0.05)(0.2)(0.5) / ((0.4 - 0.5)(0.25)) = +0.4 m/s^2.
    f = _forces_on([[0.5, 0, 2], [0, 0, 2]], [-1, -1], [], [], [], RAW)
    np.testing.assert_allclose(f.interaction, [[0.4, 0.0], [-0.4, 0.0]], atol=1e-12)
    # Outside the window: at d = 2 r~ exactly (the pole is excluded) and beyond 2 r-bar.
    for d in (0.4, 0.61):
        f = _forces_on([[d, 0, 2], [0, 0, 2]], [-1, -1], [], [], [], RAW)
        assert np.all(f.interaction == 0.0), d


def test_action_radius_grows_with_the_estimated_target_speed():
    # d = 0.65 > 2 (r~ + dr) = 0.6: no force while the target stands; with |nu| = 0.1 m/s,
    # r-bar = 0.3 + 0.8 * 0.1 = 0.38 and 2 r-bar = 0.76 > d: the force acts, of the hand value.
    pos = [[0.65, 0, 2], [0, 0, 2]]
    far = [[0.3, 50.0]]
    assert np.all(_forces_on(pos, [0, 0], far, [[0, 0]], [], RAW).interaction == 0)
    f = _forces_on(pos, [0, 0], far, [[0.1, 0]], [], RAW)
    expect = -2 * 0.05 * 0.2 * 0.65 / ((0.4 - 0.65) * 0.65**2)  # = +0.2462 m/s^2
    np.testing.assert_allclose(f.interaction[0], [expect, 0.0], rtol=1e-12)


def test_repulsive_force_by_hand_eq16():
    # Point obstacle 0.25 m east of a drone with no target: r~ = 0.2 < 0.25 <= r-bar = 0.3.
    # -gamma2 r~ p / ((r~ - d) d^2), p = (-0.25, 0): -(0.005)(0.2)(-0.25) / ((-0.05)(0.0625)).
    f = _forces_on([[0, 0, 2]], [-1], [], [], [[0.25, 0.0]], RAW)
    np.testing.assert_allclose(f.repulsive, [[-0.08, 0.0]], atol=1e-12)
    for d in (0.2, 0.31):  # at r~ (excluded) and beyond r-bar
        assert np.all(_forces_on([[0, 0, 2]], [-1], [], [], [[d, 0.0]], RAW).repulsive == 0)


def test_cap_when_both_forces_act():
    # Target far east (attraction +x). A neighbour and an obstacle west of the drone push it
    # east too: both forces within 90 deg of the attraction and of each other -> both capped.
    p = replace(RAW, cap_forces=True, eps_cap=0.01)
    pos = [[0, 0, 2], [-0.45, 0, 2]]
    f = _forces_on(pos, [0, -1], [[5.0, 0.0]], [[0, 0]], [[-0.25, 0.0]], p)
    assert f.interaction_capped[0] and f.repulsive_capped[0]
    np.testing.assert_allclose(np.linalg.norm(f.interaction[0]), 0.01, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(f.repulsive[0]), 0.01, rtol=1e-12)
    # The obstacle moved east: repulsion now opposes the attraction and the interaction, so
    # neither condition holds for either force and both keep their full size.
    f = _forces_on(pos, [0, -1], [[5.0, 0.0]], [[0, 0]], [[0.25, 0.0]], p)
    assert not f.interaction_capped[0] and not f.repulsive_capped[0]
    raw = _forces_on(pos, [0, -1], [[5.0, 0.0]], [[0, 0]], [[0.25, 0.0]], RAW)
    np.testing.assert_allclose(f.interaction[0], raw.interaction[0], rtol=1e-12)
    assert np.linalg.norm(f.interaction[0]) > 0.01


def test_no_targets_at_all_brakes_every_drone():
    # M = 0 (a mission with no target in range): no IndexError, no attraction, u only brakes.
    vel = np.array([[0.5, 0.0, 0.0], [0.0, -0.3, 0.0]])
    f = acceleration_law(
        0.0,
        np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0]]),
        vel,
        np.array([0, -1]),  # even an index past the (empty) target list
        np.ones(2),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros(0, dtype=bool),
        np.zeros((0, 2)),
        np.zeros(0),
        PARAMS,
    )
    assert np.all(f.attractive == 0)
    np.testing.assert_allclose(f.u[:, :2], -(2 / PARAMS.horizon_s) * vel[:, :2])


def test_an_orbit_lead_turns_only_its_own_pairs_shape():
    # Two pairs; the first's orbit is delta ahead (the observability aid): its drones are driven
    # as the paper's law drives them at tau + delta, the second pair's as at tau.
    pos = np.array([[0.3, 0.1, 2.0], [-0.4, 0.2, 2.0], [5.2, 0.1, 2.0], [4.6, -0.3, 2.0]])
    vel = np.array([[0.1, 0.0, 0.0], [0.0, -0.1, 0.0], [0.2, 0.1, 0.0], [0.0, 0.0, 0.0]])
    args = (
        np.array([0, 0, 1, 1]),
        np.array([1.0, -1.0, 1.0, -1.0]),
        np.array([[0.0, 0.0], [5.0, 0.0]]),
        np.array([[0.1, 0.0], [0.0, 0.2]]),
        np.array([True, True]),
        np.zeros((0, 2)),
        np.zeros(0),
        PARAMS,
    )
    tau, delta, w = 3.0, 7.0, PARAMS.omega_rad_s
    for feedforward in (False, True):
        kw = {"orbit_feedforward": feedforward}
        led = acceleration_law(
            tau, pos, vel, *args, orbit_lead_rad=np.array([w * delta] * 2 + [0.0] * 2), **kw
        )
        ahead = acceleration_law(tau + delta, pos, vel, *args, **kw)
        now = acceleration_law(tau, pos, vel, *args, **kw)
        np.testing.assert_allclose(led.u[:2], ahead.u[:2], atol=1e-12)
        np.testing.assert_allclose(led.u[2:], now.u[2:], atol=1e-12)
        assert np.abs(led.u[:2] - now.u[:2]).max() > 0.1
