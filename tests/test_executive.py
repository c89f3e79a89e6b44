"""The executive's operator commands and phase rules, on a real bus session with no drones."""

import time

import pytest

from groundstation import bus
from groundstation import messages as m
from groundstation.executive.node import Executive
from groundstation.launcher import free_port
from groundstation.scenario import load_scenario


@pytest.fixture
def executive():
    mission = load_scenario("paper-experiment")
    with bus.open_session(bus.BusConfig.hub(free_port())) as session:
        ex = Executive(mission, session, fleet="extest", auto=False, seed=0)
        try:
            yield ex
        finally:
            ex.close()


def ack(ex: Executive, action: str, drone: str | None = None) -> m.OperatorAck:
    return ex._on_operator(
        m.OperatorCommand(action=action, drone=drone, request_id="r1", operator="alice")
    )


def test_phases_follow_the_operator_in_order(executive):
    ex = executive
    assert ex.phase == "idle"
    refused = ack(ex, "takeoff")
    assert not refused.ok and "cannot takeoff in phase idle" in refused.message
    assert ack(ex, "connect").ok and ex.phase == "connect"
    assert ack(ex, "preflight").ok and ex.phase == "preflight"


def test_preflight_no_go_refuses_takeoff_and_says_why(executive):
    ex = executive
    ack(ex, "connect")
    ack(ex, "preflight")
    early = ack(ex, "takeoff")
    assert not early.ok and "preflight" in early.message
    ex.tick(time.monotonic())  # no drone has telemetry or mocap: the gate fails
    refused = ack(ex, "takeoff")
    assert (
        not refused.ok and "no-go" in refused.message and "tello1 no drone state" in refused.message
    )
    assert ex.phase == "preflight"
    assert "tello1 mocap 0 Hz < 20 Hz" in ex.preflight_failures


def test_emergency_stop_is_latched_until_reset(executive):
    ex = executive
    assert ack(ex, "emergency_stop").ok and ex.phase == "failsafe"
    blocked = ack(ex, "land_all")
    assert not blocked.ok and "latched" in blocked.message
    assert not ack(ex, "connect").ok
    assert ack(ex, "reset").ok and ex.phase == "idle"
    assert ack(ex, "land_all").ok and ex.phase == "land"


def test_unknown_drone_land_is_refused(executive):
    refused = ack(executive, "land", drone="ghost")
    assert not refused.ok and "unknown drone" in refused.message
