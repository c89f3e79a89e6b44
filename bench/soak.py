"""Soak: run the demo for a long time with a fault every minute; report memory growth per
process and the loop rate / loop-period p99 over the run.

Faults cycle through recoverable ones (each cleared before the next): a silent Tello for 5 s,
20 % loss + 50 ms jitter for 20 s, late replies for 20 s, a 1 s mocap dropout, garbage state
packets. Run: ./run.sh bench soak [--minutes 30]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from helpers.demo_harness import DemoRun  # noqa: E402
from machine import describe  # noqa: E402

FAULTS = [
    ("mute tello2 for 5 s", [("mute", "tello2", None)], 5.0, [("unmute", "tello2", None)]),
    (
        "20 % loss + 50 ms jitter for 20 s",
        [("loss", None, 0.2), ("jitter", None, 0.05)],
        20.0,
        [("clear", None, None)],
    ),
    ("replies 0.3 s late for 20 s", [("reply_delay", None, 0.3)], 20.0, [("clear", None, None)]),
    ("mocap dropout of tello3 for 1 s", [("mocap_dropout", "tello3", 1.0)], 1.0, []),
    ("20 garbage state packets", [("garbage_state", None, 20.0)], 1.0, []),
]


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def names(run: DemoRun) -> dict[int, str]:
    out = {}
    for pid in run.children_alive():
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        module = cmd[cmd.index(b"-m") + 1].decode() if b"-m" in cmd else str(pid)
        out[pid] = module
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--fault-every-s", type=float, default=60.0)
    args = ap.parse_args()
    print(describe())
    total_s = args.minutes * 60
    with (
        tempfile.TemporaryDirectory() as tmp,
        DemoRun(
            Path(tmp), scenario="paper-experiment-spare", duration_s=total_s, base_octet=141
        ) as run,
    ):
        if run.wait_for(lambda r: r.phase() == "encircle", 60) is None:
            print("the demo did not reach encirclement:\n", run.output[-2000:])
            return 1
        procs = names(run)
        first = {pid: rss_mb(pid) for pid in procs}
        rates, p99s, faults_done = [], [], 0
        t0 = time.monotonic()
        next_fault = t0 + args.fault_every_s / 2
        while time.monotonic() - t0 < total_s - 5 and run.phase() == "encircle":
            time.sleep(1.0)
            with run.lock:
                rates.append(run.state.loop_rate_hz)
                p99s.append(run.state.loop_p99_ms)
            if time.monotonic() >= next_fault:
                label, inject, hold, undo = FAULTS[faults_done % len(FAULTS)]
                for action, drone, value in inject:
                    run.fault(action, drone=drone, value=value)
                time.sleep(hold)
                for action, drone, value in undo:
                    run.fault(action, drone=drone, value=value)
                faults_done += 1
                print(f"  t={time.monotonic() - t0:6.0f} s  fault: {label}", flush=True)
                next_fault += args.fault_every_s
        last = {pid: rss_mb(pid) for pid in procs}
        minutes = (time.monotonic() - t0) / 60
        print(f"soak: {minutes:.1f} min of encirclement, {faults_done} faults, phase {run.phase()}")
        for pid, module in sorted(procs.items(), key=lambda kv: kv[1]):
            a, b = first.get(pid), last.get(pid)
            if a is not None and b is not None:
                print(
                    f"  {module:<26} RSS {a:7.1f} -> {b:7.1f} MB  ({(b - a) / minutes:+.2f} MB/min)"
                )
        r = np.array(rates[5:]) if len(rates) > 5 else np.array(rates)
        print(
            f"  loop rate: median {np.median(r):.2f} Hz, min {r.min():.2f} Hz; "
            f"loop period p99 (per-second windows): median {np.median(p99s):.1f} ms, "
            f"max {np.max(p99s):.1f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
