"""The camera panel on the real dry run (fake Tellos streaming H.264, the driver's video process,
the UI), in a real browser: the selected drone's frames arrive and change, with fps and age, and
the markers on the targets' masts are outlined and ranged on them."""

from __future__ import annotations

import itertools
import re
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import ui_browser as ub
from helpers.demo_harness import DemoRun

from groundstation import bus, keys
from groundstation import messages as m
from groundstation.scenario import scenario_source

pytestmark = pytest.mark.timeout(240)

# The camera image as the page holds it: viser's GuiImage <img> (a blob: URL of the JPEG the
# server sent) drawn onto a canvas; a coarse signature (mean grey of 8x6 blocks) to compare.
CAMERA_IMAGE_JS = r"""
() => {
  const imgs = [...document.querySelectorAll('img')].filter(
    (i) => i.src.startsWith('blob:') && i.complete && i.naturalWidth > 0);
  if (imgs.length === 0) return null;
  const img = imgs[0];
  const w = img.naturalWidth, h = img.naturalHeight;
  const c = document.createElement('canvas');
  c.width = w; c.height = h;
  const g = c.getContext('2d');
  g.drawImage(img, 0, 0);
  const px = g.getImageData(0, 0, w, h).data;
  const sig = [];
  for (let by = 0; by < 6; by++) for (let bx = 0; bx < 8; bx++) {
    let s = 0, n = 0;
    for (let y = Math.floor(by * h / 6); y < Math.floor((by + 1) * h / 6); y += 2)
      for (let x = Math.floor(bx * w / 8); x < Math.floor((bx + 1) * w / 8); x += 2) {
        const k = 4 * (y * w + x); s += px[k] + px[k + 1] + px[k + 2]; n++;
      }
    sig.push(s / (3 * n));
  }
  let green = 0;  // the marker outlines' pixels (pure green, JPEG-blurred)
  for (let k = 0; k < px.length; k += 4)
    if (px[k + 1] > 200 && px[k] < 90 && px[k + 2] < 90) green++;
  const status = document.querySelector('.gs-video');
  return {src: img.src, w, h, sig, green, status: status ? status.textContent : null};
}
"""
STATUS_RE = re.compile(r"(\S+) · (\d+) fps · age ([\d.]+) s · frame (\d+)")


def camera(page) -> dict | None:
    return page.evaluate(CAMERA_IMAGE_JS)


def status_of(shot: dict | None) -> tuple[str, int, float, int] | None:
    mt = STATUS_RE.search((shot or {}).get("status") or "")
    if mt is None:
        return None
    return mt.group(1), int(mt.group(2)), float(mt.group(3)), int(mt.group(4))


def marker_mission(path: Path) -> Path:
    """paper-experiment with an AprilTag cube on a mast at the 1 m flight height on each UGV."""
    text = scenario_source("paper-experiment")[0].decode()
    for k, tid in enumerate(("ugv1", "ugv2")):
        text, n = re.subn(
            rf'{{ id = "{tid}", position = (\[[^]]*\]) }}',
            rf'{{ id = "{tid}", position = \1, marker = {{ id = {k + 1}, size_m = 0.2 }} }}',
            text,
        )
        assert n == 1
    path.write_text(text)
    return path


def test_camera_panel_shows_the_selected_drones_live_frames(tmp_path):
    reason = ub.chromium_missing_reason()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    ui_port = ub.free_port()
    with DemoRun(
        tmp_path,
        duration_s=300,
        base_octet=188,
        headless=False,
        ui_port=ui_port,
        scenario=str(marker_mission(tmp_path / "markers.toml")),
        extra=("--video",),
    ) as run:
        seen: list[m.VideoFrame] = []
        sub = bus.subscribe(run.session, keys.video(run.fleet, "tello3"), m.VideoFrame, seen.append)
        assert run.wait_for(lambda r: r.phase() == "encircle", 90.0) is not None, run.output
        with sync_playwright() as pw:
            browser = ub.launch_browser(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(f"http://127.0.0.1:{ui_port}")
            page.get_by_role("combobox", name="Video of").click()
            page.get_by_role("option", name="tello3", exact=True).click()

            shots: list[dict] = []
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline and (
                len(shots) < 6 or not any(s["green"] for s in shots)
            ):
                shot = camera(page)
                st = status_of(shot)
                if st is not None and st[0] == "tello3":
                    if not shots or shot["src"] != shots[-1]["src"]:
                        if shot["green"] > 50 and not any(s["green"] > 50 for s in shots):
                            page.screenshot(path=str(tmp_path / "camera-markers.png"))
                        shots.append(shot)
                time.sleep(0.25)
            page.screenshot(path=str(tmp_path / "camera-panel.png"))
            browser.close()
        sub.close()
    assert len(shots) >= 6, (shots[-1:] if shots else None, run.output[-2000:])
    # the JPEGs are the bus frames (video.bus_width 320 of a 320x240 stream), not NO_VIDEO
    assert all((s["w"], s["h"]) == (320, 240) for s in shots)
    assert all(max(s["sig"]) - min(s["sig"]) > 20 for s in shots)  # sky above, ground below
    # the image changes over time: the drone flies its orbit
    changes = [
        max(abs(a - b) for a, b in zip(p["sig"], q["sig"], strict=True))
        for p, q in itertools.pairwise(shots)
    ]
    assert max(changes) > 5.0, changes
    stats = [status_of(s) for s in shots]
    frames = [st[3] for st in stats]
    assert frames == sorted(frames) and frames[-1] > frames[0], frames
    # fake Tellos render at video.fps = 10: the panel reports what the decoder hands on
    assert all(st[1] >= 3 for st in stats[1:]), stats
    assert all(st[2] < 2.0 for st in stats), stats  # the frame shown is fresh
    # the drone's camera, yaw fixed, sees its target (and the other) part of each orbit: the
    # video process found the tags, ranged them (0.5 m orbit, 2 m between the UGVs) ...
    ranged = [d for f in seen for d in f.markers]
    assert {d.id for d in ranged} >= {2}, len(seen)
    assert all(d.range_m is not None and 0.2 < d.range_m < 6.0 for d in ranged)
    # ... and the panel drew them: green outlines in some of the images the browser showed
    assert any(s["green"] > 50 for s in shots), [s["green"] for s in shots]
