"""A dry run with camera ranging, watched: the report, every CameraRanges against the sim's truth
(range error by distance), and the video process's CPU. Shared by the end-to-end test and
bench/camera.py."""

from __future__ import annotations

import bisect
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from helpers.demo_harness import DemoRun

from groundstation import bus, keys
from groundstation import messages as m
from groundstation.scenario import load_scenario

SCENARIO = "paper-experiment-camera"
BINS_M = {0.5: (0.25, 0.75), 1.0: (0.75, 1.5), 2.0: (1.5, 2.5), 3.0: (2.5, 3.5)}
"""True range bins (m): the own target on the 0.5 m orbit, and 1, 2, 3 m."""
_CPU_RE = re.compile(r"receiver CPU ([\d.]+) s .* marker detection CPU ([\d.]+) s")


@dataclass
class CameraRun:
    report: dict
    range_errors: dict[float, list[float]] = field(default_factory=dict)  # bin -> range - truth
    cameras: int = 0  # CameraRanges messages received
    receiver_cpu_s: float = 0.0  # the video process's receive thread: decode + camera ranging
    detection_cpu_s: float = 0.0  # of which marker detection
    streams: int = 0
    run_s: float = 0.0

    def error_table(self) -> dict[float, dict[str, float | int | None]]:
        out = {}
        for d in BINS_M:
            e = np.array(self.range_errors.get(d, []))
            out[d] = {
                "n": len(e),
                "bias_m": float(np.median(e)) if len(e) else None,
                "abs_p50_m": float(np.percentile(np.abs(e), 50)) if len(e) else None,
                "abs_p95_m": float(np.percentile(np.abs(e), 95)) if len(e) else None,
            }
        return out

    @property
    def decode_cpu_per_stream(self) -> float:
        """Decode CPU per stream as a fraction of one core."""
        return (self.receiver_cpu_s - self.detection_cpu_s) / max(self.streams, 1) / self.run_s


def run_camera_dry_run(
    tmp: Path, *, seed: int, base_octet: int, duration_s: float = 60.0
) -> CameraRun:
    sc = load_scenario(SCENARIO)
    latency = sc.sensing.camera_latency_s
    cams: list[m.CameraRanges] = []
    truths: list[tuple[float, m.SimTruth]] = []  # (sim stamp, truth)
    t0 = time.monotonic()
    with DemoRun(
        tmp,
        scenario=SCENARIO,
        duration_s=duration_s,
        base_octet=base_octet,
        extra=("--seed", str(seed)),
    ) as run:
        subs = [
            bus.subscribe(
                run.session, keys.all_camera_ranges(run.fleet), m.CameraRanges, cams.append
            ),
            bus.subscribe(
                run.session,
                keys.sim_truth(run.fleet),
                m.SimTruth,
                lambda t: truths.append((t.stamp, t)),
            ),
        ]
        report = run.finish()
        for s in subs:
            s.close()
    assert report is not None, run.output[-3000:]
    out = CameraRun(report, {d: [] for d in BINS_M}, len(cams))
    out.run_s = time.monotonic() - t0
    truths.sort(key=lambda x: x[0])
    stamps = [s for s, _ in truths]
    for c in cams:
        k = bisect.bisect_left(stamps, c.arrived - latency)  # the world when it was rendered
        if not 0 < k < len(stamps):
            continue
        truth = truths[k][1]
        drone = next((d for d in truth.drones if d.drone == c.drone), None)
        if drone is None:
            continue
        for r in c.ranges:
            tgt = next((t for t in truth.targets if t.name == r.target), None)
            if tgt is None:
                continue
            d = math.hypot(drone.position.x - tgt.position.x, drone.position.y - tgt.position.y)
            for b, (lo, hi) in BINS_M.items():
                if lo <= d < hi:
                    out.range_errors[b].append(r.range_m - d)
    log = (tmp / "logs" / "tello_video.log").read_text(errors="replace")
    for line in log.splitlines():
        mt = _CPU_RE.search(line)
        if mt:
            out.receiver_cpu_s, out.detection_cpu_s = float(mt.group(1)), float(mt.group(2))
            out.streams += 1
    return out
