"""The camera panel: the selected drone's newest video frame, its frame rate and its age, with the
markers the driver's video process found in it drawn on (outline, id, range)."""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from groundstation import messages as m

NO_VIDEO = np.full((240, 320, 3), 40, np.uint8)
MARKER_RGB = (0, 255, 0)


def draw_markers(rgb: np.ndarray, markers: Sequence[m.MarkerDetection]) -> np.ndarray:
    """The frame with each marker's outline and "id N R m" drawn on (in place; returned); one
    label per tag id, on its largest face in view."""
    labelled: set[int] = set()
    quads = [np.round(np.array(mk.corners)).astype(np.int32) for mk in markers]
    order = sorted(range(len(quads)), key=lambda i: -abs(cv2.contourArea(quads[i])))
    for i in order:
        mk, quad = markers[i], quads[i]
        cv2.polylines(rgb, [quad], True, MARKER_RGB, 2, cv2.LINE_AA)
        if mk.id in labelled:
            continue
        labelled.add(mk.id)
        label = f"id {mk.id}" + ("" if mk.range_m is None else f" {mk.range_m:.2f} m")
        x, y = int(quad[:, 0].min()), int(quad[:, 1].min()) - 5
        cv2.putText(rgb, label, (x, max(y, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, MARKER_RGB, 1)
    return rgb


def video_status_html(frame: m.VideoFrame | None, now_wall: float) -> str:
    """One line under the image: drone, fps, age (s since arrival), losses."""
    if frame is None:
        return "<span class='gs-video'>no video</span>"
    age = max(0.0, now_wall - frame.arrived)
    return (
        f"<span class='gs-video'>{html.escape(frame.drone)} · {frame.fps:.0f} fps · "
        f"age {age:.2f} s · frame {frame.frame} · lost {frame.frames_lost} · "
        f"errors {frame.decode_errors}</span>"
    )


class VideoPanel:
    """Newest VideoFrame per drone (bus thread) and the GUI elements (render thread)."""

    def __init__(
        self, gui: Any, drone_ids: Sequence[str], clock: Callable[[], float] = time.time
    ) -> None:
        self._lock = threading.Lock()
        self._frames: dict[str, m.VideoFrame] = {}
        self._shown: tuple[str, int] | None = None
        self._clock = clock
        self.bad_jpeg = 0
        options = list(drone_ids) or ["-"]
        with gui.add_folder("Camera", order=15):
            self.drone = gui.add_dropdown("Video of", options, initial_value=options[0])
            self.image = gui.add_image(NO_VIDEO, label="camera", format="jpeg", jpeg_quality=80)
            self.status = gui.add_html(video_status_html(None, 0.0))

    def on_video(self, msg: m.VideoFrame) -> None:
        with self._lock:
            self._frames[msg.drone] = msg

    def update(self, status: bool = True) -> None:
        """Show the selected drone's frame if it is new; refresh the status line if `status`."""
        drone = str(self.drone.value)
        with self._lock:
            frame = self._frames.get(drone)
        if frame is not None and self._shown != (drone, frame.frame):
            img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                self.bad_jpeg += 1
            else:
                self.image.image = draw_markers(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), frame.markers)
                self._shown = (drone, frame.frame)
        if status:
            self.status.content = video_status_html(frame, self._clock())
