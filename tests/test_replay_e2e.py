"""End to end: `groundstation replay` of a real 20 s demo recording, watched in Chromium.

One headless demo (fake Tellos over UDP, the real driver, adapter, executive, recorder) is
recorded. While it flies, `replay --connect` to its bus is refused (a live driver and drones are
there). Then the recording is replayed on a bus of its own with the web UI: in the browser the
drones move while it plays, pause freezes them, a seek shows the recorded picture of that
instant, and speed 4 plays four times as fast. A test subscriber on the replay's bus sees only
the state the UI shows: no setpoint, command or executive input ever goes out.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from helpers import ui_browser as ub
from helpers.demo_harness import DemoRun, wait_for_identity
from mcap.reader import make_reader

from groundstation import bus, keys
from groundstation.acl import REPLAYED_STATE
from groundstation.identities import child_env

BASE_OCTET = 222  # 222-225
FLEET = "gs"
CLI = [sys.executable, "-m", "groundstation.cli"]


def _replay_argv(path: Path, *extra: str) -> list[str]:
    return [*CLI, "replay", str(path), *extra]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 20 s demo's recording, and what `replay --connect` said while the demo flew."""
    tmp = tmp_path_factory.mktemp("replay")
    with DemoRun(tmp, duration_s=20, base_octet=BASE_OCTET) as run:
        assert run.wait_for(lambda r: r.phase() == "encircle", 90.0) is not None, run.output
        viewer = run.identity("viewer")
        # The recording being written is readable (whole chunks every 0.5 s): replaying it onto
        # the live bus it comes from must be refused.
        refused = subprocess.run(
            _replay_argv(tmp / "run.mcap", "--connect", f"tcp/127.0.0.1:{run.hub}"),
            capture_output=True,
            text=True,
            timeout=60,
            env=child_env(os.environ, viewer),
        )
        report = run.finish()
    assert report is not None and report["final_phase"] == "done", run.output[-3000:]
    return {"path": tmp / "run.mcap", "refused": refused, "tmp": tmp}


def test_replay_refuses_a_bus_with_a_live_driver(recorded):
    out = recorded["refused"]
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to replay" in lines[0], out.stderr
    assert "tello_driver" in lines[0] and "drone/tello1" in lines[0], lines[0]
    with recorded["path"].open("rb") as f:  # the flight's own record: nothing of a replay
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert not any("/replay/" in t or t.endswith("alive/replay") for t in topics), topics


class _Replay:
    """`groundstation replay` as a child process, its output, and a viewer on its bus."""

    def __init__(self, path: Path, tmp: Path, *extra: str) -> None:
        self.ui_port = ub.free_port()
        creds = tmp / "replay-credentials"
        self.t0 = time.monotonic()
        argv = _replay_argv(path, "--ui-port", str(self.ui_port), "--credentials-dir", str(creds))
        self.proc = subprocess.Popen(
            [*argv, "--log-dir", str(tmp / "replay-logs"), *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.ready = threading.Event()
        threading.Thread(target=self._pump, daemon=True).start()
        viewer = wait_for_identity(creds / "viewer.env", self.proc)
        assert self.ready.wait(60), "\n".join(self.lines)
        self.t_ready = time.monotonic()
        hub = re.search(r"bus (tcp/\S+),", "\n".join(self.lines)).group(1)
        cfg = bus.BusConfig.client([hub], user=viewer.user, password=viewer.password)
        self.session = bus.open_session(cfg)
        self.keys: set[str] = set()
        self.sub = bus.subscribe_raw(self.session, keys.everything(FLEET), self._on_sample)

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if "replay ready" in line:
                self.ready.set()

    def _on_sample(self, key: str, _payload: bytes) -> None:
        self.keys.add(key)

    def close(self) -> int:
        self.sub.close()
        self.session.close()
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


def _timeline(page) -> dict[str, float]:
    return page.eval_on_selector(
        "#gs-replay",
        "e => ({position: +e.dataset.position, playing: +e.dataset.playing,"
        " speed: +e.dataset.speed, start: +e.dataset.start, duration: +e.dataset.duration})",
    )


def _wait_timeline(page, cond: str, timeout_ms: int = 10000) -> None:
    page.wait_for_function(
        f"() => {{ const e = document.querySelector('#gs-replay');"
        f" if (!e) return false; const d = e.dataset; return {cond}; }}",
        timeout=timeout_ms,
    )


def _recorded_poses(path: Path, body: str) -> list[tuple[float, tuple[float, float, float]]]:
    """(log time s, position) of every recorded pose of `body`."""
    with path.open("rb") as f:
        out = []
        for _, _, msg in make_reader(f).iter_messages(topics=[keys.pose(FLEET, body)]):
            p = json.loads(msg.data)["position"]
            out.append((msg.log_time / 1e9, (p["x"], p["y"], p["z"])))
    return out


def _encircle_window(path: Path) -> tuple[float, float]:
    """Log times (s) of the first and last recorded executive state in phase encircle."""
    with path.open("rb") as f:
        times = [
            msg.log_time / 1e9
            for _, _, msg in make_reader(f).iter_messages(topics=[keys.exec_state(FLEET)])
            if json.loads(msg.data)["phase"] == "encircle"
        ]
    return times[0], times[-1]


def test_replay_in_the_browser_plays_pauses_seeks_and_speeds_up(recorded):
    reason = ub.chromium_missing_reason()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    path, tmp = recorded["path"], recorded["tmp"]
    with path.open("rb") as f:
        first = min(msg.log_time for _, _, msg in make_reader(f).iter_messages()) / 1e9
    enc0, enc1 = _encircle_window(path)
    assert enc1 - enc0 > 15.0, (enc0, enc1)
    start = round(enc0 - first + 3.0, 1)  # a few seconds into the encirclement
    poses = _recorded_poses(path, "tello1")
    replay = _Replay(path, tmp, "--start", str(start))
    try:
        with sync_playwright() as pw:
            browser = ub.launch_browser(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            t_goto = time.monotonic()
            page.goto(f"http://127.0.0.1:{replay.ui_port}")
            ub.wait_scene(page, ["/drones/tello1"], timeout_ms=30000)
            page.wait_for_function(
                "() => { const p = window.__viserMutable.nodePoseData['/drones/tello1'];"
                " return p && p.position && Math.abs(p.position[2]) > 0.5; }",
                timeout=30000,
            )
            first_frame_s = time.monotonic() - replay.t0
            page_frame_s = time.monotonic() - t_goto
            _wait_timeline(page, "d.playing === '1'")

            # Playing: the drone orbits and the time runs at 1x.
            a, t_a, pa = _timeline(page), time.monotonic(), ub.node_position(page, "/drones/tello1")
            time.sleep(2.5)
            b, t_b, pb = _timeline(page), time.monotonic(), ub.node_position(page, "/drones/tello1")
            assert math.dist(pa, pb) > 0.2, (pa, pb)
            # The time shown is up to 0.5 s old (status 4 Hz, panels 4 Hz): a loose rate.
            assert 0.6 < (b["position"] - a["position"]) / (t_b - t_a) < 1.6, (a, b, t_b - t_a)

            # Pause: the picture freezes (and stays fresh: re-sent, no "SILENT" drone).
            page.get_by_role("button", name="Pause").click()
            _wait_timeline(page, "d.playing === '0'")
            time.sleep(0.5)
            c, pc = _timeline(page), ub.node_position(page, "/drones/tello1")
            time.sleep(2.0)
            d, pd = _timeline(page), ub.node_position(page, "/drones/tello1")
            assert c["position"] == d["position"] and math.dist(pc, pd) < 1e-6, (c, d, pc, pd)
            body = page.inner_text("body")
            assert "SILENT" not in body
            assert "executive recorded" in body and "DOWN" not in body  # not a dead executive

            # Seek (paused), back to the encirclement's start: the recorded picture of then.
            target = round(enc0 - first + 0.5, 1)
            box = page.locator("label", has_text="Time (s)").locator(
                "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
            )
            box.locator("input.mantine-NumberInput-input").fill(str(target))
            _wait_timeline(page, f"Math.abs(+d.position - {target}) < 0.051")
            at = _timeline(page)["start"] + target
            expected = [p for t, p in poses if t <= at + 1e-6][-1]
            page.wait_for_function(
                "([n, e]) => { const p = window.__viserMutable.nodePoseData[n];"
                " return p && Math.hypot(p.position[0] - e[0], p.position[1] - e[1],"
                " p.position[2] - e[2]) < 0.02; }",
                arg=["/drones/tello1", list(expected)],
                timeout=5000,
            )
            assert math.dist(ub.node_position(page, "/drones/tello1"), pd) > 0.1

            # Speed 4, play: four times as fast.
            page.get_by_label("Speed (x)").click()
            page.get_by_role("option", name="4", exact=True).click()
            _wait_timeline(page, "d.speed === '4'")
            page.get_by_role("button", name="Play").click()
            _wait_timeline(page, "d.playing === '1'")
            g, t_g = _timeline(page), time.monotonic()
            time.sleep(2.0)
            h, t_h = _timeline(page), time.monotonic()
            rate = (h["position"] - g["position"]) / (t_h - t_g)
            assert 2.5 < rate < 5.5, (g, h, rate)
            browser.close()
    finally:
        code = replay.close()
    assert code == 0, "\n".join(replay.lines)
    allowed = [zenoh.KeyExpr(f"gs/{FLEET}/{k}") for k in REPLAYED_STATE]
    allowed += [zenoh.KeyExpr(keys.replay_status(FLEET)), zenoh.KeyExpr(keys.replay_control(FLEET))]
    others = {k for k in replay.keys if not any(a.includes(zenoh.KeyExpr(k)) for a in allowed)}
    assert replay.keys and not others, others
    print(
        f"\nreplay: ready {replay.t_ready - replay.t0:.1f} s after start; first drone drawn "
        f"{first_frame_s:.1f} s after start ({page_frame_s:.1f} s after the page was opened)"
    )
