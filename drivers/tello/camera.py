"""The Tello's forward camera: its intrinsics, and fiducial markers found and ranged in its frames.

Pure numpy + OpenCV: no sockets, threads or clocks. Markers are AprilTag 36h11 (what the sim
draws and the mission's `[targets.marker]` names), detected with OpenCV's ``ArucoDetector`` and
ranged with ``solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` when the tag's size is known. Camera frame as
OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

TELLO_CALIBRATION_960X720: tuple[float, float, float, float] = (921.2, 919.0, 459.9, 351.2)
"""Published Tello intrinsics at 960x720: fx, fy, cx, cy (px)."""
AXIS_BEHIND_TAG = 0.625
"""How far the mast's axis is behind a tag, in tag sizes: the tag (with a white border of one
cell, 10/8 of its size) on each face of a cube centred on the mast, as the sim draws it."""
CORNER_SIGMA_PX = 0.5
"""Corner noise the range variance assumes: sigma(range) = range * CORNER_SIGMA_PX / side_px
(on the sim's frames at 320x240 through H.264, 0.8-3 m: RMS 0.6 sigma, worst 2 sigma)."""


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics (px) of an undistorted pinhole camera."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def tello(cls, width: int = 960, height: int = 720) -> PinholeCamera:
        """The Tello calibration scaled from 960x720 to width x height."""
        fx, fy, cx, cy = TELLO_CALIBRATION_960X720
        sx, sy = width / 960.0, height / 720.0
        return cls(width, height, fx * sx, fy * sy, cx * sx, cy * sy)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view (deg)."""
        h = math.degrees(math.atan(self.cx / self.fx) + math.atan((self.width - self.cx) / self.fx))
        v = math.degrees(
            math.atan(self.cy / self.fy) + math.atan((self.height - self.cy) / self.fy)
        )
        return h, v


@dataclass(frozen=True)
class MarkerSighting:
    """One marker found in one frame."""

    tag_id: int
    corners: np.ndarray  # (4, 2) px in the frame: the tag's corners TL, TR, BR, BL
    side_px: float  # mean side length of the tag in the image, px
    range_m: float | None = None  # camera centre -> tag centre; None: the tag's size unknown
    bearing_deg: float | None = None  # horizontal angle of the tag centre, + right of the axis
    elevation_deg: float | None = None  # vertical angle, + above the optical axis
    axis_range_m: float | None = None  # horizontal distance camera -> the mast's axis
    axis_bearing_deg: float | None = None  # horizontal angle of the mast's axis, + right

    @property
    def range_variance(self) -> float | None:
        """Variance of axis_range_m from the detection geometry (m^2): CORNER_SIGMA_PX."""
        if self.axis_range_m is None:
            return None
        return (self.axis_range_m * CORNER_SIGMA_PX / max(self.side_px, 1.0)) ** 2


class MarkerRanger:
    """Finds AprilTag 36h11 markers in RGB frames and ranges those whose size it knows.

    `sizes_m` maps tag id -> side of the tag's black square (m); other tags are reported
    (outline and id) without a range."""

    def __init__(self, sizes_m: Mapping[int, float]) -> None:
        self.sizes_m = dict(sizes_m)
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(self, rgb: np.ndarray, cam: PinholeCamera) -> list[MarkerSighting]:
        """Markers in an RGB frame taken by `cam` (its size must match the frame's)."""
        h, w = rgb.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise ValueError(f"frame {w}x{h} is not the camera's {cam.width}x{cam.height}")
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None:
            return []
        out = []
        for c, tag in zip(corners, ids.ravel(), strict=True):
            quad = c.reshape(4, 2).astype(float)
            side = float(np.mean(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)))
            size = self.sizes_m.get(int(tag))
            if size is None:
                out.append(MarkerSighting(int(tag), quad, side))
                continue
            pose = tag_pose(quad, size, cam)
            if pose is None:
                out.append(MarkerSighting(int(tag), quad, side))
                continue
            rot, tvec = pose
            x, y, z = tvec
            axis = tvec + rot @ np.array([0.0, 0.0, -AXIS_BEHIND_TAG * size])
            out.append(
                MarkerSighting(
                    int(tag),
                    quad,
                    side,
                    range_m=float(np.linalg.norm(tvec)),
                    bearing_deg=math.degrees(math.atan2(x, z)),
                    elevation_deg=math.degrees(math.atan2(-y, math.hypot(x, z))),
                    axis_range_m=float(math.hypot(axis[0], axis[2])),  # camera y is down
                    axis_bearing_deg=math.degrees(math.atan2(axis[0], max(axis[2], 1e-9))),
                )
            )
        return out


def tag_pose(
    corners: np.ndarray, size_m: float, cam: PinholeCamera
) -> tuple[np.ndarray, np.ndarray] | None:
    """The tag's rotation (tag -> camera, 3x3; tag z out of its face) and centre in the camera
    frame (m) from its 4 image corners (TL, TR, BR, BL, px), by solvePnP with
    SOLVEPNP_IPPE_SQUARE; None if it finds no pose in front of the camera."""
    s = size_m / 2.0
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
    ok, rvec, tvec = cv2.solvePnP(
        obj, np.asarray(corners, np.float64), cam.matrix, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok or not np.all(np.isfinite(tvec)) or tvec[2, 0] <= 0.0:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()
