"""The replay's scheduler (groundstation/recorder/timeline.py) on a virtual clock: which recorded
message goes out when, under play, pause, seek, speed and a start offset."""

from __future__ import annotations

import pytest

from groundstation.errors import ConfigError
from groundstation.recorder.timeline import Timeline

# Two channels: 0 every 0.1 s from 0.0 (a pose), 1 every 0.5 s from 0.05 (a state).
TIMES = sorted(
    [(round(0.1 * k, 3), 0) for k in range(31)] + [(0.05 + 0.5 * k, 1) for k in range(6)]
)
T = [t for t, _ in TIMES]
C = [c for _, c in TIMES]


def _run(tl: Timeline, t0: float, t1: float, dt: float = 0.01) -> list[tuple[float, int]]:
    """(clock time, index) of every message due while the clock steps from t0 to t1."""
    out = []
    n = round((t1 - t0) / dt)
    for k in range(n + 1):
        now = t0 + k * dt
        out += [(now, i) for i in tl.due(now)]
    return out


def test_plays_every_message_once_in_order_at_its_time() -> None:
    tl = Timeline(T, C, now=100.0, hold_period_s=0)
    sent = _run(tl, 100.0, 104.0)
    assert [i for _, i in sent] == list(range(len(T)))
    for now, i in sent:  # due at 100 + t, sent at the first clock step at or after it
        assert 0.0 <= now - (100.0 + T[i]) < 0.01 + 1e-9
    assert tl.status(104.0).ended and not tl.status(104.0).playing
    assert tl.position(104.0) == tl.duration_s == 3.0


def test_speed_scales_the_schedule() -> None:
    tl = Timeline(T, C, now=0.0, speed=4.0, hold_period_s=0)
    sent = _run(tl, 0.0, 1.0, dt=0.005)
    assert [i for _, i in sent] == list(range(len(T)))
    for now, i in sent:
        assert 0.0 <= now - T[i] / 4.0 < 0.005 + 1e-9
    assert sent[-1][0] == pytest.approx(0.75, abs=0.006)


def test_a_speed_change_keeps_the_position_and_changes_the_rate() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0)
    tl.due(1.0)
    tl.set_speed(2.0, 1.0)
    assert tl.position(1.0) == pytest.approx(1.0)
    assert tl.position(1.5) == pytest.approx(2.0)
    with pytest.raises(ConfigError):
        tl.set_speed(0.0, 2.0)


def test_pause_stops_the_schedule_and_play_goes_on_from_there() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0)
    before = _run(tl, 0.0, 1.0)
    tl.pause(1.0)
    assert _run(tl, 1.0, 5.0) == []  # four seconds paused: nothing
    assert tl.position(5.0) == pytest.approx(1.0)
    tl.play(5.0)
    after = _run(tl, 5.0, 8.0)
    assert [i for _, i in before + after] == list(range(len(T)))
    first = after[0]
    assert T[first[1]] > 1.0 and first[0] - 5.0 == pytest.approx(T[first[1]] - 1.0, abs=0.011)


def test_paused_the_picture_is_resent_for_the_display() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0.5)
    _run(tl, 0.0, 1.2)
    tl.pause(1.2)
    held = _run(tl, 1.21, 2.5)
    times = sorted({now for now, _ in held})
    assert times == pytest.approx([1.7, 2.2], abs=0.011)  # every 0.5 s while paused
    for now in times:  # each time: the newest of each channel at 1.2 s, nothing newer
        assert sorted(i for t, i in held if t == now) == sorted([T.index(1.2), T.index(1.05)])


def test_seek_shows_the_newest_of_each_channel_then_goes_on() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0)
    _run(tl, 0.0, 2.5)  # played up to 2.5 s
    tl.seek(0.77, 2.5)  # back
    picture = tl.due(2.5)
    assert [(T[i], C[i]) for i in picture] == [(0.55, 1), (0.7, 0)]
    rest = _run(tl, 2.51, 6.0)
    assert [T[i] for _, i in rest][:3] == [0.8, 0.9, 1.0]
    assert rest[0][0] == pytest.approx(2.5 + 0.03, abs=0.011)
    tl.seek(99.0, 6.0)  # clamped to the end
    assert tl.position(6.0) == tl.duration_s
    assert [T[i] for i in tl.due(6.0)] == [2.55, 3.0]


def test_seek_while_paused_shows_that_instant_and_stays_paused() -> None:
    tl = Timeline(T, C, now=0.0, playing=False, hold_period_s=0)
    assert [T[i] for i in tl.due(0.0)] == [0.0]  # the picture at the start
    tl.seek(2.0, 1.0)
    assert [T[i] for i in tl.due(1.0)] == [1.55, 2.0]
    assert _run(tl, 1.0, 3.0) == [] and tl.position(3.0) == 2.0


def test_start_offset_begins_with_the_picture_at_that_time() -> None:
    tl = Timeline(T, C, now=10.0, start_s=1.5, hold_period_s=0)
    first = tl.due(10.0)
    assert [(T[i], C[i]) for i in first] == [(1.05, 1), (1.5, 0)]  # each channel's newest
    sent = _run(tl, 10.0, 12.0)
    assert [T[i] for _, i in sent] == [t for t in T if t > 1.5]
    assert all(0.0 <= now - 10.0 - (T[i] - 1.5) < 0.01 + 1e-9 for now, i in sent)


def test_play_after_the_end_starts_again_and_wake_at_says_when() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0)
    assert tl.wake_at(0.0) == 0.0  # the start picture is pending
    tl.due(0.0)
    assert tl.wake_at(0.0) == pytest.approx(0.05)
    _run(tl, 0.0, 3.1)
    assert tl.status(3.1).ended
    tl.play(4.0)
    assert [T[i] for i in tl.due(4.0)] == [0.0]
    tl.pause(4.0)
    assert tl.wake_at(4.0) == float("inf")  # paused, no hold: nothing until a control


def test_late_s_says_how_overdue_a_batch_went_out() -> None:
    tl = Timeline(T, C, now=0.0, hold_period_s=0)
    tl.due(0.0)
    tl.due(0.42)  # 0.05, 0.1, ..., 0.4 were due; the oldest 0.37 s ago
    assert tl.late_s == pytest.approx(0.37)
    tl.due(0.5)
    assert tl.late_s == pytest.approx(0.0)
