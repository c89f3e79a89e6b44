"""Scene update rate reaching the browser, with 4, 20 and 50 drones.

For each fleet size N: a fake executive (tests/helpers/ui_fake_executive.py, its own process)
publishes ExecutiveState at 20 Hz, telemetry at 10 Hz and mocap poses at 50 Hz for N drones and
N/2 targets, all moving; ``python -m groundstation.ui`` joins it; headless chromium opens the
page with a hook that counts every decoded viser message batch the page receives (see
tests/helpers/ui_browser.py). After a warm-up, counters are reset and read again after
``--duration`` seconds. Printed per N:

- ``pose upd/s``: SetPosition messages per drone node per second that reached the page
  (median and minimum over the N drones); the aim is 20 Hz (the UI's scene rate) at N = 50;
- ``batches/s``, ``msgs/s``: websocket message batches and messages decoded by the page;
- ``page fps``: animation frames the page's main thread got to (software WebGL here; a
  saturated main thread shows as a low number);
- ``ui cpu``: CPU time of the UI process over the window, % of one core;
- ``ui scene Hz``: the UI's own render-loop rate (from its status panel).

Usage: ``./run.sh bench ui_rate [--sizes 4,20,50] [--duration 10]``. Needs /usr/bin/chromium.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from helpers import ui_browser as ub  # noqa: E402
from helpers.ui_fake_executive import drone_ids, write_mission  # noqa: E402

from bench.machine import describe  # noqa: E402

FAKE = REPO / "tests" / "helpers" / "ui_fake_executive.py"


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_one(browser, n: int, duration_s: float, tmp: Path, viewport: tuple[int, int]) -> dict:
    hub = ub.free_port()
    mission = write_mission(tmp / f"mission{n}.toml", n_drones=n, fleet="bench")
    fake = subprocess.Popen(
        [
            sys.executable,
            str(FAKE),
            "--hub-port",
            str(hub),
            "--drones",
            str(n),
            "--fleet",
            "bench",
            "--rate",
            "20",
            "--telemetry-rate",
            "10",
            "--pose-rate",
            "50",
            "--stdin",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    ui = None
    ctx = None
    try:
        assert fake.stdout is not None
        line = fake.stdout.readline()
        if '"ready"' not in line:
            raise RuntimeError(f"fake executive did not start: {line!r}")
        ui = ub.start_ui(mission, hub, ub.free_port())
        url = ui.wait_ready()
        ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
        ctx.add_init_script(ub.WIRE_HOOK_JS)
        page = ctx.new_page()
        page.goto(url)
        drones = drone_ids(n)
        ub.wait_scene(page, [f"/drones/{d}" for d in drones], timeout_ms=60000)
        time.sleep(3.0)  # warm-up: first replay, plots, panels
        cpu0 = cpu_seconds(ui.proc.pid)
        page.evaluate("() => window.__gsWire.reset()")
        t0 = time.monotonic()
        time.sleep(duration_s)
        wire = page.evaluate(
            "() => ({batches: __gsWire.batches, messages: __gsWire.messages,"
            " frames: __gsWire.frames, positions: __gsWire.positions,"
            " t: (performance.now() - __gsWire.t0) / 1000})"
        )
        elapsed = time.monotonic() - t0
        cpu = cpu_seconds(ui.proc.pid) - cpu0
        span = wire["t"] or elapsed
        rates = [wire["positions"].get(f"/drones/{d}", 0) / span for d in drones]
        text = page.locator("#gs-mission").inner_text()
        mt = re.search(r"scene (\d+) Hz", text)
        return {
            "drones": n,
            "pose_upd_per_s_median": statistics.median(rates),
            "pose_upd_per_s_min": min(rates),
            "batches_per_s": wire["batches"] / span,
            "msgs_per_s": wire["messages"] / span,
            "page_fps": wire["frames"] / span,
            "ui_cpu_pct": 100.0 * cpu / elapsed,
            "ui_scene_hz": int(mt.group(1)) if mt else None,
        }
    finally:
        if ctx is not None:
            ctx.close()
        if ui is not None:
            ui.stop()
        if fake.poll() is None:
            try:
                assert fake.stdin is not None
                fake.stdin.write("quit\n")
                fake.stdin.flush()
                fake.wait(10)
            except Exception:
                fake.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="4,20,50", help="fleet sizes, comma separated")
    ap.add_argument("--duration", type=float, default=10.0, help="measuring window, s")
    ap.add_argument("--viewport", default="1400x900", help="browser viewport WxH")
    ap.add_argument("--json", type=Path, help="also write the results as JSON")
    args = ap.parse_args()
    reason = ub.chromium_missing_reason()
    if reason:
        print(f"ui_rate: skipped: {reason}", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    w, h = (int(v) for v in args.viewport.split("x"))
    print(describe())
    print(
        f"browser: headless {ub.CHROMIUM} (software WebGL), viewport {w}x{h}; "
        f"window {args.duration:.0f} s; fake executive: state 20 Hz, telemetry 10 Hz, poses 50 Hz"
    )
    results = []
    with tempfile.TemporaryDirectory() as td, sync_playwright() as pw:
        browser = ub.launch_browser(pw)
        try:
            hdr = (
                f"{'drones':>6}  {'pose upd/s (median/min)':>24}  {'batches/s':>9}  "
                f"{'msgs/s':>7}  {'page fps':>8}  {'ui cpu':>6}  {'ui scene Hz':>11}"
            )
            print(hdr)
            for n in (int(s) for s in args.sizes.split(",")):
                r = run_one(browser, n, args.duration, Path(td), (w, h))
                results.append(r)
                print(
                    f"{r['drones']:>6}  {r['pose_upd_per_s_median']:>13.1f} / "
                    f"{r['pose_upd_per_s_min']:<8.1f}  {r['batches_per_s']:>9.1f}  "
                    f"{r['msgs_per_s']:>7.0f}  {r['page_fps']:>8.1f}  {r['ui_cpu_pct']:>5.0f}%  "
                    f"{r['ui_scene_hz'] if r['ui_scene_hz'] is not None else '?':>11}",
                    flush=True,
                )
        finally:
            browser.close()
    if args.json:
        args.json.write_text(json.dumps({"machine": describe(), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
