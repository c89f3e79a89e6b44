"""Figures like the paper's: a top view of the run and the error histories. Matplotlib, Agg."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from groundstation.sim import SimResult


def plot_result(result: SimResult, path: str | Path) -> None:
    """Top view (trajectories, true and estimated targets, obstacles, encirclement circles) and
    the DTSE and AS errors over time, in one PNG."""
    sc = result.scenario
    fig = plt.figure(figsize=(13, 6.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.15, 1])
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
    fig.savefig(path, dpi=110)
    plt.close(fig)
