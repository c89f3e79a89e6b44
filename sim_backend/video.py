"""The fake Tellos' video: render the sim world, encode H.264 with libx264, send it over UDP.

Like a real Tello after `streamon`: raw H.264 (Annex B, SPS/PPS repeated with each key frame)
in datagrams of at most 1460 bytes, every frame ending with a shorter one, from the drone's
address to the controller's video port (11111, or the one set with SDK 3.0 `port`).

`H264Encoder` and `packetize` are pure (no sockets or threads). `VideoStreamer` owns one thread
for a whole fake fleet: each frame period it renders and encodes a frame for every drone whose
stream is on (`FakeTello.video_target`) and sends it from a socket bound to the drone's IP.
"""

from __future__ import annotations

import fractions
import logging
import socket
import threading
import time
from collections.abc import Callable, Sequence

import av
import numpy as np

from drivers.tello.camera import PinholeCamera
from sim_backend.camera import Renderer, Scene
from sim_backend.fake_tello import FakeTello

log = logging.getLogger(__name__)

DATAGRAM_BYTES = 1460


class H264Encoder:
    """libx264 with zero-latency settings: no B-frames, no look-ahead, one slice per frame,
    a key frame every `gop` frames with SPS/PPS before it."""

    def __init__(self, width: int, height: int, fps: float, gop: int = 10, kbps: int = 600) -> None:
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height, ctx.pix_fmt = width, height, "yuv420p"
        rate = fractions.Fraction(fps).limit_denominator(1000)
        ctx.time_base = 1 / rate
        ctx.framerate = rate
        ctx.bit_rate = kbps * 1000
        ctx.thread_count = 1
        ctx.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "profile": "baseline",
            "x264-params": f"keyint={gop}:min-keyint={gop}:scenecut=0:bframes=0:"
            "repeat-headers=1:threads=1",
        }
        ctx.open()
        self._ctx = ctx
        self._pts = 0
        self.width, self.height = width, height

    def encode(self, rgb: np.ndarray) -> list[bytes]:
        """One RGB frame (H, W, 3 uint8) in; the access units out (one with these settings)."""
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self._pts
        self._pts += 1
        return [bytes(p) for p in self._ctx.encode(frame)]


def packetize(access_unit: bytes, size: int = DATAGRAM_BYTES) -> list[bytes]:
    """Split one frame into datagrams of `size` bytes and a shorter last one (a frame that is
    an exact multiple of `size` ends with a full one; the receiver then splits at the next
    frame's start code)."""
    return [access_unit[i : i + size] for i in range(0, len(access_unit), size)]


STAMP_BITS = 32
STAMP_ROWS_PX = 12


def stamp_frame(rgb: np.ndarray, wall_s: float) -> np.ndarray:
    """Draw `wall_s` (ms mod 2^32) as a strip of 32 black/white cells, most significant bit
    first, between a white and a black guard cell, across the frame's top STAMP_ROWS_PX rows
    (in place; returned). For the glass-to-glass bench: the browser reads it back."""
    cell = rgb.shape[1] // (STAMP_BITS + 2)
    ms = int(wall_s * 1000.0) % (1 << STAMP_BITS)
    rgb[:STAMP_ROWS_PX, :] = 128
    bits = [1] + [(ms >> (STAMP_BITS - 1 - k)) & 1 for k in range(STAMP_BITS)] + [0]
    for k, b in enumerate(bits):
        rgb[:STAMP_ROWS_PX, k * cell : (k + 1) * cell] = 255 if b else 0
    return rgb


def read_stamp(rgb: np.ndarray) -> int | None:
    """The ms stamp :func:`stamp_frame` drew (after compression), or None if the guards fail."""
    cell = rgb.shape[1] // (STAMP_BITS + 2)
    row = rgb[STAMP_ROWS_PX // 2, :, :].astype(float).mean(axis=1)
    levels = [row[k * cell + cell // 4 : (k + 1) * cell - cell // 4].mean() for k in range(34)]
    if levels[0] < 170 or levels[-1] > 85:
        return None
    ms = 0
    for v in levels[1:-1]:
        ms = (ms << 1) | int(v > 128)
    return ms


class VideoStreamer:
    """One thread streaming every fake whose video is on. `pose_of(i)` gives (position, yaw) of
    drone i; `scene_of(i)` what drone i's camera can see (the others' bodies included)."""

    def __init__(
        self,
        drones: Sequence[FakeTello],
        pose_of: Callable[[int], tuple[np.ndarray, float]],
        scene_of: Callable[[int], Scene],
        *,
        width: int = 320,
        height: int = 240,
        fps: float = 10.0,
        gop: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        stamp: bool = False,
    ) -> None:
        self.drones = list(drones)
        self.pose_of = pose_of
        self.scene_of = scene_of
        self.fps = fps
        self.stamp = stamp  # draw the render time into each frame (glass-to-glass bench)
        self.gop = gop or max(1, round(fps))  # a key frame per second
        self.camera = PinholeCamera.tello(width, height)
        self._renderer = Renderer(self.camera)
        self._encoders: dict[int, H264Encoder] = {}
        self._socks: dict[int, socket.socket] = {}
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_sent = [0] * len(self.drones)
        self.datagrams_sent = [0] * len(self.drones)
        self.cpu_s = 0.0  # thread CPU time spent rendering, encoding and sending
        self.errors = 0

    def start(self) -> VideoStreamer:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="fake-tello-video", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in self._socks.values():
            s.close()
        self._socks.clear()

    def __enter__(self) -> VideoStreamer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stream_once(self) -> int:
        """Render, encode and send one frame for every drone streaming now; returns how many."""
        n = 0
        for i, fake in enumerate(self.drones):
            target = fake.video_target
            if target is None:
                self._encoders.pop(i, None)  # a new stream starts with a key frame
                continue
            pos, yaw = self.pose_of(i)
            rendered = time.time()
            rgb = self._renderer.render(pos, yaw, self.scene_of(i))
            if self.stamp:
                stamp_frame(rgb, rendered)
            enc = self._encoders.get(i)
            if enc is None:
                enc = H264Encoder(self.camera.width, self.camera.height, self.fps, self.gop)
                self._encoders[i] = enc
            sock = self._socks.get(i)
            if sock is None:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.bind((fake.ip, 0))
                self._socks[i] = sock
            for au in enc.encode(rgb):
                for dgram in packetize(au):
                    if fake.video_drops():
                        continue
                    try:
                        sock.sendto(dgram, target)
                        self.datagrams_sent[i] += 1
                    except OSError as exc:
                        self.errors += 1
                        log.debug("%s: video send error %s", fake.ip, exc)
                self.frames_sent[i] += 1
            n += 1
        return n

    def _loop(self) -> None:
        period = 1.0 / self.fps
        next_t = self._clock()
        while not self._stop.is_set():
            c0 = time.thread_time()
            try:
                self.stream_once()
            except Exception:  # the stream must survive anything
                self.errors += 1
                log.exception("fake video loop error")
            self.cpu_s += time.thread_time() - c0
            next_t += period
            wait = next_t - self._clock()
            if wait < 0:  # fell behind: skip frames, do not burst
                next_t = self._clock()
                wait = 0.0
            self._stop.wait(wait)
