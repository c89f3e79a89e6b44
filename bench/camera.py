"""Camera ranging dry runs (paper-experiment-camera) over seeds: AS error, range error against the
sim's truth by distance, loop rate with four video streams, decode CPU per stream.

    .venv/bin/python bench/camera.py [--seeds 0 1 2] [--duration 60]

Each run is a full `groundstation demo` (~75 s). Prints one line per seed and the pooled range
error table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
from helpers.camera_run import BINS_M, run_camera_dry_run  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--base-octet", type=int, default=196)
    args = ap.parse_args()
    pooled: dict[float, list[float]] = {b: [] for b in BINS_M}
    for seed in args.seeds:
        with tempfile.TemporaryDirectory(prefix="camera-bench-") as tmp:
            run = run_camera_dry_run(
                Path(tmp), seed=seed, base_octet=args.base_octet, duration_s=args.duration
            )
        r = run.report
        for b, e in run.range_errors.items():
            pooled[b] += e
        print(
            f"seed {seed}: AS error p95 {r['as_error_m']['p95']:.3f} m (mean "
            f"{r['as_error_m']['mean']:.3f}), estimation p95 {r['estimation_error_m']['p95']:.3f}"
            f" m, loop {r['loop_rate_hz']:.2f} Hz, decode CPU "
            f"{100 * run.decode_cpu_per_stream:.2f} % of a core per stream, marker detection "
            f"{100 * run.detection_cpu_s / run.streams / run.run_s:.2f} % per stream",
            flush=True,
        )
    print("true range   n      bias m   |err| p50 m   |err| p95 m")
    for b, e in pooled.items():
        a = np.array(e)
        if len(a):
            print(
                f"{b:4.1f} m   {len(a):6d}   {np.median(a):+.4f}   {np.percentile(abs(a), 50):.4f}"
                f"        {np.percentile(abs(a), 95):.4f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
