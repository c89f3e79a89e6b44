"""Per-seed figures of the batch simulation for the README (issue: encirclement quality).

For each scenario and estimator it runs seeds 0..N-1 and prints, over the seeds, the median and
the worst of: steady-state AS error p95 and mean, estimation error mean, the share of steady
estimates within r2 of the truth, the longest time a track was lost, and the final estimation
error; for paper-sec5-obstacles also collisions at the sample instants and along the paths,
the smallest separation along the paths, and what did the avoiding. paper-sec5 is run again at
the paper's fixed orbit rate (the observability aid off), where tracks are lost and searched for.

Run: ./run.sh bench scenario_table [--seeds 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe

from groundstation.report import sim_report
from groundstation.scenario import load_scenario
from groundstation.sim import run_scenario

CASES = [
    ("paper-experiment", "fused", []),
    ("paper-experiment", "dtse", []),
    ("paper-sec5", "dtse", []),
    ("paper-sec5", "fused", []),
    ("paper-sec5", "dtse", ["controller.fastest_orbit_s=40"]),  # the paper's fixed orbit rate
    ("paper-sec5-obstacles", "dtse", []),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    print(describe())
    print(
        f"{'scenario':22} {'est.':6} {'AS p95 med/worst':>17} {'AS mean worst':>14} "
        f"{'est mean med':>12} {'within r2 worst':>15} {'lost s max':>10} {'final err worst':>15}"
    )
    for name, mode, sets in CASES:
        sc = load_scenario(name, [f'estimator.mode="{mode}"', *sets])
        rows, within, obstacles = [], [], []
        for seed in range(args.seeds):
            r = run_scenario(sc, seed=seed)
            rep = sim_report(r)
            steady = r.estimation_error_m[r.estimation_error_m.shape[0] // 2 :]
            err = np.nan_to_num(steady, nan=1e9)
            within.append(float(np.mean(err < sc.sensing.r2_m, axis=0).min()))
            rows.append(
                (
                    rep["as_error_m"]["p95"],
                    rep["as_error_m"]["mean"],
                    rep["estimation_error_m"]["mean"],
                    max(rep["track_lost_s"].values()),
                    float(np.nanmax(steady[-1])),
                )
            )
            obstacles.append(
                (
                    rep["collisions"],
                    rep["along_path"]["collisions"],
                    rep["along_path"]["min_separation_m"] or np.nan,
                    rep["avoidance"]["filter_interventions"],
                    rep["avoidance"]["filter_mean_correction_mps"],
                    rep["avoidance"]["interaction_steps"] + rep["avoidance"]["repulsion_steps"],
                )
            )
        a = np.array(rows, dtype=float)
        if sets:
            print(f"{name} with {' '.join(sets)}:")
        print(
            f"{name:22} {mode:6} {np.median(a[:, 0]):>8.3f}/{a[:, 0].max():<8.3f} "
            f"{a[:, 1].max():>14.3f} {np.median(a[:, 2]):>12.3f} {min(within):>15.3f} "
            f"{a[:, 3].max():>10.1f} {a[:, 4].max():>15.1f}"
        )
        if name == "paper-sec5-obstacles":
            o = np.array(obstacles, dtype=float)
            print(
                f"    collisions at samples {int(o[:, 0].sum())}, along paths {int(o[:, 1].sum())} "
                f"(per seed {int(o[:, 1].min())}-{int(o[:, 1].max())}); min separation along "
                f"paths {np.nanmin(o[:, 2]):.3f} m; filter interventions per seed "
                f"{int(np.median(o[:, 3]))} (mean correction {np.mean(o[:, 4]):.2f} m/s); "
                f"pseudo-force drone-steps per seed {int(np.median(o[:, 5]))}"
            )


if __name__ == "__main__":
    main()
