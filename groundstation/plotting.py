"""Figures like the paper's: a top view of the run and the error histories. Matplotlib, Agg."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from groundstation.sim import SimResult


@dataclass(frozen=True)
class LoopSeries:
    """A live run's timing over time (same time axis as the SimResult it is drawn with)."""

    tick_s: np.ndarray  # (K,) time of each executive tick after the first, s
    rate_hz: np.ndarray  # (K,) 1 / the period that ended at that tick
    target_hz: float  # the mission's rate
    latency_s: np.ndarray  # (L,) time of each latency sample (its telemetry's stamp), s
    latency_ms: np.ndarray  # (L,) mocap sample -> rc command leaving the driver, ms


def plot_result(result: SimResult, path: str | Path, loop: LoopSeries | None = None) -> None:
    """Top view (trajectories, true and estimated targets, obstacles, encirclement circles) and
    the DTSE and AS errors over time, in one PNG; with `loop`, also the loop rate and the
    latency over time."""
    sc = result.scenario
    rows = 2 if loop is None else 4
    fig = plt.figure(figsize=(13, 3.25 * rows), constrained_layout=True)
    grid = fig.add_gridspec(rows, 2, width_ratios=[1.15, 1])
    top = fig.add_subplot(grid[:, 0])
    ax_est = fig.add_subplot(grid[0, 1])
    ax_as = fig.add_subplot(grid[1, 1], sharex=ax_est)
    colours = plt.get_cmap("tab10")
    target_of = {int(i): j for j, pair in enumerate(result.pairs) for i in pair if i >= 0}

    for i, did in enumerate(result.drone_ids):
        c = colours(target_of.get(i, 9) % 10) if i in target_of else "0.5"
        xy = result.drone_pos[:, i, :2]
        top.plot(xy[:, 0], xy[:, 1], "-", color=c, lw=0.6, alpha=0.6)
        top.plot(*xy[-1], "^", color=c, ms=7)
        top.annotate(did, xy[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
    for j, tid in enumerate(result.target_ids):
        c = colours(j % 10)
        s = result.target_state[:, j, :2]
        e = result.estimate[:, j, :2]
        top.plot(s[:, 0], s[:, 1], "-", color=c, lw=2.0, label=f"{tid} true")
        top.plot(e[:, 0], e[:, 1], ":", color=c, lw=1.2)
        top.plot(*s[-1], "o", color=c, ms=8)
        if np.all(np.isfinite(e[-1])):
            top.plot(*e[-1], "x", color=c, ms=8)
            top.add_patch(plt.Circle(e[-1], sc.controller.rho_m, fill=False, color=c, ls="--"))
    for o in sc.obstacles:
        top.add_patch(plt.Circle(o.position, max(o.radius, 0.05), color="k"))
        top.add_patch(
            plt.Circle(o.position, o.radius + sc.controller.r_safe_m, fill=False, color="k", lw=0.5)
        )
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title(f"{sc.name}, seed {result.seed}: top view (solid true, dotted estimate)")
    top.legend(fontsize=7, loc="best")

    t = result.time_s
    for j, tid in enumerate(result.target_ids):
        ax_est.plot(t, result.estimation_error_m[:, j], color=colours(j % 10), lw=0.9, label=tid)
        ax_as.plot(t, result.as_error_m[:, j], color=colours(j % 10), lw=0.9, label=tid)
    ax_est.set_ylabel("DTSE position error (m)")
    ax_est.set_title(f"estimator: {sc.estimator.mode}")
    ax_as.set_ylabel("AS error ||(Fx_i - s)+(Fx_g - s)|| (m)")
    ax_as.set_xlabel("time (s)")
    for ax in (ax_est, ax_as):
        ax.grid(alpha=0.3)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.legend(fontsize=7, ncol=3)
    if loop is not None:
        ax_as.set_xlabel("")
        _plot_loop(fig.add_subplot(grid[2, 1], sharex=ax_est), loop, "rate")
        _plot_loop(fig.add_subplot(grid[3, 1], sharex=ax_est), loop, "latency")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_loop(ax, loop: LoopSeries, what: str) -> None:
    if what == "rate":
        ax.plot(loop.tick_s, loop.rate_hz, ".", ms=2, color="0.6", label="each period")
        t = loop.tick_s
        per_s = np.arange(1, t.size + 1) - np.searchsorted(t, t - 1.0, side="right")
        full = t >= t[0] + 1.0 if t.size else t > 0  # a whole second behind it
        ax.plot(t[full], per_s[full], "-", color="k", lw=1.0, label="ticks in the last second")
        ax.axhline(loop.target_hz, color="C3", lw=0.8, ls="--", label=f"{loop.target_hz:g} Hz")
        ax.set_ylabel("executive loop rate (Hz)")
        if loop.rate_hz.size:
            hi = float(np.percentile(loop.rate_hz, 99))
            ax.set_ylim(0, max(1.5 * loop.target_hz, 1.1 * hi))
    else:
        ax.plot(loop.latency_s, loop.latency_ms, ".", ms=2, color="C0", label="each sample")
        if loop.latency_ms.size:
            p99 = float(np.percentile(loop.latency_ms, 99))
            ax.axhline(p99, color="C3", lw=0.8, ls="--", label=f"p99 {p99:.1f} ms")
        ax.set_ylabel("latency mocap -> rc (ms)")
        ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
