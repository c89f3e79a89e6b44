"""Shared plumbing for the UI tests and bench: free ports, the UI subprocess, the browser.

How a test sees the page
------------------------
- **Scene structure and poses**: viser's own end-to-end testpoints in the page,
  ``window.__viserSceneTree.getState()`` (node name → node, with the creating message and its
  props, e.g. a label's text) and ``window.__viserMutable.nodePoseData[name].position`` (the
  pose the renderer will draw). These are what the browser actually holds after decoding the
  websocket traffic, and viser exposes them on purpose for Playwright tests.
- **Plots**: ``window.__viserTestpoints.uplots[uuid].chart`` (the live uPlot instance; its
  ``data`` arrays are what is drawn, its title is in the DOM).
- **Update counts** (the bench, and "plots receive points"): :data:`WIRE_HOOK_JS`, an init
  script that wraps ``window.Worker`` so every decoded message batch viser's websocket worker
  hands to the page is counted by message type and node name in ``window.__gsWire`` (plus
  the animation frames the main thread gets to, ``frames``). It relies
  on viser's worker posting ``{type: "message_batch", messages: [...]}``; if that changes, the
  counts stay at zero and the tests using them fail loudly rather than pass.
- **GUI**: ordinary DOM (labels, buttons, the panels' ``data-*`` attributes).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]

WIRE_HOOK_JS = r"""
(() => {
  const Orig = window.Worker;
  if (!Orig || window.__gsWire) return;
  const wire = {
    batches: 0, messages: 0, byType: {}, positions: {}, guiUpdates: {}, frames: 0,
  };
  wire.reset = () => {
    wire.batches = 0; wire.messages = 0; wire.byType = {}; wire.positions = {};
    wire.guiUpdates = {}; wire.frames = 0; wire.t0 = performance.now();
  };
  wire.t0 = performance.now();
  window.__gsWire = wire;
  // Animation frames the page's main thread gets to (a busy main thread drops them).
  const frame = () => { wire.frames++; requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
  function Hooked(...args) {
    const w = new Orig(...args);
    w.addEventListener("message", (e) => {
      const d = e.data;
      if (!d || d.type !== "message_batch" || !Array.isArray(d.messages)) return;
      wire.batches++;
      for (const msg of d.messages) {
        wire.messages++;
        wire.byType[msg.type] = (wire.byType[msg.type] || 0) + 1;
        if (msg.type === "SetPositionMessage") {
          wire.positions[msg.name] = (wire.positions[msg.name] || 0) + 1;
        } else if (msg.type === "GuiUpdateMessage") {
          wire.guiUpdates[msg.uuid] = (wire.guiUpdates[msg.uuid] || 0) + 1;
        }
      }
    });
    return w;
  }
  Hooked.prototype = Orig.prototype;
  window.Worker = Hooked;
})();
"""


def chromium_missing_reason() -> str | None:
    """Why the browser tests cannot run here, or None."""
    if not os.path.exists(CHROMIUM):
        return f"{CHROMIUM} not found (install Debian's chromium; never `playwright install`)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed"
    return None


def launch_browser(pw):  # -> playwright Browser
    return pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_READY_RE = re.compile(r"ui ready: (http://\S+)")


@dataclass
class UiProcess:
    """``python -m groundstation.ui`` as a child process."""

    proc: subprocess.Popen
    url: str = ""
    lines: list[str] = field(default_factory=list)
    _ready: threading.Event = field(default_factory=threading.Event)

    def _pump(self) -> None:
        assert self.proc.stderr is not None
        for raw in self.proc.stderr:
            line = raw.rstrip("\n")
            self.lines.append(line)
            mt = _READY_RE.search(line)
            if mt and not self._ready.is_set():
                self.url = mt.group(1)
                self._ready.set()

    def wait_ready(self, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.1):
                return self.url
            if self.proc.poll() is not None:
                break
        raise RuntimeError(
            f"UI did not become ready (rc={self.proc.poll()}):\n" + "\n".join(self.lines[-30:])
        )

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, wait; returns the exit code (kills it if it does not exit)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                return -9
        return self.proc.returncode


def start_ui(mission: Path, hub_port: int, port: int, *extra: str) -> UiProcess:
    cmd = [
        sys.executable,
        "-m",
        "groundstation.ui",
        "--mission",
        str(mission),
        "--connect",
        f"tcp/127.0.0.1:{hub_port}",
        "--port",
        str(port),
        *extra,
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    ui = UiProcess(proc)
    threading.Thread(target=ui._pump, daemon=True).start()
    return ui


def wait_scene(page, names: list[str], timeout_ms: int = 20000) -> None:
    """Wait until the page's scene tree holds every name in `names`."""
    page.wait_for_function(
        """(names) => {
            const t = window.__viserSceneTree;
            if (!t) return false;
            const s = t.getState();
            return names.every((n) => s[n] !== undefined);
        }""",
        arg=names,
        timeout=timeout_ms,
    )


def scene_names(page) -> list[str]:
    return page.evaluate("() => Object.keys(window.__viserSceneTree.getState())")


def node_position(page, name: str) -> list[float] | None:
    return page.evaluate(
        "(n) => { const p = window.__viserMutable.nodePoseData[n];"
        " return p && p.position ? Array.from(p.position) : null; }",
        name,
    )


def plots(page) -> dict[str, int]:
    """Title → number of points drawn, for every uPlot chart on the page."""
    return page.evaluate(
        """() => {
            const reg = (window.__viserTestpoints || {}).uplots || {};
            const out = {};
            for (const tp of Object.values(reg)) {
                const el = tp.chart.root.querySelector('.u-title');
                out[el ? el.textContent : '?'] = tp.chart.data[0].length;
            }
            return out;
        }"""
    )


def plot_y_ranges(page) -> dict[str, list[float | None]]:
    """Title → [y min, y max] of every uPlot chart (None when uPlot's range is not finite,
    e.g. a series starting with NaN: then it draws nothing)."""
    return page.evaluate(
        """() => {
            const reg = (window.__viserTestpoints || {}).uplots || {};
            const out = {};
            for (const tp of Object.values(reg)) {
                const el = tp.chart.root.querySelector('.u-title');
                const y = tp.chart.scales.y || {};
                const f = (v) => (Number.isFinite(v) ? v : null);
                out[el ? el.textContent : '?'] = [f(y.min), f(y.max)];
            }
            return out;
        }"""
    )
