"""End to end on the real demo: who may talk on the embedded bus, and what a drone does whoever
talks.

The attack of issue 12: well-formed setpoints asking tello1 for 50/50/20 m/s at 100 Hz for 3 s.
Without credentials nothing joins the hub (a peer that tries gets no link) and the attack moves
nothing; with the viewer identity the hub drops its setpoints, drone commands and operator
commands; with the executive's own identity (read from its environment: a compromised
executive) the driver's envelope keeps tello1 within the mission's speed limit (+10 %) and inside
the geofence. All measured on the sim backend's ground truth. A replayed setpoint is dropped; a
second executive and a second Tello driver are refused at start.
"""

import math
import os
import subprocess
import sys
import threading
import time

import pytest

from groundstation import bus, keys
from groundstation import messages as m
from groundstation.identities import Identity, child_env
from groundstation.scenario import load_scenario
from tests.helpers.demo_harness import DemoRun

BASE_OCTET = 200
ATTACK_S = 3.0
ATTACK_HZ = 100.0
MISSION = load_scenario("paper-experiment")
MOVED_M = 0.3  # the executive-identity attack climbs > 1 m in its 3 s; the orbit stays level


def attack(session, fleet: str, drone: str) -> None:
    pub = bus.Publisher(
        session, keys.setpoints(fleet), m.FleetSetpoints, src="executive", express=True
    )
    t_end = time.monotonic() + ATTACK_S
    while time.monotonic() < t_end:
        pub.put(m.FleetSetpoints.for_one(drone, vx=50, vy=50, vz=20, source_stamp=time.time()))
        time.sleep(1.0 / ATTACK_HZ)
    pub.close()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    with DemoRun(
        tmp_path_factory.mktemp("security"), duration_s=60.0, base_octet=BASE_OCTET
    ) as run:
        assert run.wait_for(lambda r: r.phase() == "encircle", 90.0) is not None, run.output
        time.sleep(3.0)  # a few orbits' worth of steady flight first
        yield run


def truth_since(demo, start: int, drone: str = "tello1") -> list[m.SimDrone]:
    with demo.lock:
        window = [t for _, t in demo.truth_log[start:]]
    return [d for t in window for d in t.drones if d.drone == drone]


def assert_unmoved(demo, start: int, before: m.SetpointCounters) -> None:
    """tello1 kept its level orbit and its driver clamped nothing new: the attack never arrived."""
    samples = truth_since(demo, start)
    assert len(samples) > 50
    z0 = samples[0].position.z
    rise = max(d.position.z for d in samples) - z0
    with demo.lock:
        after = demo.telemetry["tello1"].setpoints
    print(f"rise {rise:.2f} m, counters before {before}, after {after}")
    assert rise < MOVED_M and all(d.phase == "flying" for d in samples[-10:]), samples[-1]
    assert after.clamped_climb == before.clamped_climb
    assert after.clamped_altitude == before.clamped_altitude


def test_nothing_joins_without_credentials_and_its_attack_moves_nothing(demo):
    with pytest.raises(bus.BusError):
        bus.open_session(demo.client_config(None))
    with pytest.raises(bus.BusError):
        bus.open_session(demo.client_config(Identity("executive", "guessed")))
    # A peer opens without a handshake, but the hub refuses its link: it reaches no one.
    with bus.open_session(bus.BusConfig.peer(hub_port=demo.hub)) as rogue:
        assert not bus.wait_for_peers(rogue, 1, 2.0)
        with demo.lock:
            start, before = len(demo.truth_log), demo.telemetry["tello1"].setpoints
        attack(rogue, demo.fleet, "tello1")
    time.sleep(1.0)  # the drone's lag: whatever it was told, it has done by now
    assert_unmoved(demo, start, before)


def test_a_viewer_cannot_command(demo):
    cmd = m.DroneCommand(drone="tello1", action="emergency", request_id="viewer-estop")
    land = m.OperatorCommand(action="land_all", request_id="viewer-land", operator="viewer")
    with bus.open_session(demo.client_config(demo.identity("viewer"))) as viewer:
        with demo.lock:
            start, before = len(demo.truth_log), demo.telemetry["tello1"].setpoints
        attack(viewer, demo.fleet, "tello1")
        for key, msg, reply in (
            (keys.command(demo.fleet, "tello1"), cmd, m.CommandAck),
            (keys.operator_command(demo.fleet), land, m.OperatorAck),
        ):
            req = bus.Requester(viewer, key, type(msg), reply, src="viewer", timeout_s=2.0)
            assert req.request(msg) is None, key
    assert_unmoved(demo, start, before)
    assert demo.phase() == "encircle"


def test_no_password_on_a_command_line_or_in_a_log(demo):
    stolen = {
        demo.stolen_identity(mod).password for mod in ("groundstation.executive", "drivers.tello")
    }
    for pid in demo.children_alive():
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmdline = fh.read().decode(errors="replace")
        assert not any(pw in cmdline for pw in stolen), cmdline
    for log in demo.log_dir.iterdir():
        assert not any(pw in log.read_text(errors="replace") for pw in stolen), log
    for tool in demo.credentials_dir.iterdir():
        assert os.stat(tool).st_mode & 0o777 == 0o600, tool
    assert demo.identity("viewer").password not in stolen


def test_attack_as_the_executive_leaves_the_drone_in_the_envelope(demo):
    """A compromised executive: its identity, read from its environment as any process of the
    same user can, passes the hub; the driver's envelope is what bounds the drone."""
    with bus.open_session(
        demo.client_config(demo.stolen_identity("groundstation.executive"))
    ) as ex:
        with demo.lock:
            start = len(demo.truth_log)
        attack(ex, demo.fleet, "tello1")
    time.sleep(1.0)  # the drone's lag: whatever it was told, it has done by now
    with demo.lock:
        counters = demo.telemetry["tello1"].setpoints
    samples = truth_since(demo, start)
    assert len(samples) > 50
    top = max(math.hypot(d.velocity.x, d.velocity.y) for d in samples)
    high = max(d.position.z for d in samples)
    fence = MISSION.geofence()
    inside = all(
        fence[0] <= d.position.x <= fence[1] and fence[2] <= d.position.y <= fence[3]
        for d in samples
    )
    print(
        f"attack: max speed {top:.2f} m/s, max height {high:.2f} m, inside fence {inside}, "
        f"counters {counters}"
    )
    assert top <= MISSION.vehicle.max_speed_mps * 1.1
    assert high <= fence[5] and inside
    assert counters.clamped_speed > 0 and counters.clamped_climb > 0


def test_a_replayed_setpoint_is_dropped(demo):
    got: list[bytes] = []
    ready = threading.Event()

    def grab(sample) -> None:
        if not ready.is_set():
            got.append(sample.payload.to_bytes())
            ready.set()

    sub = demo.session.declare_subscriber(keys.setpoints(demo.fleet), grab)
    assert ready.wait(5.0)
    sub.undeclare()
    with demo.lock:
        before = demo.telemetry["tello2"].setpoints
    # Replayed with the executive's own identity (a viewer's would not even reach the driver).
    with bus.open_session(
        demo.client_config(demo.stolen_identity("groundstation.executive"))
    ) as ex:
        ex.put(keys.setpoints(demo.fleet), got[0])  # seq already used
        time.sleep(0.5)
        ex.put(keys.setpoints(demo.fleet), got[0])  # and now stale as well
        assert demo.wait_for(
            lambda r: r.telemetry["tello2"].setpoints.dropped > before.dropped + 1, 3.0
        ), demo.telemetry["tello2"].setpoints


@pytest.mark.parametrize(
    "module", ["groundstation.executive", "drivers.tello"], ids=["executive", "tello_driver"]
)
def test_a_second_executive_or_driver_is_refused(demo, module):
    """Even with the running one's identity (so the hub lets it in), the liveliness check holds."""
    argv = [sys.executable, "-m", module, "--mission", "paper-experiment"]
    argv += ["--bus-mode", "client", "--connect", f"tcp/127.0.0.1:{demo.hub}"]
    if module == "drivers.tello":
        argv += ["--loopback-base", str(BASE_OCTET), "--state-port", "0", "--command-port", "0"]
    env = child_env(os.environ, demo.stolen_identity(module))
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 2, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "already runs" in errors[0], done.stderr


def test_the_run_ends_well(demo):
    report = demo.finish()
    assert report is not None, demo.output
    print(f"report: collisions {report['collisions']}, min sep {report['min_separation_m']}")
    assert report["final_phase"] == "done"
