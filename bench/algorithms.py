"""Benchmark of the algorithm core (issue: algorithms + batch sim).

For N = 6, 18, 60, 200 drones (M = N/2 targets, N/8 obstacles, random layout at paper-sec5's
density, Tello-like vehicles, fused estimator, 20 Hz) it prints:
  * step: median and p99 time of one executive step (estimator + AS controller + separation
    filter) measured inside a closed-loop run, so drones and targets move as in flight,
  * auction: time of one full CBAA auction to convergence on the start layout, with its rounds,
the wall time of `paper-sec5` for 300 steps, and the DTSE predict + update of M targets done
batched (groundstation.algorithms.dtse) against filterpy's functions one target at a time (the
tests check both give the same numbers). Run: ./run.sh bench algorithms
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe

from groundstation.algorithms.cbaa import cbaa_two_per_target
from groundstation.pipeline import EncirclementPipeline, build_pipeline
from groundstation.scenario import Scenario, load_scenario, parse_scenario
from groundstation.sim import run_scenario


class TimedPipeline(EncirclementPipeline):
    """The real pipeline, with the time of every step recorded."""

    def __init__(self, base: EncirclementPipeline) -> None:
        self.__dict__.update(base.__dict__)
        self.step_s: list[float] = []

    def step(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = super().step(*args, **kwargs)
        self.step_s.append(time.perf_counter() - t0)
        return out


def generated(n: int) -> Scenario:
    rng = np.random.default_rng(n)
    side = 3.0 * np.sqrt(n)
    drones = ",\n".join(
        f'{{ id = "d{i}", position = [{x:.3f}, {y:.3f}, 1.0] }}'
        for i, (x, y) in enumerate(rng.uniform(0, side, (n, 2)))
    )
    targets = ",\n".join(
        f'{{ id = "t{j}", position = [{x:.3f}, {y:.3f}] }}'
        for j, (x, y) in enumerate(rng.uniform(0, side, (n // 2, 2)))
    )
    obstacles = ",\n".join(
        f'{{ id = "o{k}", position = [{x:.3f}, {y:.3f}], radius = 0.2 }}'
        for k, (x, y) in enumerate(rng.uniform(0, side, (max(n // 8, 1), 2)))
    )
    return parse_scenario(f"""
name = "bench-{n}"
dt_s = 0.05
drones = [{drones}]
targets = [{targets}]
obstacles = [{obstacles}]
[target_model]
accel_variance = 0.05
speed_limit_mps = 0.3
arena = [0.0, {side:.3f}, 0.0, {side:.3f}]
[sensing]
range_variance = 0.005
r2_m = 6.0
r1_m = 12.0
[estimator]
mode = "fused"
[controller]
horizon_s = 0.6
orbit_sample_s = 0.142857
altitude_m = 1.0
[vehicle]
model = "tello"
""")


def main() -> None:
    print(describe())
    print(
        f"{'N':>5} {'M':>4} {'step median (ms)':>17} {'step p99 (ms)':>14} "
        f"{'auction (ms)':>13} {'rounds':>7}"
    )
    for n in (6, 18, 60, 200):
        sc = generated(n)
        pipe = TimedPipeline(build_pipeline(sc))
        run_scenario(sc, seed=0, steps=200 if n < 200 else 100, pipeline=pipe)
        steady = np.array(pipe.step_s[len(pipe.step_s) // 4 :])

        pos = np.array([d.position for d in sc.drones])
        tgt = np.array([t.position for t in sc.targets])
        ranges = np.linalg.norm(pos[:, None, :2] - tgt[None], axis=2)
        t0 = time.perf_counter()
        res = cbaa_two_per_target(pos, ranges, sc.cbaa_params(), np.random.default_rng(1))
        auction = time.perf_counter() - t0
        flag = "" if res.converged else "  (not converged)"
        print(
            f"{n:>5} {n // 2:>4} {np.median(steady) * 1e3:>17.3f} "
            f"{np.percentile(steady, 99) * 1e3:>14.3f} {auction * 1e3:>13.1f} {res.rounds:>7}{flag}"
        )
    sc = load_scenario("paper-sec5")
    t0 = time.perf_counter()
    run_scenario(sc, seed=0, steps=300)
    print(f"paper-sec5, 300 steps: {time.perf_counter() - t0:.2f} s wall")
    kalman_batched_vs_filterpy()


def kalman_batched_vs_filterpy() -> None:
    from filterpy.kalman import predict as fp_predict
    from filterpy.kalman import update as fp_update

    from groundstation.algorithms.dtse import predict, transition, update_scalar

    def batched(eta, zeta, c, theta, ups, a2, q) -> None:
        e, z = predict(eta, zeta, 0.05, 0.05)
        update_scalar(e, z, c, theta, np.zeros(len(theta)), ups)

    def looped(eta, zeta, c, theta, ups, a2, q) -> None:
        for j in range(len(theta)):
            x, p = fp_predict(eta[j], zeta[j], a2, q)
            fp_update(x, p, theta[j], ups[j], H=c[j][None])

    rng = np.random.default_rng(0)
    print(f"{'M':>5} {'DTSE batched (us)':>18} {'filterpy per target (us)':>25}")
    for m in (3, 9, 30, 100):
        a = rng.normal(size=(m, 4, 4))
        a2, b2 = transition(0.05)
        args = (
            rng.normal(size=(m, 4)),
            a @ np.swapaxes(a, 1, 2) + np.eye(4),
            rng.normal(size=(m, 4)),
            rng.normal(size=m),
            np.full(m, 0.1),
            a2,
            0.05 * (b2 @ b2.T),
        )
        times = []
        for fn in (batched, looped):
            best = np.inf
            for _ in range(5):
                t0 = time.perf_counter()
                for _ in range(100):
                    fn(*args)
                best = min(best, (time.perf_counter() - t0) / 100)
            times.append(best * 1e6)
        print(f"{m:>5} {times[0]:>18.1f} {times[1]:>25.1f}")


if __name__ == "__main__":
    main()
