"""The `groundstation` command line as a user runs it (a real subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

GS = [sys.executable, "-m", "groundstation.cli"]

REPORT_KEYS = {
    "scenario",
    "seed",
    "steps",
    "dt_s",
    "drones",
    "targets",
    "estimation_error_m",
    "as_error_m",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "collisions",
    "assignment",
    "cbaa_rounds",
}


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*GS, *args], capture_output=True, text=True, timeout=120)


def test_scenarios_lists_the_builtins():
    out = run("scenarios")
    assert out.returncode == 0
    for name in ("paper-sec5", "paper-sec5-obstacles", "paper-nine-targets", "paper-experiment"):
        assert name in out.stdout


def test_sim_writes_report_and_plot(tmp_path: Path):
    report, plot = tmp_path / "r.json", tmp_path / "p.png"
    out = run(
        "sim",
        "paper-sec5",
        "--seed",
        "2",
        "--steps",
        "60",
        "--json",
        str(report),
        "--plot",
        str(plot),
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(report.read_text())
    assert REPORT_KEYS <= data.keys()
    assert data["steps"] == 60 and data["seed"] == 2 and data["drones"] == 6
    assert {"mean", "p95", "final", "per_target"} <= data["estimation_error_m"].keys()
    assert set(data["assignment"]) == {"t1", "t2", "t3"}
    assert all(len(pair) == 2 for pair in data["assignment"].values())
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["sim", "no-such"], "scenario"),
        (["sim", "paper-sec5", "--set", "sensing.r2_m=-2"], "sensing.r2_m"),
        (["sim", "paper-sec5", "--set", "controller.bogus=1"], "controller.bogus"),
        (["sim", "paper-sec5", "--set", "dt_s=nan"], "dt_s"),
        (["sim", "paper-sec5", "--steps", "-3"], "--steps"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle):
    out = run(*args)
    assert out.returncode == 2
    lines = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and needle in lines[0]
    assert "Traceback" not in out.stderr


def test_real_run_refuses_a_mission_that_cannot_fly(tmp_path: Path):
    text = (
        Path(__file__).resolve().parents[1] / "missions" / "paper-experiment-vicon.toml"
    ).read_text()
    no_address = tmp_path / "m.toml"
    no_address.write_text(text.replace(', address = "192.168.50.13"', ""))
    out = run("run", str(no_address))
    assert out.returncode == 2
    assert "drones[2].address" in out.stderr and "tello3" in out.stderr and "line 14" in out.stderr
    out = run("run", "paper-experiment")  # a sim scenario: no motion capture to fly with
    assert out.returncode == 2 and "mocap.system" in out.stderr
    bad_key = tmp_path / "k.toml"
    bad_key.write_text(text.replace("rate_hz = 20.0", "rate_hertz = 20.0"))
    out = run("dryrun", str(bad_key))
    assert out.returncode == 2 and "mission.rate_hertz" in out.stderr and "line" in out.stderr
