"""`groundstation plot FILE.mcap OUT.png`: the figures of `sim --plot`, from a recording.

The executive's published state (``exec/state``) already holds what the figures need at every
tick: drone positions, per-target estimates, truth (when known) and both errors. This turns those
into a :class:`~groundstation.sim.SimResult` so :func:`groundstation.plotting.plot_result` draws
a flight exactly as it draws a batch simulation.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
from mcap.records import Channel, Message, Metadata

from groundstation import messages as m
from groundstation.clearance import Clearance
from groundstation.recorder import logfile
from groundstation.recorder.mcap_log import METADATA_NAME
from groundstation.scenario import Scenario
from groundstation.sim import Avoidance, SimResult


def _states(path: Path) -> tuple[Scenario, int, list[tuple[float, m.ExecutiveState]]]:
    scenario: Scenario | None = None
    seed = 0
    exec_channels: set[int] = set()
    states: list[tuple[float, m.ExecutiveState]] = []
    stats = m.DecodeStats("recording")
    for record, _ in logfile.read_records(path):
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            scenario = msgspec.json.decode(record.metadata["parameters"], type=Scenario)
            seed = int(record.metadata.get("seed") or 0)
        elif isinstance(record, Channel) and record.topic.endswith("/exec/state"):
            exec_channels.add(record.id)
        elif isinstance(record, Message) and record.channel_id in exec_channels:
            st = m.decode(record.data, m.ExecutiveState, stats)
            if st is not None:
                states.append((record.log_time / 1e9, st))
    if scenario is None:
        raise logfile.LogFileError(f"{path}: no run metadata (parameters) in the recording")
    if not states:
        raise logfile.LogFileError(f"{path}: no executive state recorded; nothing to plot")
    return scenario, seed, states


def result_from_recording(path: str | Path) -> SimResult:
    """The recorded flight as a SimResult (fields the figures do not use are NaN or empty)."""
    sc, seed, states = _states(Path(path))
    drones = [d.id for d in sc.drones]
    targets = [t.id for t in sc.targets]
    k, n, mm = len(states), len(drones), len(targets)
    pos = np.full((k, n, 3), np.nan)
    truth = np.full((k, mm, 4), np.nan)
    est = np.full((k, mm, 4), np.nan)
    est_err = np.full((k, mm), np.nan)
    as_err = np.full((k, mm), np.nan)
    di, ti = {d: i for i, d in enumerate(drones)}, {t: j for j, t in enumerate(targets)}
    t0 = states[0][0]
    for row, (_, st) in enumerate(states):
        for d in st.drones:
            if d.drone in di and d.position is not None:
                pos[row, di[d.drone]] = (d.position.x, d.position.y, d.position.z)
        for e in st.estimates:
            j = ti.get(e.target)
            if j is None:
                continue
            est[row, j] = (e.x, e.y, e.vx, e.vy)
            if e.true_x is not None and e.true_y is not None:
                truth[row, j, :2] = (e.true_x, e.true_y)
            est_err[row, j] = np.nan if e.estimation_error_m is None else e.estimation_error_m
            as_err[row, j] = np.nan if e.as_error_m is None else e.as_error_m
    final = states[-1][1].assignment
    for _, st in reversed(states):  # the last complete assignment (landing clears none)
        if st.assignment:
            final = st.assignment
            break
    pairs = np.full((mm, 2), -1, dtype=int)
    for t, ds in final.items():
        if t in ti:
            for slot, d in enumerate(ds[:2]):
                pairs[ti[t], slot] = di.get(d, -1)
    times = np.array([t - t0 for t, _ in states])
    return SimResult(
        scenario=sc,
        seed=seed,
        dt_s=float(np.median(np.diff(times))) if k > 1 else sc.dt_s,
        time_s=times,
        drone_pos=pos,
        target_state=truth,
        estimate=est,
        covariance=np.full((k, mm, 4, 4), np.nan),
        estimation_error_m=est_err,
        as_error_m=as_err,
        nees=np.full((k, mm), np.nan),
        track_lost=np.zeros((k, mm), dtype=bool),
        min_separation_m=float("nan"),
        min_obstacle_clearance_m=float("nan"),
        collisions=0,
        along_path=Clearance(n, np.zeros((0, 2)), np.zeros(0), sc.controller.r_safe_m),
        avoidance=Avoidance(0, float("nan"), 0, 0, 0),
        pairs=pairs,
        cbaa_rounds=states[-1][1].cbaa_rounds,
        cbaa_messages=0,
        cbaa_converged=bool(final),
        uncovered=[],
        spares=[],
    )


def cmd_plot(path: str, out: str) -> int:
    """Write the figures of the recorded flight to `out` (PNG)."""
    from groundstation.plotting import plot_result

    result = result_from_recording(path)
    plot_result(result, out)
    finite = np.isfinite(result.estimation_error_m)
    print(
        json.dumps(
            {
                "wrote": out,
                "states": int(result.time_s.size),
                "duration_s": float(result.time_s[-1]),
                "estimates": int(finite.sum()),
            }
        )
    )
    return 0
