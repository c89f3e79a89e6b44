"""The executive's algorithmic core: CBAA -> estimator -> AS controller, one object, no I/O.

Time, data and randomness are passed in. The batch simulator (`groundstation sim`), the
hardware-in-the-loop dry run and real flights all drive this same class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from groundstation.algorithms.cbaa import NO_TARGET, CbaaParams, CbaaResult, cbaa_two_per_target
from groundstation.algorithms.dtse import MAX_POSITION_M, DtseParams, RangeFrame, TargetEstimator
from groundstation.algorithms.encirclement import (
    EncirclementParams,
    Forces,
    VehicleLimits,
    acceleration_law,
    limit_horizontal,
    preset_shape,
    velocity_setpoint,
)
from groundstation.algorithms.safety import (
    PathModel,
    SafetyReport,
    braking_filter,
    geofence_filter,
    separation_filter,
)

if TYPE_CHECKING:
    from groundstation.scenario import Scenario

# How fast a pair's circle widens to search for a lost target (m/s), at least; with the targets'
# top speed known, twice that, so the swept ring gains on a target driving straight away. It
# narrows four times as fast once a drone has seen the target.
SEARCH_WIDEN_MPS = 0.25


@dataclass
class StepOutput:
    u: np.ndarray  # (N, 3) accelerations of eq. 17 after the separation filter (m/s^2)
    velocity_setpoint: np.ndarray  # (N, 3) m/s after limits and the filter
    forces: Forces  # the paper's pseudo-forces, before the filter
    safety: SafetyReport
    fence_breach: np.ndarray  # (N,) drones outside the geofence: land them


class EncirclementPipeline:
    """Holds the assignment, the target estimates and the last setpoints of one fleet."""

    def __init__(
        self,
        n_drones: int,
        n_targets: int,
        cbaa: CbaaParams,
        dtse: DtseParams,
        control: EncirclementParams,
        limits: VehicleLimits,
        *,
        sensing_radius_m: float,
        path_model: PathModel = "double_integrator",
        lookahead_s: float = 1.0,
        separation_margin_m: float = 0.05,
        geofence: tuple[float, float, float, float, float, float] | None = None,
        fence_margin_m: float = 0.3,
        vehicle_response: tuple[float, float, float] | None = None,
        vehicle_lag_s: float = 0.0,
    ) -> None:
        self.n_drones = n_drones
        self.n_targets = n_targets
        self.cbaa_params = cbaa
        self.control = control
        self.limits = limits
        self.sensing_radius_m = sensing_radius_m
        self.path_model = path_model
        self.lookahead_s = lookahead_s  # velocity vehicles: how far ahead the filter looks
        self.margin_m = separation_margin_m
        self.geofence = geofence
        self.fence_margin_m = fence_margin_m
        self.estimator = TargetEstimator(n_targets, dtse)
        self.pairs = np.full((n_targets, 2), NO_TARGET, dtype=int)
        self.target_of = np.full(n_drones, NO_TARGET, dtype=int)
        self.role = np.zeros(n_drones)
        self.last_assignment: CbaaResult | None = None
        self.available = np.ones(n_drones, dtype=bool)
        self._last_setpoint = np.zeros((n_drones, 3))
        self.search_radius_m = np.full(n_targets, control.rho_m)  # preset circle per target
        # Phase each target's orbit is ahead of the paper's w tau (rad), and the rate it turns at
        # (rad/s): the observability aid of `step`.
        self.orbit_lead_rad = np.zeros(n_targets)
        self.orbit_rate_rad_s = np.full(n_targets, control.omega_rad_s)
        # Velocity vehicles: (lag_s, dead_time_s, gain) of their response to setpoints, as
        # `groundstation identify` measures it. Given, the controller compensates: it acts on
        # the state predicted over the dead time, leads the lag, divides by the gain and feeds
        # the orbit forward. None: the setpoint is sent as the law gives it.
        self.vehicle_response = vehicle_response
        self._last_desired = np.zeros((n_drones, 3))  # before the lead, for its rate limit
        # Velocity vehicles: the lag the separation filter predicts their paths with (the
        # [vehicle] lag_s, compensated or not): a lagging drone keeps its velocity a while.
        self.vehicle_lag_s = vehicle_lag_s

    # --- assignment -------------------------------------------------------------------------
    def assign(
        self, drone_pos: np.ndarray, frame: RangeFrame, rng: np.random.Generator
    ) -> CbaaResult:
        """Run CBAA on the mean measured ranges; drones marked unavailable take no part."""
        seen = frame.seen
        mean_range = np.full(seen.shape, np.nan)
        mean_range[seen] = frame.samples[seen].mean(axis=1)
        mean_range[~self.available] = np.nan
        pos = np.where(self.available[:, None], drone_pos, np.nan)
        result = cbaa_two_per_target(pos, mean_range, self.cbaa_params, rng)
        self.last_assignment = result
        self.pairs = result.pairs(self.n_targets)
        self.target_of = result.drone_target.copy()
        self._set_roles(drone_pos, frame)
        return result

    def reassign(
        self, drone_pos: np.ndarray, frame: RangeFrame, rng: np.random.Generator
    ) -> CbaaResult:
        """Re-auction only what broke: pairs whose two drones are still available keep them (and
        their roles); CBAA runs over the free available drones (spares, partners of a lost
        drone) and the targets left without a full pair. The others keep encircling."""
        avail = self.available
        intact = [
            j for j, (i, g) in enumerate(self.pairs) if i >= 0 and g >= 0 and avail[i] and avail[g]
        ]
        busy = np.zeros(self.n_drones, dtype=bool)
        for j in intact:
            busy[self.pairs[j]] = True
        free = np.flatnonzero(avail & ~busy)
        open_targets = np.array([j for j in range(self.n_targets) if j not in intact], dtype=int)
        seen = frame.seen
        mean_range = np.full(seen.shape, np.nan)
        mean_range[seen] = frame.samples[seen].mean(axis=1)
        sub = cbaa_two_per_target(
            drone_pos[free], mean_range[np.ix_(free, open_targets)], self.cbaa_params, rng
        )
        old_roles, old_target = self.role.copy(), self.target_of.copy()
        target_of = np.full(self.n_drones, NO_TARGET, dtype=int)
        for j in intact:
            target_of[self.pairs[j]] = j
        for k, t in enumerate(sub.drone_target):
            if t != NO_TARGET:
                target_of[free[k]] = open_targets[t]
        self.target_of = target_of
        self.pairs = np.full((self.n_targets, 2), NO_TARGET, dtype=int)
        for j in range(self.n_targets):
            holders = np.flatnonzero(target_of == j)[:2]
            self.pairs[j, : len(holders)] = holders
        self._set_roles(drone_pos, frame)
        for j in intact:  # intact pairs keep their sides of the orbit
            self.role[self.pairs[j]] = old_roles[self.pairs[j]]
        for j in open_targets:  # a drone staying on its target keeps its side; the newcomer
            i, g = self.pairs[j]  # takes the opposite one
            if i < 0 or g < 0:
                continue
            stay = [d for d in (i, g) if old_target[d] == j and old_roles[d] != 0]
            if len(stay) == 1:
                other = g if stay[0] == i else i
                self.role[stay[0]] = old_roles[stay[0]]
                self.role[other] = -old_roles[stay[0]]
        uncovered = [j for j in range(self.n_targets) if (self.pairs[j] < 0).any()]
        spares = [i for i in range(self.n_drones) if avail[i] and target_of[i] == NO_TARGET]
        result = CbaaResult(
            drone_target=target_of,
            rounds=sub.rounds,
            messages=sub.messages,
            converged=sub.converged,
            uncovered=uncovered,
            spares=spares,
            views=sub.views,
        )
        self.last_assignment = result
        return result

    def _set_roles(self, drone_pos: np.ndarray, frame: RangeFrame) -> None:
        """Drone i of each pair goes to s + P, drone g to s - P (Assumption 5, AS manner).

        Which of the two is i is free; take the one on the +P side so they do not cross over.
        """
        self.role = np.zeros(self.n_drones)
        shape = preset_shape(0.0, self.control)
        for i, g in self.pairs:
            if i < 0 or g < 0:
                continue
            if np.dot(drone_pos[i, :2] - drone_pos[g, :2], shape) < 0:
                i, g = g, i
            self.role[i], self.role[g] = 1.0, -1.0

    def set_available(self, drone: int, available: bool) -> None:
        self.available[drone] = available

    # --- one control period -----------------------------------------------------------------
    def step(
        self,
        tau_s: float,
        dt_s: float,
        drone_pos: np.ndarray,
        drone_vel: np.ndarray,
        frame: RangeFrame,
        obstacle_xy: np.ndarray,
        obstacle_radius: np.ndarray,
        *,
        sample_dt_s: float | None = None,
        data_age_s: float = 0.0,
    ) -> StepOutput:
        """Estimate every target from `frame`, then compute u and the velocity setpoint.

        sample_dt_s: time between this frame's samples and the previous frame's (the live
        system's mocap stamps); the estimator predicts over it. Default: dt_s.
        data_age_s: how old the frame's samples are now (live: mocap sample -> this step); with
        compensation the law acts on the state predicted over it plus the vehicle's dead time
        (which `identify` measured from the setpoint's sending: together, sample -> motion).

        A drone whose position or velocity is not plausible data (non-finite, beyond 100 km or
        1 km/s) takes no part in this step and gets a zero setpoint.
        """
        with np.errstate(invalid="ignore", over="ignore"):
            sane = np.all(np.abs(drone_pos) <= MAX_POSITION_M, axis=1) & np.all(
                np.abs(drone_vel) <= 1e3, axis=1
            )
        drone_pos = np.where(sane[:, None], drone_pos, 0.0)
        drone_vel = np.where(sane[:, None], drone_vel, 0.0)
        if not sane.all():
            frame = RangeFrame(
                samples=frame.samples,
                drone_xy=np.where(sane[:, None], frame.drone_xy, np.nan),
                q=frame.q,
            )
        self.estimator.step(dt_s if sample_dt_s is None else sample_dt_s, frame, self.pairs)
        est = self.estimator
        target_of = np.where(self.available & sane, self.target_of, NO_TARGET)
        # A lost track is searched for: its pair sweeps where the target can be (the predicted
        # estimate) on a circle as wide as the position std, up to r2; once one drone has seen
        # it (the estimator moved the area to that drone), the pair closes in on the sighting.
        lost = est.lost
        target_xy, spread = est.search_area()
        target_v = np.where(lost[:, None], 0.0, est.eta[:, 2:])
        sweep = lost & ~(est.sighted_s <= est.params.lost_after_s)
        rho = self.control.rho_m
        want_r = np.where(sweep, np.clip(spread, rho, self.sensing_radius_m), rho)
        # The circle widens and narrows at a bounded rate: a jump would kick the drones.
        step_r = max(SEARCH_WIDEN_MPS, 2.0 * est.params.max_speed_mps) * dt_s
        self.search_radius_m += np.clip(want_r - self.search_radius_m, -4 * step_r, step_r)
        # Observability aid (not in the paper): a pair sees only along its baseline, so the
        # position std across it grows until the orbit turns the baseline round; an uncertain
        # target's pair turns faster (its std / excite_above_m times w, up to fastest_orbit_s).
        w = self.control.omega_rad_s
        top = max(1.0, 2.0 * np.pi / self.control.fastest_orbit_s / w)
        excess = spread / self.control.excite_above_m
        self.orbit_rate_rad_s = w * np.where(est.initialised, np.clip(excess, 1.0, top), 1.0)
        self.orbit_lead_rad += (self.orbit_rate_rad_s - w) * dt_s
        # Per drone, its pair's: circle radius, orbit lead and rate (a drone without a target
        # brakes; these do not matter for it).
        has = target_of >= 0
        tj = np.where(has, target_of, 0)
        if self.n_targets:
            shape_r = np.where(has, self.search_radius_m[tj], rho)
            lead = np.where(has, self.orbit_lead_rad[tj], 0.0)
            rate = np.where(has, self.orbit_rate_rad_s[tj], w)
        else:
            shape_r, lead, rate = np.full(self.n_drones, rho), np.zeros(self.n_drones), None
        compensate = self.path_model == "velocity" and self.vehicle_response is not None
        lag, dead, gain = self.vehicle_response if compensate else (0.0, 0.0, 1.0)
        if compensate:
            dead += data_age_s
        if compensate:  # where drones and targets will be when this setpoint takes effect
            law_pos = drone_pos + dead * drone_vel
            target_xy = target_xy + dead * target_v
        else:
            law_pos = drone_pos
        forces = acceleration_law(
            tau_s + dead,
            law_pos,
            drone_vel,
            target_of,
            self.role,
            target_xy,
            target_v,
            est.initialised,
            obstacle_xy,
            obstacle_radius,
            self.control,
            sensing_radius_m=self.sensing_radius_m,
            shape_radius_m=np.maximum(shape_r, rho),
            orbit_feedforward=compensate,
            orbit_lead_rad=lead,
            orbit_rate_rad_s=rate,
        )
        t = self.control.horizon_s
        d_drone = 2 * self.control.r_safe_m + self.margin_m
        d_obstacle = self.control.r_safe_m + self.margin_m
        if self.path_model == "double_integrator":
            # Filter the mean velocity over the period (safe along the path), then back to u.
            v_bar = drone_vel + 0.5 * dt_s * forces.u
            v_bar, safety = braking_filter(
                drone_pos,
                drone_vel,
                v_bar,
                dt_s,
                d_drone,
                obstacle_xy,
                obstacle_radius,
                d_obstacle,
                active=self.available,
            )
            u = forces.u.copy()
            u[:, :2] = (2.0 / dt_s) * (v_bar[:, :2] - drone_vel[:, :2])
            v_sp = v_bar
        else:
            prev = self._last_desired if compensate else self._last_setpoint
            v_sp = velocity_setpoint(forces.u, drone_vel, prev, t, dt_s, self.limits)
            if compensate:  # the first-order lag led by its time constant, the gain divided out
                desired, self._last_desired = v_sp, v_sp.copy()
                v_sp = (desired + lag * (desired - prev) / dt_s) / gain
            v_sp, safety = separation_filter(
                drone_pos,
                drone_vel,
                v_sp,
                max(self.lookahead_s, dt_s),
                d_drone,
                obstacle_xy,
                obstacle_radius,
                d_obstacle,
                model="velocity",
                substeps=1,
                active=self.available,
                lag_s=self.vehicle_lag_s,
            )
            v_sp = limit_horizontal(v_sp, self.limits.max_speed_mps)
            u = forces.u
        breach = np.zeros(self.n_drones, dtype=bool)
        if self.geofence is not None:
            v_sp, breach = geofence_filter(
                drone_pos, v_sp, max(self.lookahead_s, dt_s), self.geofence, self.fence_margin_m
            )
        v_sp[~self.available | ~sane] = 0.0
        self._last_setpoint = v_sp
        return StepOutput(u, v_sp, forces, safety, breach)


def build_pipeline(sc: Scenario, path_model: PathModel | None = None) -> EncirclementPipeline:
    """The pipeline a scenario (mission) asks for, geofence included: the batch sim, the executive
    and the fuzzers build it here. `path_model` None: the scenario's vehicle model; the
    executive passes "velocity" (it sends velocity setpoints to the drivers, whatever the model).
    """
    if path_model is None:
        path_model = "double_integrator" if sc.vehicle.model == "double_integrator" else "velocity"
    return EncirclementPipeline(
        len(sc.drones),
        len(sc.targets),
        sc.cbaa_params(),
        sc.dtse_params(),
        sc.encirclement_params(),
        sc.vehicle_limits(),
        sensing_radius_m=sc.sensing.r2_m,
        path_model=path_model,
        geofence=sc.geofence(),
        fence_margin_m=sc.safety.fence_margin_m,
        vehicle_response=sc.vehicle_response(),
        vehicle_lag_s=sc.vehicle.lag_s if sc.vehicle.model == "tello" else 0.0,
    )
