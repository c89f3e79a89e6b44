"""What `groundstation replay` takes from a recording (no bus): only the state the UI shows,
never a setpoint, command or executive input; a truncated file as far as it goes; bad files
(missing, not MCAP, foreign, truncated beyond repair, no run metadata) exit 2 with one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from mcap.writer import Writer
from test_recorder import STAMP, telemetry_payload

from groundstation import keys
from groundstation import messages as m
from groundstation.recorder import logfile
from groundstation.recorder.mcap_log import McapLog
from groundstation.recorder.replay import live_flight_tokens, load_replay

F = "f"
META = {"fleet": F, "mission": "paper-experiment", "mission_text": "name = 'x'"}


def _stamped(msg: m.Message, seq: int) -> bytes:
    return m.encode(m.stamped(msg, src="x", seq=seq, stamp=STAMP + seq * 0.1))


def _flight(path: Path, n: int = 10, flush_every: int = 0) -> list[int]:
    """A recording of `n` periods of telemetry, a pose, and everything a replay must not send
    (setpoint, sensing frame, command audit, invalid telemetry); file size after each flush."""
    sizes = []
    with path.open("wb") as f:
        log = McapLog(f, library="test")
        log.add_metadata("groundstation", {**META, "overrides": json.dumps(["a.b=1"])})
        for i in range(n):
            t = int((STAMP + i * 0.1) * 1e9)
            log.add(keys.telemetry(F, "d1"), telemetry_payload(i), t + 2)
            pose = m.Pose(body="d1", position=m.Vec3(x=0.1 * i, y=0.0, z=1.0))
            log.add(keys.pose(F, "d1"), _stamped(pose, i), t + 1)
            sp = m.FleetSetpoints.for_one("d1", vx=0.1, vy=0.0, vz=0.0, source_stamp=STAMP)
            log.add(keys.setpoints(F), _stamped(sp, i), t + 3)
            cmd = m.DroneCommand(drone="d1", action="land", request_id=f"r{i}")
            audit = m.CommandAudit(key=keys.command(F, "d1"), event="request", request=cmd)
            log.add(keys.audit(keys.command(F, "d1")), _stamped(audit, i), t + 4)
            log.add(keys.telemetry(F, "d1"), b'{"type": "telemetry", "battery_pct": 300}', t + 5)
            if flush_every and (i + 1) % flush_every == 0:
                log.flush()
                f.flush()
                sizes.append(f.tell())
        log.finish()
    return sizes


def test_only_the_displayed_state_is_replayed_in_recording_order(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    _flight(path)
    r = load_replay(path)
    assert r.fleet == F and r.overrides == ["a.b=1"] and r.complete
    assert sorted(r.keys) == [keys.telemetry(F, "d1"), keys.pose(F, "d1")]
    assert len(r.times_s) == 20 and r.times_s == sorted(r.times_s) and r.times_s[0] == 0.0
    assert r.duration_s == pytest.approx(0.9 + 1e-9)
    sent = [json.loads(p)["type"] for p in r.payloads]
    assert sent == ["pose", "telemetry"] * 10  # pose at t+1 ns, telemetry at t+2 ns
    assert r.skipped[keys.setpoints(F)] == 10
    assert r.skipped[keys.audit(keys.command(F, "d1"))] == 10
    assert r.skipped[keys.telemetry(F, "d1")] == 10  # the invalid ones (untyped channel)


def test_a_truncated_recording_is_replayed_as_far_as_it_goes(tmp_path) -> None:
    path = tmp_path / "cut.mcap"
    sizes = _flight(path, n=30, flush_every=10)
    path.write_bytes(path.read_bytes()[: sizes[1] + 100])  # inside the third chunk
    r = load_replay(path)
    assert not r.complete and len(r.times_s) == 40  # the two complete chunks' 20 periods


def test_flight_processes_and_drones_are_what_refuses_a_replay() -> None:
    alive = {f"gs/{F}/alive/{n}" for n in ("ui", "recorder", "tello_driver", "drone/d1")}
    assert live_flight_tokens(alive, F) == ["drone/d1", "tello_driver"]
    assert live_flight_tokens({f"gs/{F}/alive/ui", f"gs/{F}/alive/recorder"}, F) == []


def _foreign(path: Path) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema("std_msgs/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(cid, log_time=1, data=b"\x00\x01", publish_time=1)
        w.finish()


def _hopeless(path: Path) -> None:
    _flight(path, n=3)
    path.write_bytes(path.read_bytes()[:12])  # the magic and a piece of the header


def _no_metadata(path: Path) -> None:
    with path.open("wb") as f:
        log = McapLog(f, library="test")
        log.add(keys.telemetry(F, "d1"), telemetry_payload(0), int(STAMP * 1e9))
        log.finish()


@pytest.mark.parametrize(
    "make, words",
    [
        (None, "no such file"),
        (lambda p: p.write_text("hello\n"), "not an MCAP file"),
        (_foreign, "not a groundstation recording"),
        (_hopeless, "truncated beyond repair"),
        (_no_metadata, "no run metadata"),
    ],
    ids=["missing", "not-mcap", "foreign", "truncated", "no-metadata"],
)
def test_bad_recordings_exit_2_with_one_line(tmp_path, make, words) -> None:
    path = tmp_path / "bad.mcap"
    if make is not None:
        make(path)
    with pytest.raises(logfile.LogFileError, match=words):
        load_replay(path)
    out = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "replay", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stdout == "", out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and str(path) in lines[0], out.stderr


def test_a_start_past_the_end_is_refused(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    _flight(path)
    out = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "replay", str(path), "--start", "5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "past the recording's end" in out.stderr, out.stderr


def test_the_ui_line_says_where_the_replay_is_and_when_it_went_silent() -> None:
    from groundstation.ui.timeline import timeline_html

    st = m.ReplayStatus(
        file="<b>x</b>.mcap", position_s=12.34, duration_s=30.0, speed=4.0, playing=False
    )
    fresh = timeline_html(st, 0.2)
    assert 'data-position="12.340"' in fresh and 'data-playing="0"' in fresh
    assert "paused" in fresh and "&lt;b&gt;x" in fresh and "<b>x</b>" not in fresh
    assert "replay silent 5 s" in timeline_html(st, 5.0)
    ended = timeline_html(m.ReplayStatus(**{**msgspec.structs.asdict(st), "ended": True}), 0.0)
    assert "at the end" in ended
