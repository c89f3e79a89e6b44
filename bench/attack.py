"""Issue 12's attack on the running demo: a compromised executive (its bus identity read from its
environment, as any process of the same user can) publishes well-formed setpoints asking tello1
for 50/50/20 m/s at 100 Hz for 3 s. (Without that identity the hub lets nothing in.) Prints
tello1's maximum horizontal speed and height and whether it stayed inside the geofence, on the
sim backend's ground truth, the driver's envelope counters, and the run's collisions.

Run: ./run.sh bench attack [--runs N] [--base-octet K]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
from helpers.demo_harness import DemoRun  # noqa: E402

from groundstation import bus, keys  # noqa: E402
from groundstation import messages as m  # noqa: E402
from groundstation.scenario import load_scenario  # noqa: E402


def one_run(base_octet: int, drone: str = "tello1") -> dict:
    mission = load_scenario("paper-experiment")
    fence = mission.geofence()
    with (
        tempfile.TemporaryDirectory() as tmp,
        DemoRun(Path(tmp), duration_s=30.0, base_octet=base_octet) as run,
    ):
        if run.wait_for(lambda r: r.phase() == "encircle", 90.0) is None:
            raise SystemExit(f"no encircle phase:\n{run.output}")
        time.sleep(3.0)
        with run.lock:
            start = len(run.truth_log)
        # A compromised executive: its identity, read from its environment, passes the hub.
        stolen = run.client_config(run.stolen_identity("groundstation.executive"))
        with bus.open_session(stolen) as session:
            pub = bus.Publisher(
                session, keys.setpoints(run.fleet), m.FleetSetpoints, src="executive"
            )
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                sp = m.FleetSetpoints.for_one(drone, vx=50, vy=50, vz=20, source_stamp=time.time())
                pub.put(sp)
                time.sleep(0.01)
        time.sleep(2.0)
        with run.lock:
            samples = [d for _, t in run.truth_log[start:] for d in t.drones if d.drone == drone]
            counters = getattr(run.telemetry[drone], "setpoints", None)
        report = run.finish() or {}
    return {
        "max_speed_mps": max(math.hypot(d.velocity.x, d.velocity.y) for d in samples),
        "max_height_m": max(d.position.z for d in samples),
        "left_fence": not all(
            fence[0] <= d.position.x <= fence[1]
            and fence[2] <= d.position.y <= fence[3]
            and d.position.z <= fence[5]
            for d in samples
        ),
        "collisions": report.get("collisions"),
        "min_separation_m": report.get("min_separation_m"),
        "counters": counters,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--base-octet", type=int, default=240)
    args = ap.parse_args()
    for k in range(args.runs):
        r = one_run(args.base_octet)
        print(
            f"run {k}: max speed {r['max_speed_mps']:.2f} m/s, "
            f"max height {r['max_height_m']:.2f} m, left fence {r['left_fence']}, "
            f"collisions {r['collisions']}, min separation "
            f"{r['min_separation_m']}, driver counters {r['counters']}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
