"""The guardian's decision (pure, virtual clock) and its wire format."""

import errno
import itertools
import socket

from hypothesis import given
from hypothesis import strategies as st

from drivers.tello.guardian import (
    HOVER,
    LAND,
    STUCK_AFTER_S,
    Bye,
    Guardian,
    GuardianReport,
    GuardianTimes,
    Heartbeat,
    HeartbeatSender,
    Mode,
    encode_bye,
    encode_heartbeat,
    fold_report,
    guardian_status,
    parse_message,
    parse_report_line,
)

DRONES = ["tello1", "tello2"]
T = GuardianTimes()


def beat(g: Guardian, now: float, **flying: bool) -> None:
    g.heartbeat(now, Heartbeat(seq=int(now * 100), flying=dict(flying)))


def run(g: Guardian, t0: float, t1: float, dt: float = 0.02, **flying: bool) -> list:
    """Step from t0 to t1; heartbeats with `flying` at each step if given."""
    out, t = [], t0
    while t < t1 - 1e-9:
        if flying:
            beat(g, t, **flying)
        out += [(round(t, 3), d, c) for d, c in g.step(t)]
        t += dt
    return out


def test_a_healthy_driver_is_never_fought():
    g = Guardian(DRONES, 0.0)
    assert run(g, 0.0, 60.0, tello1=True, tello2=True) == []
    assert not g.finished(60.0)


def test_silence_means_hover_then_land_resent_until_ok():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)  # tello2 never flew
    sent = run(g, 1.0, 4.0)  # the driver goes silent after its beat at ~0.98
    first_hover = min(t for t, d, c in sent if c == HOVER)
    first_land = min(t for t, d, c in sent if c == LAND)
    assert 0.98 + T.hover_after_s <= first_hover <= 0.98 + T.hover_after_s + 0.021
    assert 0.98 + T.land_after_s <= first_land <= 0.98 + T.land_after_s + 0.021
    assert {d for _, d, _ in sent} == {"tello1"}
    lands = [t for t, d, c in sent if c == LAND]
    assert len(lands) >= 3 and all(
        b - a >= T.land_resend_s - 1e-9 for a, b in itertools.pairwise(lands)
    )
    g.reply(4.0, "tello1", "ok")
    assert g.drones["tello1"].mode is Mode.DOWN and g.step(4.1) == []
    assert g.finished(4.1)
    t = g.takeovers["tello1"]
    assert T.hover_after_s <= t.uncommanded_s < T.hover_after_s + 0.03 and t.how == "ok"


def test_a_driver_back_before_the_land_threshold_gets_its_drone_back():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    sent = run(g, 1.0, 1.5)  # silent 0.5 s: hovered, not landed
    assert {c for _, _, c in sent} == {HOVER}
    assert run(g, 1.5, 5.0, tello1=True) == []
    assert g.drones["tello1"].mode is Mode.DRIVEN


def test_once_landing_a_returning_driver_does_not_stop_it():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    run(g, 1.0, 2.0)
    sent = run(g, 2.0, 3.0, tello1=True)
    assert (LAND in {c for _, _, c in sent}) and g.drones["tello1"].mode is Mode.LANDING


def test_its_own_stall_is_not_taken_for_the_drivers_silence():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    assert g.step(2.7) == [] and g.stalls == 1  # stopped 1.7 s: first read what came meanwhile
    assert run(g, 2.72, 4.0, tello1=True) == []  # the driver was fine all along
    sent = run(g, 4.0, 5.0)  # now the driver is silent: the usual thresholds from its last beat
    assert min(t for t, _, c in sent if c == HOVER) <= 3.98 + T.hover_after_s + 0.021
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    assert g.step(2.7) == []
    assert ("tello1", LAND) in g.step(2.72)  # nothing came: the driver is silent, 1.7 s now
    starved = Guardian(DRONES, 0.0)  # steps always 0.3 s apart: it still acts
    run(starved, 0.0, 1.0, tello1=True)
    sent = [c for t in (1.3, 1.6, 1.9, 2.2) for _, c in starved.step(t)]
    assert LAND in sent


def test_a_drone_whose_rc_fails_is_taken_over_alone():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True, tello2=True)
    sent = run(g, 1.0, 2.0, tello1=True, tello2=False)  # tello2's rc no longer goes out
    assert {d for _, d, _ in sent} == {"tello2"} and LAND in {c for _, _, c in sent}


def test_not_flying_reply_ends_the_landing_and_other_replies_do_not():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    run(g, 1.0, 2.0)
    g.reply(2.0, "tello1", "error")
    assert g.drones["tello1"].mode is Mode.LANDING
    g.reply(2.1, "tello1", "error Not flying")
    assert g.drones["tello1"].mode is Mode.DOWN and g.takeovers["tello1"].how == "not flying"


def test_landing_is_given_up_after_the_bound():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    sent = run(g, 1.0, 1.0 + T.land_after_s + T.give_up_s + 1.0)
    last_land = max(t for t, _, c in sent if c == LAND)
    assert last_land < 1.0 + T.land_after_s + T.give_up_s
    assert g.takeovers["tello1"].how == "gave up" and g.finished(20.0)


def test_bye_with_nothing_flying_ends_it_and_bye_with_drones_lands_them_at_once():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    g.goodbye(1.0, Bye(frozenset()))
    assert g.step(1.02) == [] and g.finished(1.02)
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    g.goodbye(1.0, Bye(frozenset({"tello1"})))
    assert g.step(1.0) == [("tello1", HOVER), ("tello1", LAND)]
    assert not g.finished(1.0)


def test_no_heartbeat_ever_and_nothing_flying_exits_after_the_orphan_time():
    g = Guardian(DRONES, 0.0)
    assert run(g, 0.0, 5.0) == [] and not g.finished(5.0)
    assert g.finished(T.orphan_exit_s)


def test_stop_request_waits_for_a_landing_in_progress():
    g = Guardian(DRONES, 0.0)
    run(g, 0.0, 1.0, tello1=True)
    run(g, 1.0, 2.0)
    g.stop_requested = True
    assert not g.finished(2.0)
    g.reply(3.0, "tello1", "ok")
    assert g.finished(3.0)


def test_wire_format_round_trip_and_bad_input():
    hb = parse_message(encode_heartbeat(7, {"tello1": True, "tello2": False}), DRONES)
    assert hb == Heartbeat(7, {"tello1": True, "tello2": False})
    assert parse_message(encode_bye(["tello2"]), DRONES) == Bye(frozenset({"tello2"}))
    assert parse_message(encode_heartbeat(1, {}), DRONES) == Heartbeat(1, {})
    for bad in [b"", b"\xff", b"hb", b"hb x", b"hb 1 ghost:1", b"hb 1 tello1:2", b"bye ghost"]:
        assert parse_message(bad, DRONES) is None, bad


@given(st.binary(max_size=200))
def test_parse_never_raises(data):
    parse_message(data, DRONES)


def test_guardian_status_from_the_heartbeat_sends():
    assert guardian_status(None, None, 5.0) == "ok"
    assert guardian_status(errno.ECONNREFUSED, 5.0, 5.0) == "gone"  # nothing bound: dead
    assert guardian_status(errno.ENOENT, 5.0, 5.0) == "gone"
    assert guardian_status(errno.EAGAIN, 5.0, 5.0 + STUCK_AFTER_S - 0.01) == "ok"  # busy
    assert guardian_status(errno.EAGAIN, 5.0, 5.0 + STUCK_AFTER_S) == "stuck"  # hung


def test_heartbeat_sender_sees_the_guardian_go_and_come_back(tmp_path):
    path = str(tmp_path / "hb.sock")
    sender = HeartbeatSender(path)
    sender.beat({})
    assert sender.status == "gone"  # not started yet
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as guardian:
        guardian.bind(path)
        sender.beat({"tello1": True})
        assert sender.status == "ok" and guardian.recv(100) == b"hb 2 tello1:1"
    sender.beat({})  # closed, its socket file left behind (as after kill -9)
    assert sender.status == "gone"
    sender.close()


def test_report_lines_fold_into_one_record_per_takeover():
    lines = [
        '{"drone": "tello1", "event": "hover", "at": 10.3, "since": 10.0, "uncommanded_s": 0.3}',
        '{"drone": "tello1", "event": "land", "at": 10.8, "since": 10.0, "uncommanded_s": 0.3}',
        '{"drone": "tello2", "event": "land", "at": 11.0, "since": 10.2, "uncommanded_s": 0.8}',
        '{"drone": "tello1", "event": "down", "at": 13.0, "since": 10.0, "uncommanded_s": 0.3,'
        ' "how": "ok"}',
        '{"drone": "tello1", "event": "hover", "at": 20.3, "since": 20.0, "uncommanded_s": 0.3}',
        '{"drone": "tello1", "event": "released", "at": 20.5, "since": 20.0, "uncommanded_s": 0.3}',
    ]
    records: dict = {}
    for line in lines:
        rec = parse_report_line(line, DRONES)
        assert rec is not None, line
        fold_report(records, rec)
    assert [(t.drone, t.since_s, t.outcome) for t in records.values()] == [
        ("tello1", 10.0, "landed"),
        ("tello2", 10.2, "landing"),
        ("tello1", 20.0, "released"),
    ]
    assert records[("tello2", 10.2)].landing and records[("tello1", 10.0)].uncommanded_s == 0.3


def test_report_reader_takes_only_whole_new_lines_and_skips_bad_ones(tmp_path):
    path = tmp_path / "report.jsonl"
    report = GuardianReport(str(path), DRONES)
    assert report.poll() == [] and report.latest("tello1", 0.0) is None  # no file yet
    hover = '{"drone": "tello1", "event": "hover", "at": 1.3, "since": 1.0, "uncommanded_s": 0.3}'
    land = hover.replace('"hover"', '"land"')
    path.write_text(hover + "\n" + land[:20])  # the guardian is half way through a line
    assert [t.outcome for t in report.poll()] == ["hovering"]
    with path.open("a") as f:
        f.write(land[20:] + "\nnot json\n" + hover.replace("tello1", "ghost") + "\n")
    assert [t.outcome for t in report.poll()] == ["landing"] and report.bad_lines == 2
    assert report.latest("tello1", 0.5).landing and report.latest("tello1", 1.5) is None
    assert report.poll() == []


@given(st.text(max_size=200))
def test_report_line_parse_never_raises(text):
    parse_report_line(text, DRONES)
