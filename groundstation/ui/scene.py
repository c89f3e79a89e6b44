"""The 3D scene: nodes created once with predictable names, then updated in place.

Scene tree (world frame, metres, +z up)::

    /ground                         1 m / 0.5 m grid lines over the mission area
    /drones/<id>                    frame at the drone, rotated by its heading
    /drones/<id>/body               sphere in the colour of the drone's target (grey: none)
    /drones/<id>/heading            short line along the drone's +x (nose)
    /drones/<id>/label              "<id>" plus a flag when stale / lost / failsafe
    /targets/<id>/truth             true position (mocap pose, SimTruth), hidden when unknown
    /targets/<id>/estimate          frame at the DTSE estimate, on the ground
    /targets/<id>/estimate/marker   sphere in the target's colour
    /targets/<id>/estimate/cov      2-sigma ellipse of the xy covariance (scaled unit circle)
    /targets/<id>/estimate/preset   preset encirclement circle, radius preset_radius_m
    /targets/<id>/estimate/label    "<id>"
    /obstacles/<id>                 pillar (cylinder of the obstacle's radius)
    /obstacles/<id>/safety          circle of radius + safety_radius_m
    /trails                         one line-segment node for all drones' short trails
    /links                          one line-segment node: each drone to its target estimate

Per tick only poses (and, when they change, colours, label texts, scales) are sent; viser
drops superseded pose messages for a node that has not gone out yet, so a slow browser gets
fewer, newer updates instead of a backlog. Segment counts of ``/trails`` and ``/links`` are
fixed per drone set (unused segments collapse to a point), so their arrays keep their shape.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import viser

from groundstation.ui.model import (
    MissionInfo,
    Snapshot,
    cov_ellipse,
    drone_health,
    drone_pose,
    drone_target,
    target_color,
    target_estimate,
    target_truth,
    unit_circle_segments,
)

TRAIL_POINTS = 25
"""Points per drone trail (sampled every TRAIL_PERIOD_S: 5 s of history)."""
TRAIL_PERIOD_S = 0.2
PILLAR_HEIGHT_M = 2.0
_GRID_MAJOR = (150, 150, 150)
_GRID_MINOR = (215, 215, 215)
_CIRCLE = unit_circle_segments(64)
# Meshes use the toon material: the standard (PBR) material with viser's default lights made
# a software-rendered browser (CI, headless chromium) ten times slower per frame.


try:  # the messages viser's own pose setters send (see set_position / set_wxyz below)
    from viser import _messages as _vm

    _FAST_POSE = hasattr(_vm, "SetPositionMessage") and hasattr(_vm, "SetOrientationMessage")
except ImportError:  # pragma: no cover
    _vm = None
    _FAST_POSE = False


def _fast_impl(handle: viser.SceneNodeHandle) -> object | None:
    impl = getattr(handle, "_impl", None)
    ok = (
        _FAST_POSE
        and impl is not None
        and not getattr(impl, "removed", True)
        and hasattr(impl, "api")
        and hasattr(getattr(impl, "api", None), "_queue_scene_message")
    )
    return impl if ok else None


def set_position(handle: viser.SceneNodeHandle, p: tuple[float, float, float]) -> None:
    """``handle.position = p``, minus the cost: viser's setter runs ``numpy.allclose`` on every
    assignment (~0.1 ms), which dominated a 50-drone tick. Same message, same handle state;
    falls back to the public setter if viser's internals differ."""
    impl = _fast_impl(handle)
    if impl is None:
        handle.position = p
        return
    cur = impl.position  # type: ignore[attr-defined]
    v = (float(p[0]), float(p[1]), float(p[2]))
    if cur[0] == v[0] and cur[1] == v[1] and cur[2] == v[2]:
        return
    cur[:] = v
    impl.api._queue_scene_message(_vm.SetPositionMessage(impl.name, v))  # type: ignore[attr-defined,union-attr]


def set_wxyz(handle: viser.SceneNodeHandle, q: tuple[float, float, float, float]) -> None:
    """``handle.wxyz = q`` without the per-call ``numpy.allclose`` (see :func:`set_position`)."""
    impl = _fast_impl(handle)
    if impl is None:
        handle.wxyz = q
        return
    cur = impl.wxyz  # type: ignore[attr-defined]
    v = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    if cur[0] == v[0] and cur[1] == v[1] and cur[2] == v[2] and cur[3] == v[3]:
        return
    cur[:] = v
    impl.api._queue_scene_message(_vm.SetOrientationMessage(impl.name, v))  # type: ignore[attr-defined,union-attr]


def _circle_wxyz(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0))


@dataclass
class _Drone:
    frame: viser.FrameHandle
    body: viser.IcosphereHandle
    heading: viser.LineSegmentsHandle
    label: viser.LabelHandle
    color: tuple[int, int, int]
    text: str
    trail: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=1))


@dataclass
class _Target:
    truth: viser.CylinderHandle
    estimate: viser.FrameHandle
    cov: viser.LineSegmentsHandle
    preset: viser.LineSegmentsHandle
    scale: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _round_wxyz(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Quantise a heading to about half a degree: a hovering drone's yaw jitter would
    otherwise send an orientation message every tick."""
    return (round(q[0], 3), round(q[1], 3), round(q[2], 3), round(q[3], 3))


@dataclass
class _Obstacle:
    pillar: viser.CylinderHandle
    safety: viser.LineSegmentsHandle


class SceneView:
    """Owns every scene node; :meth:`update` is called by the render thread only."""

    def __init__(self, scene: viser.SceneApi, mission: MissionInfo) -> None:
        self.scene = scene
        self.mission = mission
        self.drones: dict[str, _Drone] = {}
        self.targets: dict[str, _Target] = {}
        self.obstacles: dict[str, _Obstacle] = {}
        self._links: viser.LineSegmentsHandle | None = None
        self._trails: viser.LineSegmentsHandle | None = None
        self._line_order: tuple[str, ...] = ()
        self._last_trail_t = -math.inf
        self._rho = mission.rho_m
        self._r_safe = mission.r_safe_m
        self._build_static()
        for d in mission.drone_ids:
            self._add_drone(d)
        for t in mission.target_ids:
            self._add_target(t)
        for o in mission.obstacles:
            self._set_obstacle(o.id, o.x, o.y, o.radius)
        self._rebuild_lines()

    # -- construction ------------------------------------------------------------------------

    def _build_static(self) -> None:
        # Plain line segments, not viser's grid: its full-plane shader cost more per frame than
        # everything else together in a software-rendered browser.
        xmin, xmax, ymin, ymax = self.mission.bounds
        x0, x1 = math.floor(xmin), math.ceil(xmax)
        y0, y1 = math.floor(ymin), math.ceil(ymax)
        segs, cols = [], []
        for k in range(2 * (x1 - x0) + 1):
            x = x0 + 0.5 * k
            segs.append([[x, y0, 0.0], [x, y1, 0.0]])
            cols.append(_GRID_MAJOR if k % 2 == 0 else _GRID_MINOR)
        for k in range(2 * (y1 - y0) + 1):
            y = y0 + 0.5 * k
            segs.append([[x0, y, 0.0], [x1, y, 0.0]])
            cols.append(_GRID_MAJOR if k % 2 == 0 else _GRID_MINOR)
        colors = np.repeat(np.asarray(cols, dtype=np.uint8)[:, None, :], 2, axis=1)
        self.scene.add_line_segments(
            "/ground",
            points=np.asarray(segs, dtype=np.float32),
            colors=colors,
            thickness=1.0,
            thickness_units="screen",
        )

    def _add_drone(self, d: str) -> None:
        color = target_color(None)
        frame = self.scene.add_frame(f"/drones/{d}", show_axes=False, visible=False)
        body = self.scene.add_icosphere(
            f"/drones/{d}/body",
            radius=0.07,
            color=color,
            subdivisions=2,
            cast_shadow=False,
            receive_shadow=False,
            material="toon3",
        )
        heading = self.scene.add_line_segments(
            f"/drones/{d}/heading",
            points=np.array([[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]], dtype=np.float32),
            colors=(30, 30, 30),
            thickness=3.0,
            thickness_units="screen",
        )
        label = self.scene.add_label(
            f"/drones/{d}/label", d, position=(0.0, 0.0, 0.15), font_screen_scale=0.8
        )
        self.drones[d] = _Drone(frame, body, heading, label, color, d, deque(maxlen=TRAIL_POINTS))

    def _add_target(self, t: str) -> None:
        color = target_color(self.mission.target_index(t))
        truth = self.scene.add_cylinder(
            f"/targets/{t}/truth",
            radius=0.09,
            height=0.25,
            color=(40, 40, 40),
            position=(0.0, 0.0, 0.125),
            visible=False,
            cast_shadow=False,
            receive_shadow=False,
            material="toon3",
        )
        estimate = self.scene.add_frame(f"/targets/{t}/estimate", show_axes=False, visible=False)
        self.scene.add_icosphere(
            f"/targets/{t}/estimate/marker",
            radius=0.08,
            color=color,
            subdivisions=2,
            position=(0.0, 0.0, 0.08),
            cast_shadow=False,
            receive_shadow=False,
            material="toon3",
        )
        cov = self.scene.add_line_segments(
            f"/targets/{t}/estimate/cov",
            points=_CIRCLE,
            colors=color,
            thickness=2.0,
            thickness_units="screen",
            position=(0.0, 0.0, 0.02),
            scale=(1e-3, 1e-3, 1.0),
        )
        preset = self.scene.add_line_segments(
            f"/targets/{t}/estimate/preset",
            points=_CIRCLE,
            colors=tuple(int(0.55 * c + 0.45 * 255) for c in color),
            thickness=1.5,
            thickness_units="screen",
            position=(0.0, 0.0, self.mission.altitude_m),
            scale=(self._rho, self._rho, 1.0),
        )
        self.scene.add_label(
            f"/targets/{t}/estimate/label", t, position=(0.0, 0.0, 0.3), font_screen_scale=0.8
        )
        self.targets[t] = _Target(truth, estimate, cov, preset)

    def _set_obstacle(self, oid: str, x: float, y: float, radius: float) -> None:
        r = max(radius, 0.04)
        ob = self.obstacles.get(oid)
        if ob is None:
            pillar = self.scene.add_cylinder(
                f"/obstacles/{oid}",
                radius=r,
                height=PILLAR_HEIGHT_M,
                color=(120, 120, 130),
                opacity=0.55,
                position=(x, y, PILLAR_HEIGHT_M / 2.0),
                cast_shadow=False,
                receive_shadow=False,
                material="toon3",
            )
            safety = self.scene.add_line_segments(
                f"/obstacles/{oid}/safety",
                points=_CIRCLE,
                colors=(200, 40, 40),
                thickness=1.5,
                thickness_units="screen",
                position=(0.0, 0.0, -PILLAR_HEIGHT_M / 2.0 + 0.02),
                scale=(radius + self._r_safe, radius + self._r_safe, 1.0),
            )
            self.obstacles[oid] = _Obstacle(pillar, safety)
            return
        set_position(ob.pillar, (x, y, PILLAR_HEIGHT_M / 2.0))
        if abs(ob.pillar.radius - r) > 1e-6:
            ob.pillar.radius = r
        s = radius + self._r_safe
        if abs(float(np.asarray(ob.safety.scale).ravel()[0]) - s) > 1e-6:
            ob.safety.scale = (s, s, 1.0)

    def _rebuild_lines(self) -> None:
        order = tuple(self.drones)
        self._line_order = order
        n = max(1, len(order))
        self._links = self.scene.add_line_segments(
            "/links",
            points=np.zeros((n, 2, 3), dtype=np.float32),
            colors=np.full((n, 2, 3), 150, dtype=np.uint8),
            thickness=1.0,
            thickness_units="screen",
        )
        k = n * (TRAIL_POINTS - 1)
        self._trails = self.scene.add_line_segments(
            "/trails",
            points=np.zeros((k, 2, 3), dtype=np.float32),
            colors=np.full((k, 2, 3), 150, dtype=np.uint8),
            thickness=2.0,
            thickness_units="screen",
        )

    # -- per tick ----------------------------------------------------------------------------

    def update(self, snap: Snapshot) -> None:
        st = snap.exec_state
        new_drones = [d for d in snap.telemetry if d not in self.drones]
        if st is not None:
            new_drones += [
                d.drone
                for d in st.drones
                if d.drone not in self.drones and d.drone not in new_drones
            ]
            new_targets = [e.target for e in st.estimates if e.target not in self.targets]
            for t in new_targets:
                self._add_target(t)
        for d in new_drones:
            self._add_drone(d)
        if new_drones:
            self._rebuild_lines()

        if st is not None:
            if st.preset_radius_m > 0 and abs(st.preset_radius_m - self._rho) > 1e-6:
                self._rho = st.preset_radius_m
                for tg in self.targets.values():
                    tg.preset.scale = (self._rho, self._rho, 1.0)
            if st.safety_radius_m > 0:
                self._r_safe = st.safety_radius_m
            for ob in st.obstacles:
                self._set_obstacle(ob.id, ob.position.x, ob.position.y, ob.radius)

        est_xy: dict[str, tuple[float, float]] = {}
        for t, tg in self.targets.items():
            e = target_estimate(snap, t)
            if e is not None:
                est_xy[t] = (e.x, e.y)
                set_position(tg.estimate, (e.x, e.y, 0.0))
                a, b, ang = cov_ellipse(e.cov)
                scale = (round(a, 3), round(b, 3), 1.0)
                if scale != tg.scale:
                    tg.scale = scale
                    tg.cov.scale = scale
                set_wxyz(tg.cov, _circle_wxyz(round(ang, 2)))
                tg.estimate.visible = True
            truth = target_truth(snap, self.mission, t)
            if truth is not None:
                set_position(tg.truth, (truth[0], truth[1], 0.125))
                tg.truth.visible = True
            else:
                tg.truth.visible = False

        sample_trail = snap.now - self._last_trail_t >= TRAIL_PERIOD_S
        if sample_trail:
            self._last_trail_t = snap.now
        positions: dict[str, tuple[float, float, float]] = {}
        targets_of: dict[str, str | None] = {}
        for d, dr in self.drones.items():
            pose = drone_pose(snap, self.mission, d)
            target = drone_target(snap, d)
            targets_of[d] = target
            color = target_color(self.mission.target_index(target))
            if color != dr.color:
                dr.color = color
                dr.body.color = color
            health = drone_health(snap, d)
            text = d if not health.flag else f"{d} [{health.flag}]"
            if text != dr.text:
                dr.text = text
                dr.label.text = text
            if pose.position is None:
                continue
            positions[d] = pose.position
            set_position(dr.frame, pose.position)
            if pose.wxyz is not None:
                set_wxyz(dr.frame, _round_wxyz(pose.wxyz))
            dr.frame.visible = True
            if sample_trail:
                dr.trail.append(pose.position)

        self._update_links(positions, targets_of, est_xy)
        if sample_trail:
            self._update_trails()

    def _update_links(
        self,
        positions: dict[str, tuple[float, float, float]],
        targets_of: dict[str, str | None],
        est_xy: dict[str, tuple[float, float]],
    ) -> None:
        assert self._links is not None
        n = max(1, len(self._line_order))
        pts = np.zeros((n, 2, 3), dtype=np.float32)
        cols = np.full((n, 2, 3), 150, dtype=np.uint8)
        for i, d in enumerate(self._line_order):
            p = positions.get(d)
            t = targets_of.get(d)
            if p is None or t is None or t not in est_xy:
                continue
            ex, ey = est_xy[t]
            pts[i, 0] = p
            pts[i, 1] = (ex, ey, 0.0)
            cols[i] = target_color(self.mission.target_index(t))
        self._links.points = pts
        self._links.colors = cols

    def _update_trails(self) -> None:
        assert self._trails is not None
        seg = TRAIL_POINTS - 1
        n = max(1, len(self._line_order))
        pts = np.zeros((n * seg, 2, 3), dtype=np.float32)
        cols = np.full((n * seg, 2, 3), 150, dtype=np.uint8)
        for i, d in enumerate(self._line_order):
            dr = self.drones[d]
            tr = np.asarray(dr.trail, dtype=np.float32)
            if len(tr) < 2:
                if len(tr) == 1:
                    pts[i * seg : (i + 1) * seg] = tr[0]
                continue
            k = len(tr) - 1
            block = pts[i * seg : (i + 1) * seg]
            block[:] = tr[-1]
            block[:k, 0] = tr[:-1]
            block[:k, 1] = tr[1:]
            cols[i * seg : (i + 1) * seg] = dr.color
        self._trails.points = pts
        self._trails.colors = cols
