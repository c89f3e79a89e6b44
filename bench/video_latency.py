"""Glass-to-glass video latency in the dry run: the fake Tello's render time -> the frame shown
in the browser's camera panel.

    .venv/bin/python bench/video_latency.py [--seconds 30] [--drone tello1]

The dry run (`demo --video`, paper-experiment, four streams at 320x240, 10 fps) with
`video.stamp_frames` on: each fake Tello draws its render time (wall ms) into the frame's top
strip (sim_backend.video.stamp_frame). The bench reads it back at three places: the driver's
arrival stamp and the bus publish stamp of each VideoFrame (from the JPEG on the bus), and in
headless Chromium, at the first animation frame after the camera panel's <img> loads a new
JPEG (the UI's own re-encoding included). Prints percentiles of each hop.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
from helpers import ui_browser as ub  # noqa: E402
from helpers.demo_harness import DemoRun  # noqa: E402

from groundstation import bus, keys  # noqa: E402
from groundstation import messages as m  # noqa: E402
from sim_backend.video import read_stamp  # noqa: E402

# In the page: on each new camera JPEG, at the next animation frame (when it is painted), read
# the stamp strip back (the same cells as read_stamp) and keep Date.now() - stamp (ms).
WATCH_JS = r"""
() => {
  window.__g2g = [];
  let last = null;
  const read = (img) => {
    const w = img.naturalWidth, h = img.naturalHeight;
    const c = document.createElement('canvas'); c.width = w; c.height = h;
    const g = c.getContext('2d'); g.drawImage(img, 0, 0);
    const row = g.getImageData(0, 6, w, 1).data;
    const cell = Math.floor(w / 34);
    const lv = [];
    for (let k = 0; k < 34; k++) {
      let s = 0, n = 0;
      const q = Math.floor(cell / 4);
      for (let x = k * cell + q; x < (k + 1) * cell - q; x++) {
        s += (row[4 * x] + row[4 * x + 1] + row[4 * x + 2]) / 3; n++;
      }
      lv.push(s / n);
    }
    if (lv[0] < 170 || lv[33] > 85) return null;
    let ms = 0;
    for (let k = 1; k < 33; k++) ms = ms * 2 + (lv[k] > 128 ? 1 : 0);
    return ms;
  };
  const tick = () => {
    const img = [...document.querySelectorAll('img')].find((i) => i.src.startsWith('blob:'));
    if (img && img.src !== last && img.complete && img.naturalWidth > 0) {
      last = img.src;
      const stamp = read(img);
      if (stamp !== null) {
        const now = Date.now() % 4294967296;
        window.__g2g.push(((now - stamp) + 4294967296) % 4294967296);
      }
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
"""


def pct(xs: list[float]) -> str:
    if not xs:
        return "no samples"
    a = np.array(xs)
    p50, p95 = np.percentile(a, [50, 95])
    return f"p50 {p50:6.1f}  p95 {p95:6.1f}  max {a.max():6.1f} ms  (n={len(a)})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--drone", default="tello1")
    ap.add_argument("--base-octet", type=int, default=198)
    args = ap.parse_args()
    reason = ub.chromium_missing_reason()
    if reason:
        print(reason)
        return 1
    from playwright.sync_api import sync_playwright

    hops: dict[str, list[float]] = {"render->arrival": [], "arrival->bus": []}
    ui_port = ub.free_port()

    def on_video(f: m.VideoFrame) -> None:
        img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
        stamp = None if img is None else read_stamp(img[:, :, ::-1])
        if stamp is None:
            return
        since = (int(f.arrived * 1000.0) - stamp) % 2**32  # ms, the strip's modulus
        hops["render->arrival"].append(float(since))
        hops["arrival->bus"].append((f.stamp - f.arrived) * 1e3)

    with tempfile.TemporaryDirectory(prefix="g2g-") as tmp:
        with DemoRun(
            Path(tmp),
            duration_s=args.seconds + 120,
            base_octet=args.base_octet,
            headless=False,
            ui_port=ui_port,
            extra=("--video",),
            overrides=("video.stamp_frames=true",),
        ) as run:
            assert run.wait_for(lambda r: r.phase() == "encircle", 90.0) is not None, run.output
            sub = bus.subscribe(
                run.session, keys.video(run.fleet, args.drone), m.VideoFrame, on_video
            )
            with sync_playwright() as pw:
                browser = ub.launch_browser(pw)
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(f"http://127.0.0.1:{ui_port}")
                page.get_by_role("combobox", name="Video of").click()
                page.get_by_role("option", name=args.drone, exact=True).click()
                page.evaluate(WATCH_JS)
                time.sleep(args.seconds)
                g2g = page.evaluate("() => window.__g2g")
                browser.close()
            sub.close()
    print(f"drone {args.drone}, four streams at 320x240 10 fps, bus 5 Hz, {args.seconds:.0f} s")
    for name, xs in hops.items():
        print(f"  {name:16s} {pct(xs)}")
    print(f"  {'glass-to-glass':16s} {pct(g2g)}   (render -> painted in Chromium)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
