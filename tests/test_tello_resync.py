"""The driver's decision for a drone it takes back after a gap (pure)."""

from drivers.tello.guardian import TakeoverRecord
from drivers.tello.resync import RESYNC_WAIT_S, guardian_incident, resync_action


def test_a_held_drone_follows_the_mission_phase_or_lands_without_word():
    for phase in ("takeoff", "assign", "encircle"):
        assert resync_action(phase, 0.0) == "resume"
    for phase in ("idle", "connect", "preflight", "land", "done", "failsafe"):
        assert resync_action(phase, 0.0) == "land"  # the mission is past recovery
    assert resync_action(None, RESYNC_WAIT_S - 0.01) == "hold"
    assert resync_action(None, RESYNC_WAIT_S) == "land"  # no executive: nobody to re-sync with


def test_a_guardian_takeover_is_reported_as_the_guardian_did_it():
    rec = TakeoverRecord("tello1", since_s=100.0, uncommanded_s=0.27, at_s=100.27)
    rec.outcome = "landed"
    inc = guardian_incident(rec, "driver restarted")
    assert (inc.by, inc.since_s, inc.uncommanded_s, inc.cause) == (
        "guardian",
        100.0,
        0.27,
        "driver restarted",
    )
    assert inc.outcome == "hovered and landed it"
