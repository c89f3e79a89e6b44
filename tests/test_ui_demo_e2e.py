"""The web UI on the real demo (fake Tellos, driver, adapter, executive), in a real browser:
the page shows every drone and target of the mission, the plots fill, and LAND ALL (confirmed in
operator mode) lands every fake Tello, as the sim backend's own truth shows."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import ui_browser as ub
from helpers.demo_harness import DemoRun

DRONES = ["tello1", "tello2", "tello3", "tello4"]
TARGETS = ["ugv1", "ugv2"]


def test_land_all_from_the_browser_lands_every_fake_tello(tmp_path):
    reason = ub.chromium_missing_reason()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    ui_port = ub.free_port()
    with DemoRun(tmp_path, duration_s=300, base_octet=131, headless=False, ui_port=ui_port) as run:
        assert run.wait_for(lambda r: r.phase() == "encircle", 60.0) is not None, run.output
        with sync_playwright() as pw:
            browser = ub.launch_browser(pw)
            ctx = browser.new_context(viewport={"width": 1400, "height": 900})
            ctx.add_init_script(ub.WIRE_HOOK_JS)
            page = ctx.new_page()
            page.goto(f"http://127.0.0.1:{ui_port}")
            names = [f"/drones/{d}" for d in DRONES] + [f"/targets/{t}/estimate" for t in TARGETS]
            ub.wait_scene(page, names, timeout_ms=30000)
            drones = sorted(n for n in ub.scene_names(page) if re.fullmatch(r"/drones/[^/]+", n))
            assert drones == [f"/drones/{d}" for d in DRONES]
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and min(ub.plots(page).values() or [0]) < 5:
                time.sleep(0.2)
            assert min(ub.plots(page).values()) >= 5, ub.plots(page)
            page.screenshot(path=str(tmp_path / "ui-demo.png"))

            page.get_by_label("Operator mode").check()
            page.get_by_role("button", name="LAND ALL").click()
            page.get_by_text("Confirm: LAND ALL").wait_for(timeout=5000)
            assert all(d.phase == "flying" for d in run.truth.drones)  # nothing sent yet
            page.get_by_role("button", name="Confirm").click()
            page.wait_for_function(
                "() => document.querySelector('#gs-ack[data-ack=\"ok\"]') !== null", timeout=10000
            )
            landed = run.wait_for(
                lambda r: all(d.phase == "grounded" and d.landings == 1 for d in r.truth.drones),
                30.0,
            )
            assert landed is not None, [(d.drone, d.phase) for d in run.truth.drones]
            browser.close()
