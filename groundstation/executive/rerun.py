"""Re-run a flight through the executive core, offline: the what-if of a recorded flight.

The live executive publishes, per tick, every input it applied and when (ExecutiveTick). Given
those tick records and the recorded messages they name, `rerun` feeds a fresh ExecutiveCore
the same inputs at the same times and ticks it at the same times, as fast as it can. With the
mission unchanged it repeats the recorded setpoints exactly; with parameters changed
(`--set`), `compare` says how the decisions moved. Pure: no bus, no clock, no files.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from groundstation import messages as m
from groundstation.errors import GroundStationError
from groundstation.executive.core import ExecutiveCore, TickOutput
from groundstation.scenario import Scenario

MessageKey = tuple[str, str, str, int]  # (kind, key, src, seq): seq is per publisher and key


class RerunError(GroundStationError):
    """The recording cannot be re-run (a tick names a message that is not in it, ...)."""


@dataclass
class RerunResult:
    outputs: list[TickOutput]
    report: dict
    missing_inputs: int = 0  # named by a tick record but absent from the recording
    inexact_ticks: int = 0  # tick records that dropped inputs (not re-run exactly)
    named: dict[str, int] = field(default_factory=dict)  # inputs named by the ticks, per kind
    missing: dict[str, int] = field(default_factory=dict)  # of those, absent, per kind


def index_messages(
    frames: Iterable[m.SensingFrame],
    telemetry: Iterable[m.DroneTelemetry],
    operator: Iterable[m.OperatorCommand] = (),
) -> dict[MessageKey, m.Message]:
    """The recorded messages by (kind, key, src, seq), as tick records name them."""
    out: dict[MessageKey, m.Message] = {}
    for msg in frames:
        out[("frame", "", msg.src, msg.seq)] = msg
    for msg in telemetry:
        out[("telemetry", msg.drone, msg.src, msg.seq)] = msg
    for cmd in operator:
        out[("operator", cmd.drone or "", cmd.src, cmd.seq)] = cmd
    return out


def rerun(
    mission: Scenario,
    ticks: Iterable[m.ExecutiveTick],
    messages: Mapping[MessageKey, m.Message],
    *,
    seed: int,
    auto: bool,
    started_at: float,
) -> RerunResult:
    """Drive a fresh core with the recorded inputs and tick times."""
    core = ExecutiveCore(mission, auto=auto, seed=seed, started_at=started_at)
    outputs: list[TickOutput] = []
    inexact = 0
    named: dict[str, int] = {}
    missing: dict[str, int] = {}
    for tick in ticks:
        inexact += tick.inputs_dropped > 0
        for u in tick.inputs:
            named[u.kind] = named.get(u.kind, 0) + 1
            if u.kind == "ack":
                core.on_ack(u.key, u.action, u.ok, u.text, u.received_s)
                continue
            if u.kind == "warning":
                core.warn(u.text, u.received_s)
                continue
            name = (u.kind, u.key, u.src, u.seq)
            if u.kind == "operator" and name not in messages:
                # An operator command not recorded as a message: rebuilt from the tick record.
                cmd = m.OperatorCommand(
                    action=u.action, drone=u.key or None, request_id="rerun", operator=u.text
                )
                core.on_operator(cmd, u.received_s)
                core.take_commands()
                continue
            msg = messages.get(name)
            if msg is None:
                missing[u.kind] = missing.get(u.kind, 0) + 1
                continue
            if u.kind == "frame":
                core.on_frame(msg, u.received_s)  # type: ignore[arg-type]
            elif u.kind == "telemetry":
                core.on_telemetry(msg, u.received_s)  # type: ignore[arg-type]
            elif u.kind == "operator":
                core.on_operator(msg, u.received_s)  # type: ignore[arg-type]
                core.take_commands()
        outputs.append(core.tick(tick.now_s, tick.wall_s))
    return RerunResult(outputs, core.report(), sum(missing.values()), inexact, named, missing)


@dataclass
class Comparison:
    setpoint_max_abs_diff: float  # m/s, over every setpoint both runs sent
    setpoints_compared: int
    setpoints_only_in_one: int  # sent by one run and not the other (recording gaps included)
    assignment_changes: int  # ticks whose assignment differs
    estimate_max_diff_m: float  # largest distance between the two runs' target estimates
    series: dict = field(default_factory=dict)  # per tick, for plots

    def as_dict(self) -> dict:
        return {
            "setpoint_max_abs_diff": self.setpoint_max_abs_diff,
            "setpoints_compared": self.setpoints_compared,
            "setpoints_only_in_one": self.setpoints_only_in_one,
            "assignment_changes": self.assignment_changes,
            "estimate_max_diff_m": self.estimate_max_diff_m,
        }


def compare(
    recorded_setpoints: Mapping[int, Mapping[str, tuple[float, float, float]]],
    recorded_states: Mapping[int, m.ExecutiveState],
    rerun_outputs: list[TickOutput],
) -> Comparison:
    """A re-run's outputs against what was recorded, matched by the executive's publishers'
    sequence numbers: the n-th tick that sent setpoints is seq n of ``exec/setpoints``, tick k's
    state is seq k of ``exec/state`` (both start at 0). Clock-free, and a message the recording
    lacks is simply not compared."""
    diff, compared, alone, changes, est = 0.0, 0, 0, 0, 0.0
    sent = 0  # ticks that sent setpoints so far
    t_sp, rec_sp, new_sp = [], [], []
    for k, out in enumerate(rerun_outputs):
        rec_row = {}
        if out.setpoints:
            recorded = recorded_setpoints.get(sent, {})
            sent += 1
            for d, v in out.setpoints.items():
                rec = recorded.get(d)
                if rec is None:
                    alone += 1
                    continue
                rec_row[d] = rec
                diff = max(diff, float(np.max(np.abs(np.array(rec) - np.array(v)))))
                compared += 1
        t_sp.append(out.consumed.now_s)
        rec_sp.append(rec_row)
        new_sp.append(out.setpoints)
        state = recorded_states.get(k)
        if state is None:
            continue
        if state.assignment != out.state.assignment:
            changes += 1
        mine = {e.target: (e.x, e.y) for e in out.state.estimates}
        for e in state.estimates:
            if e.target in mine:
                est = max(est, float(np.hypot(e.x - mine[e.target][0], e.y - mine[e.target][1])))
    # Recorded but never re-sent (every compared setpoint used one recorded entry).
    alone += sum(len(v) for v in recorded_setpoints.values()) - compared
    series = {"t": t_sp, "recorded": rec_sp, "rerun": new_sp}
    return Comparison(diff, compared, alone, changes, est, series)
