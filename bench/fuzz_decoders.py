"""Fuzz every decoder with N cases each (default 100,000): Tello state packets, mission files,
mocap frames, and the pipeline's inputs (no setpoint with a NaN may leave). Seeded; prints the
cases run, the time and any failure. Run: ./run.sh bench fuzz_decoders [--cases N]"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from helpers import fuzz  # noqa: E402
from machine import describe  # noqa: E402


def run(name: str, make, check, cases: int, rng: np.random.Generator) -> bool:
    t0 = time.perf_counter()
    for k in range(cases):
        case = make(rng)
        try:
            check(case)
        except Exception as exc:  # a contract break: report and stop
            print(f"{name}: FAILED at case {k}: {exc!r}\n  input: {case!r:.300}")
            return False
    dt = time.perf_counter() - t0
    print(f"{name:<28} {cases:>9,} cases  {dt:7.1f} s  ({cases / dt:,.0f}/s)  ok")
    return True


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    print(describe())
    import logging

    logging.disable(logging.WARNING)  # rejections are logged (rate-limited); not needed here
    warnings.simplefilter("error", RuntimeWarning)
    rng = np.random.default_rng(args.seed)
    mocap, pipe = fuzz.MocapFuzzer(), fuzz.PipelineFuzzer()
    ok = all(
        [
            run("tello state packets", fuzz.tello_packet, fuzz.check_tello_packet, args.cases, rng),
            run("mission files", fuzz.mission_text, fuzz.check_mission_text, args.cases, rng),
            run("mocap frames", mocap.frame, mocap.check, args.cases, rng),
            run("pipeline inputs (no NaN out)", pipe.case, pipe.check, args.cases, rng),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
