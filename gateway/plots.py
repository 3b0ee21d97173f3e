"""Figures a control engineer wants to look at (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hydraulic_hil_dbc.values import PARAMETER_NAMES  # noqa: E402

from .config import THETA_UNITS
from .simulate import RunResult  # noqa: E402

_LABELS = {"I": "I", "f": "f", "Bf": "B_f", "d1n": "d_{1n}", "G0": "G_0", "inv_beta": "1/\\beta",
           "d21n": "d_{21n}", "d22n": "d_{22n}"}


def _finish_parameter_axis(ax, i: int, truth: float | None) -> None:
    """Title, true value and style of the axis of parameter ``PARAMETER_NAMES[i]``."""
    if truth is not None:
        ax.axhline(truth, color="k", ls=":", lw=1, label="true")
    ax.set_title(f"${_LABELS[PARAMETER_NAMES[i]]}$ ({THETA_UNITS[i]})", fontsize=10)
    ax.set_xlabel("t (s)", fontsize=8)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    if i == 0:
        ax.legend(fontsize=7)


def not_in_control(t_s: np.ndarray, angle_rad: np.ndarray) -> list[tuple[float, float]]:
    """The spans ``(start, end)`` (s) of a trace where the loop was not in control (its
    angle is NaN: a safe state, or before the first sample in control)."""
    out = np.isnan(angle_rad)
    if not out.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], out.astype(np.int8), [0]))))
    last = len(t_s) - 1
    return [(float(t_s[a]), float(t_s[min(b, last)])) for a, b in zip(edges[::2], edges[1::2])]


def _mark_not_in_control(axes, run: RunResult) -> None:
    spans = not_in_control(run.trace.t_s, run.trace.angle_rad)
    for ax in axes:
        for i, (a, b) in enumerate(spans):
            ax.axvspan(a, b, color="tab:red", alpha=0.15, lw=0,
                       label="safe state / not in control" if i == 0 else None)


def plot_runs(runs: Sequence[RunResult], path: str | Path) -> None:
    """Tracking error of every run on one axis (paper Fig. 4b), and each parameter
    estimate against its true value (paper Fig. 3)."""
    fig = plt.figure(figsize=(13, 10), layout="constrained")
    grid = fig.add_gridspec(4, 4, height_ratios=(1.2, 1, 1, 0.8))
    ax_ref = fig.add_subplot(grid[0, :2])
    ax_err = fig.add_subplot(grid[0, 2:])
    first = runs[0].trace
    ax_ref.plot(first.t_s, first.reference_rad, "k", lw=1, label="reference")
    for run in runs:
        ax_ref.plot(run.trace.t_s, run.trace.angle_rad, lw=0.8, ls="--",
                    label=f"{run.controller.upper()}")
        e = np.abs(run.error_rad)
        peak = f"max {np.nanmax(e):.2e} rad" if np.isfinite(e).any() else "never in control"
        ax_err.plot(run.trace.t_s, run.error_rad, lw=0.8,
                    label=f"{run.controller.upper()} ({peak})")
    if runs[0].sensing == "can":  # on the bus: where the supervisor held the valve
        _mark_not_in_control((ax_ref, ax_err), runs[0])
    ax_ref.set(title="Point-to-point trajectory", xlabel="t (s)", ylabel="q (rad)")
    ax_ref.legend(loc="upper right", fontsize=8)
    title = "Tracking error over CAN" if runs[0].sensing == "can" else \
        f"Tracking error, {runs[0].sensing} sensing"
    ax_err.set(title=title, xlabel="t (s)",
               ylabel="q - q_d (rad)")
    ax_err.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
    ax_err.legend(loc="upper right", fontsize=8)
    ax_err.grid(alpha=0.3)
    for i, name in enumerate(PARAMETER_NAMES):
        ax = fig.add_subplot(grid[1 + i // 4, i % 4])
        for run in runs:
            ax.plot(run.trace.t_s, run.trace.theta[:, i], lw=1, label=run.controller.upper())
        _finish_parameter_axis(ax, i, runs[0].true_theta.get(name) if runs[0].true_theta
                               else None)
    ax = fig.add_subplot(grid[3, :])
    for run in runs:
        ax.plot(run.trace.t_s, run.trace.command_v, lw=0.6, label=run.controller.upper())
    ax.set(title="Valve command", xlabel="t (s)", ylabel="u (V)")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_analysis(result, path: str | Path) -> None:
    """``gateway analyze``: each estimate over time (the replayed online estimator, the
    online estimates from the log, the batch value with its 95 % band, the true value
    where the log has it), the excitation, and the batch fit's residuals.

    ``result`` is a :class:`gateway.analysis.Analysis`.
    """
    s = result.summary()
    fig = plt.figure(figsize=(13, 11), layout="constrained")
    grid = fig.add_gridspec(4, 4)
    for i, name in enumerate(PARAMETER_NAMES):
        ax = fig.add_subplot(grid[i // 4, i % 4])
        row = s["parameters"][i]
        ax.plot(result.t_s, result.theta[:, i], lw=1, label="online estimator, replayed")
        hit = result.online_index == i
        if hit.any():
            ax.plot(result.online_t_s[hit], result.online_value[hit], ".", ms=2, alpha=0.5,
                    label="online, from the log")
        b, u = row["batch"], row["uncertainty_95"]
        ax.axhline(b, color="C3", lw=1, label="batch fit")
        ax.axhspan(b - u, b + u, color="C3", alpha=0.15, lw=0)
        _finish_parameter_axis(ax, i, row.get("true"))
    ax = fig.add_subplot(grid[2, :])
    ex = np.where(result.excitation > 0.0, result.excitation, np.nan)  # log axis
    ax.semilogy(result.excitation_t_s, ex[:, 0], lw=1, label="P1 (force)")
    ax.semilogy(result.excitation_t_s, ex[:, 1], lw=1, label="P2 (flow)")
    ax.set(title="Excitation: $\\lambda_{min}(P)$", xlabel="t (s)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    for j, (title, unit) in enumerate((("force regression", "N m"),
                                       ("flow regression", "m^2/s"))):
        ax = fig.add_subplot(grid[3, 2 * j:2 * j + 2])
        ax.plot(result.residual_t_s, result.residuals[:, j], lw=0.5)
        ax.set(title=f"Batch residuals, {title}", xlabel="t (s)", ylabel=unit)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
        ax.grid(alpha=0.3)
    fig.suptitle(f"{result.source}: offline estimation", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
