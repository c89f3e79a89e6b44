"""Facing the target (camera ranging): the yaw-rate law and the heading of a mocap quaternion."""

from __future__ import annotations

import math

import numpy as np

from groundstation.algorithms.heading import face_target_yaw_rate, heading_of_quaternion
from sim_backend.backend import _yaw_quaternion


def test_heading_of_a_yaw_quaternion() -> None:
    for deg in (-170.0, -90.0, 0.0, 45.0, 135.0):
        h = math.radians(deg) / 2.0
        got = math.degrees(heading_of_quaternion(math.cos(h), 0.0, 0.0, math.sin(h)))
        assert abs(got - deg) < 1e-9
    # the sim's mocap quaternion of a Tello at yaw 30 (clockwise from world +y) heads 60 deg ENU
    q = _yaw_quaternion(30.0)
    assert abs(math.degrees(heading_of_quaternion(q.w, q.x, q.y, q.z)) - 60.0) < 1e-9


def test_the_law_turns_toward_the_target_and_follows_an_orbit() -> None:
    zero = np.zeros((1, 2))
    # target due north, drone heading east: turn counter-clockwise, capped
    left = face_target_yaw_rate(zero, np.array([0.0]), np.array([[0.0, 2.0]]), zero, zero)
    assert left[0] == 90.0
    right = face_target_yaw_rate(zero, np.array([0.0]), np.array([[0.0, -2.0]]), zero, zero)
    assert right[0] == -90.0
    # already facing it, orbiting it counter-clockwise at 0.5 m, 0.46 m/s: the bearing turns
    # at v / r rad/s, and the law asks exactly that (feed-forward, no error)
    r, v = 0.5, 0.46
    drone = np.array([[r, 0.0]])
    rate = face_target_yaw_rate(drone, np.array([math.pi]), zero, np.array([[0.0, v]]), zero)
    assert abs(rate[0] - math.degrees(v / r)) < 1e-9
    # a NaN target (no estimate yet) asks for nothing
    nan = face_target_yaw_rate(zero, np.array([0.0]), np.full((1, 2), np.nan), zero, zero)
    assert nan[0] == 0.0
