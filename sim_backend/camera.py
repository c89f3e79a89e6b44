"""The Tello's forward camera in the sim world: a simple renderer through its pinhole model.

Pure numpy + OpenCV drawing: no sockets, threads or clocks. World frame x east, y north, z up
(m); Tello yaw in degrees, clockwise seen from above, 0 = world +y. The camera looks along the
body's forward axis, level (the Tello's camera is fixed, pitched neither up nor down), and sits
at the drone's position. Camera frame as OpenCV's: x right, y down, z forward.

What is drawn (painter's order, far to near): sky and ground with a 1 m grid, obstacles as grey
pillars, other drones as small dark boxes, targets as coloured boxes with, when the mission gives
them a marker, a mast carrying a cube with the AprilTag 36h11 on each vertical face (white
quiet zone of one cell around the tag). Only what lies in the field of view appears.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.tello.camera import PinholeCamera

NEAR_M = 0.05
PILLAR_HEIGHT_M = 2.5
TARGET_BOX_M = (0.4, 0.3, 0.25)  # x, y, z extent of a UGV body
DRONE_BOX_M = (0.18, 0.18, 0.05)
MAST_WIDTH_M = 0.03
TAG_CELLS = 8  # 36h11: 6x6 data cells and a black border of one cell
QUIET_CELLS = 1  # white cells around the tag on each cube face
SKY = (170, 200, 235)
GROUND = (105, 120, 95)
GRID = (85, 98, 78)
PILLAR = (150, 150, 155)
DRONE = (40, 40, 45)
MAST = (70, 70, 70)
PALETTE = ((220, 60, 50), (50, 110, 220), (240, 180, 30), (150, 60, 200), (40, 170, 120))


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """Rows: the camera's right, down and forward axes in the world frame (level camera)."""
    y = math.radians(yaw_deg)
    forward = (math.sin(y), math.cos(y), 0.0)
    right = (math.cos(y), -math.sin(y), 0.0)
    return np.array([right, (0.0, 0.0, -1.0), forward])


def to_camera(points: np.ndarray, position: Sequence[float], yaw_deg: float) -> np.ndarray:
    """World points (N, 3) -> camera frame (N, 3)."""
    return (np.asarray(points, float) - np.asarray(position, float)) @ camera_rotation(yaw_deg).T


def project(cam: PinholeCamera, pc: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) with z > 0 -> pixels (N, 2)."""
    z = pc[:, 2]
    return np.stack([cam.fx * pc[:, 0] / z + cam.cx, cam.fy * pc[:, 1] / z + cam.cy], axis=1)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against the plane z = NEAR_M (camera frame)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


@dataclass(frozen=True)
class SceneMarker:
    tag_id: int
    size_m: float  # the tag's black square
    height_m: float  # cube centre above the ground

    @property
    def cube_m(self) -> float:
        return self.size_m * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS


@dataclass(frozen=True)
class SceneTarget:
    xy: tuple[float, float]
    colour: tuple[int, int, int]
    marker: SceneMarker | None = None


@dataclass(frozen=True)
class Scene:
    """What the cameras can see at one instant."""

    targets: tuple[SceneTarget, ...] = ()
    obstacles: tuple[tuple[float, float, float], ...] = ()  # x, y, radius (m)
    drones: tuple[tuple[float, float, float], ...] = ()  # positions (m)


def marker_faces(centre: Sequence[float], cube_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four vertical faces of a marker cube: (outward normal, corners TL, TR, BR, BL as seen
    from outside, world m). The tag fills the middle TAG_CELLS of each face."""
    c = np.asarray(centre, float)
    up = np.array([0.0, 0.0, 1.0])
    h = cube_m / 2.0
    faces = []
    for n in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)):
        normal = np.array(n)
        right = np.cross(-normal, up)
        fc = c + normal * h
        corners = np.array(
            [
                fc - right * h + up * h,
                fc + right * h + up * h,
                fc + right * h - up * h,
                fc - right * h - up * h,
            ]
        )
        faces.append((normal, corners))
    return faces


def _box(centre: Sequence[float], size: Sequence[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Six faces (outward normal, 4 corners) of an axis-aligned box."""
    c = np.asarray(centre, float)
    hx, hy, hz = (s / 2.0 for s in size)
    out = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            v = np.zeros(3)
            u[(axis + 1) % 3] = (hx, hy, hz)[(axis + 1) % 3]
            v[(axis + 2) % 3] = (hx, hy, hz)[(axis + 2) % 3]
            fc = c + n * (hx, hy, hz)[axis]
            out.append((n, np.array([fc + u + v, fc - u + v, fc - u - v, fc + u - v])))
    return out


class Renderer:
    """Renders RGB frames (H, W, 3 uint8) of a Scene from a drone's pose."""

    def __init__(self, cam: PinholeCamera) -> None:
        self.cam = cam
        self._dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        self._tags: dict[int, np.ndarray] = {}

    def tag_texture(self, tag_id: int) -> np.ndarray:
        """The face texture: the tag with its white quiet zone, RGB, 20 px per cell."""
        tex = self._tags.get(tag_id)
        if tex is None:
            cell = 20
            tag = cv2.aruco.generateImageMarker(self._dictionary, tag_id, TAG_CELLS * cell)
            tag = cv2.copyMakeBorder(
                tag, *(QUIET_CELLS * cell,) * 4, cv2.BORDER_CONSTANT, value=255
            )
            tex = cv2.cvtColor(tag, cv2.COLOR_GRAY2RGB)
            self._tags[tag_id] = tex
        return tex

    def render(self, position: Sequence[float], yaw_deg: float, scene: Scene) -> np.ndarray:
        cam = self.cam
        img = np.empty((cam.height, cam.width, 3), np.uint8)
        img[:] = SKY
        pos = np.asarray(position, float)
        rot = camera_rotation(yaw_deg)

        def tc(points: np.ndarray) -> np.ndarray:
            return (np.asarray(points, float) - pos) @ rot.T

        # ground and grid
        g = 60.0
        x0, y0 = pos[0], pos[1]
        ground = np.array(
            [[x0 - g, y0 - g, 0], [x0 + g, y0 - g, 0], [x0 + g, y0 + g, 0], [x0 - g, y0 + g, 0]]
        )
        self._fill(img, tc(ground), GROUND)
        span = 15
        gx, gy = math.floor(x0), math.floor(y0)
        for k in range(-span, span + 1):
            for a, b in (
                ((gx + k, gy - span, 0.0), (gx + k, gy + span, 0.0)),
                ((gx - span, gy + k, 0.0), (gx + span, gy + k, 0.0)),
            ):
                self._line(img, tc(np.array([a, b])), GRID)
        # objects, far to near
        items: list[tuple[float, str, object]] = []
        for ox, oy, r in scene.obstacles:
            items.append((math.hypot(ox - x0, oy - y0), "pillar", (ox, oy, r)))
        for p in scene.drones:
            d = float(np.linalg.norm(np.asarray(p) - pos))
            if d > 1e-3:
                items.append((d, "drone", p))
        for t in scene.targets:
            items.append((math.hypot(t.xy[0] - x0, t.xy[1] - y0), "target", t))
        items.sort(key=lambda it: -it[0])
        for _, kind, obj in items:
            if kind == "pillar":
                self._pillar(img, pos, tc, obj)  # type: ignore[arg-type]
            elif kind == "drone":
                self._solid_box(img, pos, tc, obj, DRONE_BOX_M, DRONE)  # type: ignore[arg-type]
            else:
                self._target(img, pos, tc, obj)  # type: ignore[arg-type]
        return img

    # ---- primitives ------------------------------------------------------------------------
    def _fill(self, img: np.ndarray, pc: np.ndarray, colour: Sequence[int]) -> None:
        poly = _clip_near(pc)
        if len(poly) < 3:
            return
        uv = project(self.cam, poly)
        if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e6:
            return
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], colour, cv2.LINE_8, shift=4)

    def _line(self, img: np.ndarray, pc: np.ndarray, colour: Sequence[int]) -> None:
        a, b = pc
        if a[2] < NEAR_M and b[2] < NEAR_M:
            return
        if a[2] < NEAR_M or b[2] < NEAR_M:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            cut = a + t * (b - a)
            a, b = (cut, b) if a[2] < NEAR_M else (a, cut)
        uv = project(self.cam, np.array([a, b]))
        if np.abs(uv).max() > 1e6:
            return
        p, q = np.round(uv).astype(int)
        cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, 1)

    def _pillar(self, img, pos, tc, obs) -> None:
        ox, oy, r = obs
        d = np.array([ox - pos[0], oy - pos[1]])
        dist = float(np.linalg.norm(d))
        if dist <= r:
            return
        perp = np.array([-d[1], d[0]]) / dist * max(r, 0.02)
        c = np.array([ox, oy])
        a, b = c + perp, c - perp
        quad = np.array([[*a, 0.0], [*b, 0.0], [*b, PILLAR_HEIGHT_M], [*a, PILLAR_HEIGHT_M]])
        self._fill(img, tc(quad), PILLAR)

    def _solid_box(self, img, pos, tc, centre, size, colour) -> None:
        for n, corners in _box(centre, size):
            view = pos - corners.mean(axis=0)
            if float(n @ view) <= 0.0:
                continue
            shade = 0.75 + 0.25 * abs(n[2]) + 0.1 * n[0]
            self._fill(img, tc(corners), tuple(int(min(255, c * shade)) for c in colour))

    def _target(self, img, pos, tc, t: SceneTarget) -> None:
        x, y = t.xy
        bz = TARGET_BOX_M[2]
        self._solid_box(img, pos, tc, (x, y, bz / 2.0), TARGET_BOX_M, t.colour)
        mk = t.marker
        if mk is None:
            return
        cube = mk.cube_m
        top = mk.height_m - cube / 2.0
        if top > bz:
            self._solid_box(
                img,
                pos,
                tc,
                (x, y, (bz + top) / 2.0),
                (MAST_WIDTH_M, MAST_WIDTH_M, top - bz),
                MAST,
            )
        centre = (x, y, mk.height_m)
        tex = self.tag_texture(mk.tag_id)
        for n, corners in marker_faces(centre, cube):
            if float(n @ (pos - corners.mean(axis=0))) <= 0.0:
                continue
            self._texture(img, tc(corners), tex)

    def _texture(self, img: np.ndarray, pc: np.ndarray, tex: np.ndarray) -> None:
        if np.any(pc[:, 2] < NEAR_M):
            self._fill(img, pc, (255, 255, 255))
            return
        uv = project(self.cam, pc).astype(np.float32)
        h, w = img.shape[:2]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return
        n = tex.shape[0]
        src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32)
        hm = cv2.getPerspectiveTransform(src, uv - np.array([x0, y0], np.float32))
        size = (x1 - x0, y1 - y0)
        patch = cv2.warpPerspective(tex, hm, size, flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(
            np.full(tex.shape[:2], 255, np.uint8), hm, size, flags=cv2.INTER_NEAREST
        )
        roi = img[y0:y1, x0:x1]
        np.copyto(roi, patch, where=(mask > 0)[:, :, None])


def scene_colour(index: int) -> tuple[int, int, int]:
    return PALETTE[index % len(PALETTE)]
