"""Input generators and checks for fuzzing every decoder (tests/test_fuzz_decoders.py runs a few
thousand cases, `bench/fuzz_decoders.py` hundreds of thousands). Each `check_*` feeds one case to
a decoder and raises :class:`ContractBroken` only if the decoder broke its contract (a non-finite
value let through); any other exception escaping the decoder is a break too and propagates."""

from __future__ import annotations

import functools
import math
from importlib import resources

import msgspec
import numpy as np

from drivers.mocap.adapter import AdapterConfig, RangeAdapter
from drivers.mocap.sources import BodySample, PoseFrame
from drivers.tello.sdk import STATE_KEYS, parse_state_packet
from groundstation import messages as m
from groundstation.algorithms.dtse import RangeFrame
from groundstation.errors import ConfigError
from groundstation.pipeline import build_pipeline
from groundstation.scenario import Scenario, load_scenario, parse_scenario


class ContractBroken(AssertionError):
    """A decoder let through what its contract refuses; the message names what and the input."""


NASTY = ["nan", "inf", "-inf", "1e999", "", "-", "0x10", "1e5", "-99999", "9" * 40, "ok", "1.5.2"]


def tello_packet(rng: np.random.Generator) -> bytes:
    """A state datagram: valid, mutated (nasty values, missing/duplicate keys) or random bytes."""
    kind = rng.integers(0, 4)
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 300)))
    fields = []
    for key in STATE_KEYS:
        value = str(int(rng.integers(-100, 100)))
        if kind >= 2 and rng.random() < 0.2:
            value = str(rng.choice(NASTY))
        if kind == 3 and rng.random() < 0.05:
            continue  # missing key
        fields.append(f"{key}:{value}")
        if kind == 3 and rng.random() < 0.03:
            fields.append(f"{key}:{value}")  # duplicate
    return (";".join(fields) + ";\r\n").encode()


def check_tello_packet(data: bytes) -> None:
    st = parse_state_packet(data, 0.0)
    if st is not None:
        for name in ("pitch_deg", "yaw_deg", "vgx_mps", "battery_pct", "height_m", "baro_m"):
            if not math.isfinite(getattr(st, name)):
                raise ContractBroken(f"state packet gave {name}={getattr(st, name)}: {data!r}")


@functools.cache
def _mission_lines() -> tuple[str, ...]:
    text = (
        resources.files("groundstation") / "scenarios" / "paper-sec5-obstacles.toml"
    ).read_text()
    return tuple(text.splitlines())


def mission_text(rng: np.random.Generator) -> str:
    """A scenario file with a few lines mutated: values replaced, keys renamed or removed."""
    lines = list(_mission_lines())
    for _ in range(int(rng.integers(1, 4))):
        k = int(rng.integers(0, len(lines)))
        line = lines[k]
        op = rng.integers(0, 5)
        if op == 0 and "=" in line:
            key = line.split("=", 1)[0]
            lines[k] = f"{key}= {rng.choice([*NASTY, '[]', '[1,2]', '{}', 'true', '-1', '1e308'])}"
        elif op == 1 and "=" in line:
            lines[k] = "x" + line
        elif op == 2:
            lines[k] = ""
        elif op == 3:
            lines[k] = line.replace("[", "", 1)
        else:
            lines[k] = rng.bytes(12).decode("latin-1")
    return "\n".join(lines)


def check_mission_text(text: str) -> None:
    try:
        sc = parse_scenario(text)
    except ConfigError:
        return
    _check_all_finite(sc)


def _check_all_finite(obj: object) -> None:
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ContractBroken(f"a parsed mission holds {obj}")
    elif isinstance(obj, msgspec.Struct):
        for name in obj.__struct_fields__:
            _check_all_finite(getattr(obj, name))
    elif isinstance(obj, list):
        for item in obj:
            _check_all_finite(item)


class MocapFuzzer:
    """Frames with NaN/inf/huge positions, unknown bodies, occlusion and stamps out of order."""

    def __init__(self, scenario: str = "paper-experiment") -> None:
        self.sc = load_scenario(scenario)
        self.adapter = RangeAdapter(AdapterConfig.from_scenario(self.sc), np.random.default_rng(0))
        self.bodies = [d.body_name for d in self.sc.drones] + [t.body_name for t in self.sc.targets]
        self.t = 1.7e9
        self.k = 0

    def frame(self, rng: np.random.Generator) -> PoseFrame:
        self.k += 1
        self.t += float(rng.choice([0.02, 0.02, 0.0, -0.5, 1e-4, 3.0]))
        names = list(self.bodies) + (["intruder"] if rng.random() < 0.1 else [])
        bodies = {}
        for name in names:
            if rng.random() < 0.05:
                continue
            pos = rng.normal(0, 2, 3)
            if rng.random() < 0.1:
                pos[int(rng.integers(0, 3))] = rng.choice([np.nan, np.inf, -np.inf, 1e300])
            quat = None if rng.random() < 0.5 else rng.normal(0, 1, 4)
            bodies[name] = BodySample(position=pos, quaternion=quat, occluded=rng.random() < 0.05)
        return PoseFrame(stamp=self.t, frame=self.k, bodies=bodies)

    def check(self, frame: PoseFrame) -> None:
        out = self.adapter.process(frame, frame.stamp + 0.001)
        for msg in [*out.poses, *([out.frame] if out.frame is not None else [])]:
            try:
                m.encode(m.stamped(msg, src="fuzz", seq=0, stamp=frame.stamp))  # finite, in range
            except m.InvalidMessage as exc:
                raise ContractBroken(
                    f"the adapter produced an invalid {type(msg).__name__}: {exc}"
                ) from exc


class PipelineFuzzer:
    """Range frames and states with NaN/inf mixed in: no setpoint with a NaN may come out."""

    def __init__(self, scenario: str = "paper-experiment") -> None:
        sc: Scenario = load_scenario(scenario)
        self.sc = sc
        self.pipe = build_pipeline(sc)
        self.n, self.m = len(sc.drones), len(sc.targets)
        self.f = sc.sensing.samples_per_period
        self.tau = 0.0
        self.assigned = False

    def case(self, rng: np.random.Generator):
        pos = rng.normal(0, 2, (self.n, 3))
        vel = rng.normal(0, 1, (self.n, 3))
        samples = np.abs(rng.normal(2, 1, (self.n, self.m, self.f)))
        for arr in (pos, vel, samples):
            mask = rng.random(arr.shape) < 0.05
            arr[mask] = rng.choice([np.nan, np.inf, -np.inf, 1e200], size=int(mask.sum()))
        return pos, vel, RangeFrame(samples, pos[:, :2].copy(), np.full(self.n, 0.005))

    def check(self, case) -> None:
        pos, vel, frame = case
        if not self.assigned:
            self.pipe.assign(pos, frame, np.random.default_rng(0))
            self.assigned = True
        self.tau += 0.05
        out = self.pipe.step(self.tau, 0.05, pos, vel, frame, np.zeros((0, 2)), np.zeros(0))
        ok = np.all(np.isfinite(pos), axis=1)
        sp = out.velocity_setpoint[ok]
        if not np.all(np.isfinite(sp)):
            raise ContractBroken(f"non-finite setpoint left the pipeline: {sp.tolist()}")
