"""Figures a control engineer wants to look at (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .config import THETA_NAMES, THETA_UNITS  # noqa: E402
from .simulate import RunResult  # noqa: E402

_LABELS = {"I": "I", "f": "f", "Bf": "B_f", "d1n": "d_{1n}", "inv_beta": "1/\\beta",
           "d21n": "d_{21n}", "d22n": "d_{22n}"}


def plot_runs(runs: Sequence[RunResult], path: str | Path) -> None:
    """Tracking error of every run on one axis (paper Fig. 4b), and each parameter
    estimate against its true value (paper Fig. 3)."""
    fig = plt.figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(3, 4)
    ax_ref = fig.add_subplot(grid[0, :2])
    ax_err = fig.add_subplot(grid[0, 2:])
    first = runs[0].trace
    ax_ref.plot(first.t_s, first.reference_rad, "k", lw=1, label="reference")
    for run in runs:
        ax_ref.plot(run.trace.t_s, run.trace.angle_rad, lw=0.8, ls="--",
                    label=f"{run.controller.upper()}")
        ax_err.plot(run.trace.t_s, run.error_rad, lw=0.8,
                    label=f"{run.controller.upper()} (max {np.nanmax(abs(run.error_rad)):.2e} rad)")
    ax_ref.set(title="Point-to-point trajectory", xlabel="t (s)", ylabel="q (rad)")
    ax_ref.legend(loc="upper right", fontsize=8)
    title = "Tracking error over CAN" if runs[0].sensing == "can" else \
        f"Tracking error, {runs[0].sensing} sensing"
    ax_err.set(title=title, xlabel="t (s)",
               ylabel="q - q_d (rad)")
    ax_err.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
    ax_err.legend(loc="upper right", fontsize=8)
    ax_err.grid(alpha=0.3)
    for i, name in enumerate(THETA_NAMES):
        ax = fig.add_subplot(grid[1 + i // 4, i % 4])
        for run in runs:
            ax.plot(run.trace.t_s, run.trace.theta[:, i], lw=1, label=run.controller.upper())
        truth = runs[0].true_theta.get(name) if runs[0].true_theta else None
        if truth is not None:
            ax.axhline(truth, color="k", ls=":", lw=1, label="true")
        ax.set_title(f"${_LABELS[name]}$ ({THETA_UNITS[i]})", fontsize=10)
        ax.set_xlabel("t (s)", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[2, 3])
    for run in runs:
        ax.plot(run.trace.t_s, run.trace.command_v, lw=0.6, label=run.controller.upper())
    ax.set(title="Valve command", xlabel="t (s)", ylabel="u (V)")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
