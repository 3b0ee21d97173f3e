"""Offline parameter estimation from a recorded run: the online estimator replayed, and
an independent batch least-squares fit on the same regressors.

Replay
------
The samples of a :class:`~gateway.recording.Run` go through the gateway's own code in
the order the online loop used it: :class:`~gateway.timing.SampleChecks` (implausible
samples are skipped, a low supply changes the valve map), the
:class:`~gateway.measurement.SampleFeed` (observer, lost samples, restarts) and
:meth:`gateway.controller.Diarc.replay` (the estimator's update with the recorded held
command; the model's acceleration for the observer while the gateway was in control).
With the same configuration, the replayed ``theta_hat`` is the online one, to the
float32 rounding of the ParameterEstimate frame.

Batch fit
---------
Each update leaves the filtered regressions ``tau_1f = phi_1f^T theta[0:5]`` and
``tau_2f = phi_2f^T theta[5:8]`` (see :mod:`gateway.estimator`). Stacking every sample
after the filters' start-up (``WARMUP_FILTER_CONSTANTS`` filter time constants after
each (re)start) gives two linear least-squares problems, solved with the estimator's
bounds ``theta_min <= theta <= theta_max`` by :func:`scipy.optimize.lsq_linear`.

The force regression uses the rows in which the boom moves (``|H[q']|`` at least
``MOVING_FRICTION_WIDTHS`` friction smoothing widths): at rest the friction regressor
``s(q')`` is the sign of the velocity estimate's noise, which biases ``f``.

Pressure noise is noise in the flow regression's regressor ``H[FL']``, which biases
``1/beta`` towards zero (errors in variables). Its variance is bounded from the data:
the 4th difference of each pressure series gives an upper bound ``sigma_max`` (white
noise plus whatever fast pressure motion the loop itself makes), and the noise in
``H[FL']`` is that times the filter's noise gain. The fit with the full correction
(``A^T A - n sigma_phi^2 e0 e0^T``) and the fit without bracket the estimate; the
midpoint is reported, and half their distance is a systematic uncertainty added to the
statistical one in quadrature.

Uncertainty: the filtered residuals are strongly correlated in time (the filter alone
spans tens of samples), so the plain ``s^2 (A^T A)^-1`` would be far too small. The
covariance is the Newey-West (Bartlett kernel) sandwich
``H^-1 S H^-1`` with ``H = A^T A`` and ``S`` the long-run covariance of ``a_i e_i``
over ``HAC_LAG_FILTER_CONSTANTS`` filter time constants of lags; the reported
uncertainty is 1.96 of its standard deviations (95 %).

Also reported: the excitation ``lambda_min`` of the estimator's ``P1`` and ``P2`` over
time, and each parameter's convergence time: from when on the replayed estimate stays
within ``CONVERGED_FRACTION`` of the batch value, or within the batch value's
uncertainty where that is wider (None: it never settles there).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.linalg import cho_solve, solve_triangular
from scipy.optimize import lsq_linear

from .actuator import Actuator
from .config import FILTER_PERIODS, N_MECH, N_THETA, THETA_NAMES, GatewayConfig, tuning
from .controller import Diarc, StateEstimate
from .estimator import Estimator
from .measurement import Measurement, SampleFeed, StateObserver
from .parallel import parallel_map
from .recording import Run
from .timing import MAX_DELTA_COUNTER, SampleChecks

MOVING_FRICTION_WIDTHS = 4.0  # force-regression rows: |H[q']| >= this x the smoothing
WARMUP_FILTER_CONSTANTS = 10.0  # rows dropped from the batch fit after a filter start
HAC_LAG_FILTER_CONSTANTS = 10.0  # Newey-West lags, in filter time constants
CONFIDENCE_Z = 1.96  # 95 %
CONVERGED_FRACTION = 0.05
EXCITATION_EVERY_S = 0.01
PLOT_POINTS = 4000  # time series are decimated to about this many points for plots


@dataclass(frozen=True)
class Replay:
    """The online estimator run over a recording, one row per sample."""

    theta: np.ndarray  # (n, 8) theta_hat after each sample
    phi1: np.ndarray  # (n, 5) filtered regressor of the force regression
    tau1: np.ndarray  # (n,) its filtered output (N m)
    phi2: np.ndarray  # (n, 3) filtered regressor of the flow regression
    tau2: np.ndarray  # (n,) its filtered output (m^2/s)
    usable: np.ndarray  # (n,) bool: an update with the filters past their start-up
    excitation_t_s: np.ndarray
    excitation: np.ndarray  # (m, 2): lambda_min of P1, P2
    skipped: int  # implausible samples, not fed to the estimator


def replay(run: Run, cfg: GatewayConfig, progress: Callable[[float], None] | None = None
           ) -> Replay:
    """Run the gateway's estimator over ``run`` as the online loop ran it."""
    period = run.period_s
    act = Actuator(cfg.actuator)
    ctrl = Diarc(cfg, act)
    est = ctrl.estimator
    feed = SampleFeed(StateObserver(tuning(cfg, period).observer_hz, period), ctrl,
                      MAX_DELTA_COUNTER)
    checks = SampleChecks(cfg.supervision, cfg.actuator.supply_pressure_pa,
                          cfg.actuator.tank_pressure_pa, period)
    nominal_supply = cfg.actuator.supply_pressure_pa
    warmup = int(math.ceil(WARMUP_FILTER_CONSTANTS * est.k
                           / period))
    n = len(run)
    theta = np.empty((n, len(THETA_NAMES)))
    phi1, phi2 = np.zeros((n, N_MECH)), np.zeros((n, N_THETA - N_MECH))
    tau1, tau2 = np.zeros(n), np.zeros(n)
    usable = np.zeros(n, dtype=bool)
    every = max(1, round(EXCITATION_EVERY_S / period))
    ex_t, ex = [], []
    cols = (run.k.tolist(), run.steps.tolist(), run.angle_rad.tolist(),
            run.velocity_rad_s.tolist(), run.pressure_a_pa.tolist(),
            run.pressure_b_pa.tolist(), run.pressure_supply_pa.tolist(),
            run.held_command_v.tolist(), run.in_control.tolist())
    accel = 0.0
    since_start = 0
    skipped = 0
    x: StateEstimate | None = None
    step_every = max(1, n // 100)
    for i, (k, steps, q, w, p1, p2, ps, held, control) in enumerate(zip(*cols)):
        why = checks.sample(q, p1, p2, ps, steps, held)
        low, _ = checks.supply(ps)
        act.supply_pressure_pa = ps if low else nominal_supply
        ctrl.applied(held)
        if why is None:
            if i == 0 or steps > MAX_DELTA_COUNTER:
                since_start = 0
            m = Measurement(k * period, q, None if math.isnan(w) else w, p1, p2)
            x = feed.state(m, steps, accel)
        else:
            skipped += 1
        if control and x is not None and why is None:
            accel = ctrl.replay(x)
        else:
            if why is None:
                ctrl.observe(x)
            accel = 0.0
        theta[i] = est.theta
        if why is None:
            since_start += 1
            phi1[i], phi2[i] = est.phi1, est.phi2
            tau1[i], tau2[i] = est.tau1, est.tau2
            usable[i] = since_start > warmup
        if i % every == 0:
            ex_t.append(k * period)
            ex.append(est.excitation())
        if progress is not None and i % step_every == 0:
            progress(i / n)
    return Replay(theta, phi1, tau1, phi2, tau2, usable, np.array(ex_t),
                  np.array(ex).reshape(-1, 2), skipped)


@dataclass(frozen=True)
class Fit:
    """A bounded least-squares fit with its uncertainty."""

    theta: np.ndarray
    std: np.ndarray  # standard deviation (Newey-West)
    at_bound: np.ndarray  # bool: the estimate sits on a bound
    residual_rms: float
    condition: float  # of the column-scaled regressor matrix
    residuals: np.ndarray


def _newey_west(g: np.ndarray, lags: int) -> np.ndarray:
    """Long-run covariance ``sum_l w_l G_l`` of the rows of ``g``, Bartlett weights."""
    s = g.T @ g
    for lag in range(1, min(lags, len(g) - 1) + 1):
        gamma = g[lag:].T @ g[:-lag]
        s += (1.0 - lag / (lags + 1.0)) * (gamma + gamma.T)
    return s


def batch_fit(a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              lags: int, noise_cov: np.ndarray | None = None) -> Fit:
    """``min ||a theta - b||`` subject to ``lower <= theta <= upper``, with uncertainty.

    The columns are scaled to unit rms first. The problem is reduced to its Cholesky
    factor (``||a x - b||^2 = ||R x - c||^2 + const``), so :func:`scipy.optimize.lsq_linear`
    works on a p x p system whatever the number of rows. ``noise_cov`` (p x p, units of
    ``a``'s columns squared) is the covariance of noise in each row of ``a``; it is taken
    out of ``a^T a`` (corrected least squares).
    """
    scale = np.sqrt(np.mean(a * a, axis=0))
    scale[scale == 0.0] = 1.0
    s_a = a / scale
    h = s_a.T @ s_a
    if noise_cov is not None:
        h = h - len(a) * noise_cov / np.outer(scale, scale)
    r = np.linalg.cholesky(h).T  # upper: h = r^T r
    c = solve_triangular(r, s_a.T @ b, trans="T")
    sol = lsq_linear(r, c, bounds=(lower * scale, upper * scale), method="bvls")
    theta = sol.x / scale
    e = b - a @ theta
    hf = (r, False)  # the same factor serves the sandwich H^-1 S H^-1
    cov = cho_solve(hf, cho_solve(hf, _newey_west(s_a * e[:, None], lags)).T)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0)) / scale
    span = upper - lower
    at_bound = (np.abs(theta - lower) <= 1e-9 * span) | (np.abs(theta - upper) <= 1e-9 * span)
    return Fit(theta, std, at_bound, float(np.sqrt(np.mean(e * e))), float(np.linalg.cond(s_a)),
               e)


def noise_bound_pa(p: np.ndarray) -> float:
    """An upper bound (Pa rms) of the white noise on a pressure series: from its 4th
    difference, whose variance is ``70 sigma^2`` for white noise (plus the series' own
    fast motion, hence a bound)."""
    if len(p) < 5:
        return 0.0
    d4 = np.convolve(p, (1.0, -4.0, 6.0, -4.0, 1.0), "valid")
    return float(np.sqrt(np.mean(d4 * d4) / 70.0))


def derivative_noise_gain(est: Estimator) -> float:
    """``sum h_i^2`` of the estimator's derivative channel ``H[x'] = (x_f1 - x_f2)/k``:
    white noise of variance ``s^2`` on ``x`` leaves ``s^2`` times this on ``H[x']``."""
    a, b0, b1, k = est._coef[:4]
    n = int(40 * est.k / est.period_s) + 2
    y1 = y2 = 0.0
    x_prev, total = 0.0, 0.0
    for i in range(n):
        x = 1.0 if i == 1 else 0.0
        y1_new = a * y1 + b0 * x_prev + b1 * x
        y2 = a * y2 + b0 * y1 + b1 * y1_new
        y1, x_prev = y1_new, x
        total += ((y1 - y2) / k) ** 2
    return total


def _decimate(n: int) -> np.ndarray:
    return np.arange(0, n, max(1, n // PLOT_POINTS))


def convergence_time(t_s: np.ndarray, series: np.ndarray, target: float, tolerance: float
                     ) -> float | None:
    """From when on ``series`` stays within ``tolerance`` of ``target`` (None: never)."""
    off = np.flatnonzero(np.abs(series - target) > tolerance)
    if len(off) == 0:
        return float(t_s[0])
    return None if off[-1] + 1 >= len(t_s) else float(t_s[off[-1] + 1])


@dataclass(frozen=True)
class Analysis:
    """What ``gateway analyze`` found in one run: :meth:`summary` for JSON, the rest
    (decimated) for plots."""

    source: str
    summary_dict: dict[str, Any]
    t_s: np.ndarray  # decimated sample times
    theta: np.ndarray  # replayed estimates at those times
    online_t_s: np.ndarray
    online_index: np.ndarray
    online_value: np.ndarray
    excitation_t_s: np.ndarray
    excitation: np.ndarray
    residual_t_s: np.ndarray
    residuals: np.ndarray  # (m, 2) batch residuals of both regressions

    def summary(self) -> dict[str, Any]:
        return self.summary_dict


def _float_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def analyze_run(run: Run, cfg: GatewayConfig,
                progress: Callable[[float], None] | None = None) -> Analysis:
    """Replay, batch fit, uncertainty, excitation, convergence and the online comparison."""
    rep = replay(run, cfg, progress)
    t = run.t_s
    use = rep.usable
    if use.sum() < 10 * len(THETA_NAMES):
        raise ValueError(f"{run.source}: only {int(use.sum())} usable samples: too short "
                         f"to fit (the filters need {WARMUP_FILTER_CONSTANTS:g} time "
                         f"constants after each start)")
    lo, hi = np.array(cfg.estimator.theta_min), np.array(cfg.estimator.theta_max)
    filter_s = max(cfg.estimator.filter_time_constant_s, FILTER_PERIODS * run.period_s)
    lags = int(math.ceil(HAC_LAG_FILTER_CONSTANTS * filter_s
                         / run.period_s))
    eps = cfg.actuator.friction_smoothing_rad_s
    moving = use & (np.abs(rep.phi1[:, 2]) >= MOVING_FRICTION_WIDTHS * eps)
    if moving.sum() < 10 * len(THETA_NAMES):
        moving = use
    fit1 = batch_fit(rep.phi1[moving], rep.tau1[moving], lo[:N_MECH], hi[:N_MECH], lags)
    act = Actuator(cfg.actuator)
    sigma = (noise_bound_pa(run.pressure_a_pa), noise_bound_pa(run.pressure_b_pa))
    var_phi = ((act.s1 * sigma[0]) ** 2 + (act.s2 * sigma[1]) ** 2) * \
        derivative_noise_gain(Estimator(cfg.estimator, act, run.period_s, compiled=False))
    noise = np.zeros((N_THETA - N_MECH, N_THETA - N_MECH))
    noise[0, 0] = var_phi
    raw2 = batch_fit(rep.phi2[use], rep.tau2[use], lo[N_MECH:], hi[N_MECH:], lags)
    try:
        full2 = batch_fit(rep.phi2[use], rep.tau2[use], lo[N_MECH:], hi[N_MECH:], lags, noise)
    except np.linalg.LinAlgError:  # the bound exceeds the regressor's own spread
        full2 = raw2
    mid2 = 0.5 * (raw2.theta + full2.theta)
    sys2 = 0.5 * np.abs(full2.theta - raw2.theta)
    fit2 = Fit(mid2, np.sqrt(raw2.std ** 2 + (sys2 / CONFIDENCE_Z) ** 2), raw2.at_bound,
               raw2.residual_rms, raw2.condition, raw2.residuals)
    batch = np.concatenate([fit1.theta, fit2.theta])
    std = np.concatenate([fit1.std, fit2.std])
    at_bound = np.concatenate([fit1.at_bound, fit2.at_bound])
    truth = run.truth if all(v is not None for v in run.truth) else None

    params = []
    for i, name in enumerate(THETA_NAMES):
        tol = max(CONVERGED_FRACTION * abs(batch[i]), CONFIDENCE_Z * std[i])
        row: dict[str, Any] = {
            "name": name,
            "batch": float(batch[i]),
            "uncertainty_95": float(CONFIDENCE_Z * std[i]),
            "at_bound": bool(at_bound[i]),
            "online_replay_final": float(rep.theta[-1, i]),
            "convergence_time_s": convergence_time(t, rep.theta[:, i], batch[i], tol),
        }
        if truth is not None:
            tv = float(truth[i])
            row["true"] = tv
            row["batch_error_rel"] = _float_or_none((batch[i] - tv) / tv) if tv else None
            row["replay_error_rel"] = _float_or_none((rep.theta[-1, i] - tv) / tv) if tv \
                else None
            row["true_within_uncertainty"] = bool(abs(batch[i] - tv) <= CONFIDENCE_Z * std[i])
        params.append(row)

    online: dict[str, Any] | None = None
    if len(run.estimate_row):
        replayed = rep.theta[run.estimate_row, run.estimate_index]
        exact = np.float32(replayed) == np.float32(run.estimate_value)
        scale = np.maximum(np.abs(run.estimate_value), np.finfo(np.float32).tiny)
        rel = np.abs(replayed - run.estimate_value) / scale
        online = {
            "frames": int(len(run.estimate_row)),
            "equal_in_float32": int(exact.sum()),
            "max_rel_difference": float(rel.max()),
            "reproduced": bool(exact.all()),
            "final": {n: _float_or_none(v) for n, v in zip(THETA_NAMES, _last_online(run))},
        }
    ex_late = rep.excitation[len(rep.excitation) // 2:]
    summary = {
        "source": run.source,
        "samples": len(run),
        "duration_s": float(t[-1] - t[0] + run.period_s) if len(t) else 0.0,
        "plant_clock": "lockstep" if run.lockstep else "realtime",
        "usable_samples": int(use.sum()),
        "skipped_implausible": rep.skipped,
        "parameters": params,
        "fit": {"force": {"rows": int(moving.sum()), "residual_rms_nm": fit1.residual_rms,
                          "condition": fit1.condition},
                "flow": {"rows": int(use.sum()), "residual_rms_m2_s": fit2.residual_rms,
                         "condition": fit2.condition,
                         "pressure_noise_bound_pa": [float(v) for v in sigma],
                         "uncorrected": [float(v) for v in raw2.theta],
                         "noise_corrected": [float(v) for v in full2.theta]},
                "hac_lags": lags},
        "excitation": {
            "lambda_min_p1_min_second_half": float(ex_late[:, 0].min()) if len(ex_late) else None,
            "lambda_min_p2_min_second_half": float(ex_late[:, 1].min()) if len(ex_late) else None,
            "lambda_min_p1_final": float(rep.excitation[-1, 0]),
            "lambda_min_p2_final": float(rep.excitation[-1, 1]),
        },
        "online": online,
        "counts": dict(run.counts),
    }
    d = _decimate(len(t))
    du = np.flatnonzero(use)[_decimate(int(use.sum()))]
    res = np.zeros((len(du), 2))
    pos = np.searchsorted(np.flatnonzero(use), du)
    res[:, 1] = fit2.residuals[pos]
    res[:, 0] = (rep.tau1 - rep.phi1 @ fit1.theta)[du]
    return Analysis(run.source, summary, t[d], rep.theta[d], t[run.estimate_row],
                    run.estimate_index, run.estimate_value, rep.excitation_t_s,
                    rep.excitation, t[du], res)


def _last_online(run: Run) -> list[float | None]:
    last: list[float | None] = [None] * len(THETA_NAMES)
    for i in range(len(THETA_NAMES)):
        hit = np.flatnonzero(run.estimate_index == i)
        if len(hit):
            last[i] = float(run.estimate_value[hit[-1]])
    return last


# -- many logs: one worker call per file -------------------------------------------------
@dataclass(frozen=True)
class LogResult:
    """What became of one log file: its runs' analyses, or the error that stopped it."""

    path: str
    analyses: tuple[Analysis, ...] = ()
    error: str | None = None
    wall_s: float = 0.0
    frames: int = 0


def analyze_log(path: str, dbc: str | None = None, config: str = "default",
                progress: Callable[[float], None] | None = None) -> LogResult:
    """Read, rebuild and analyse every run of one log file; errors are returned, not
    raised, so that one bad file among many is a row of the table (picklable: this is
    what ``--jobs`` processes and Dask workers run)."""
    from .codec import GatewayCodec, load_dbc
    from .config import GatewayError, load_config
    from .recording import build_runs, read_frames

    start = time.perf_counter()
    try:
        cfg = load_config(config)
        codec = GatewayCodec(load_dbc(dbc))
        read_part = None if progress is None else (lambda f: progress(0.5 * f))
        frames = read_frames(path, read_part)
        runs = build_runs(frames, codec, cfg)
        total = sum(len(r) for r in runs)
        done, out = 0, []
        for run in runs:
            part = None if progress is None else \
                (lambda f, d=done, n=len(run): progress(0.5 + 0.5 * (d + f * n) / total))
            out.append(analyze_run(run, cfg, part))
            done += len(run)
    except (GatewayError, ValueError, OSError) as exc:
        return LogResult(path, error=str(exc), wall_s=time.perf_counter() - start)
    return LogResult(path, tuple(out), None, time.perf_counter() - start, len(frames))


def analyze_logs(paths: list[str], dbc: str | None = None, config: str = "default",
                 jobs: int = 1, scheduler: str | None = None,
                 progress: Callable[[float], None] | None = None) -> list[LogResult]:
    """:func:`analyze_log` for every path, in the order given.

    ``jobs`` > 1 runs that many processes on this machine; ``scheduler`` (a Dask
    scheduler address such as ``tcp://host:8786``) runs them on that cluster's workers,
    which must be able to import this package and read the paths.
    """
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    if scheduler is None and (jobs == 1 or len(paths) == 1):
        results = []
        for i, p in enumerate(paths):
            part = None if progress is None else \
                (lambda f, i=i: progress((i + f) / len(paths)))
            results.append(analyze_log(p, dbc, config, part))
        return results
    return parallel_map(analyze_log, paths, jobs, scheduler, progress, dbc=dbc, config=config)


def _fmt(v: float | None, spec: str = ".5g") -> str:
    return "" if v is None else format(v, spec)


def table(results: list[LogResult]) -> str:
    """One row per run (per log, unless a log holds several): batch estimates with
    their 95 % uncertainty, relative errors where the truth is known."""
    head = ["log", "samples"] + [f"{n} (±95 %)" for n in THETA_NAMES] + ["online"]
    rows = []
    for res in results:
        if res.error is not None:
            rows.append([Path(res.path).name, "error: " + res.error])
            continue
        for a in res.analyses:
            s = a.summary()
            cells = [s["source"], str(s["samples"])]
            for p in s["parameters"]:
                cell = f"{p['batch']:.4g} ± {p['uncertainty_95']:.2g}"
                if p.get("batch_error_rel") is not None:
                    cell += f" ({100 * p['batch_error_rel']:+.2f} %)"
                cells.append(cell)
            online = s["online"]
            cells.append("-" if online is None else
                         ("reproduced" if online["reproduced"] else
                          f"differs ({online['max_rel_difference']:.1e})"))
            rows.append(cells)
    widths = [max(len(r[i]) for r in [head] + [r for r in rows if len(r) > i])
              for i in range(len(head))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    for r in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    return "\n".join(lines)


def markdown_report(results: list[LogResult], plots: dict[str, str]) -> str:
    """The Markdown report: per run, the parameter table, the fit and the excitation,
    the comparison with the online estimates, what the log contained, and the plot
    (``plots`` maps a run's source to the image's path relative to the report)."""
    out = ["# Offline parameter estimation", ""]
    for res in results:
        if res.error is not None:
            out += [f"## {Path(res.path).name}", "", f"**error:** {res.error}", ""]
            continue
        for a in res.analyses:
            s = a.summary()
            out += [f"## {s['source']}", "",
                    f"{s['samples']} samples ({s['duration_s']:.1f} s, plant clock "
                    f"{s['plant_clock']}); {s['usable_samples']} used by the fits, "
                    f"{s['fit']['force']['rows']} of them with the boom moving for the "
                    f"force regression; analysed in {res.wall_s:.1f} s.", "",
                    "| parameter | batch | ± 95 % | true | error | online replay (final) "
                    "| online in log (final) | converged after (s) |",
                    "|---|---|---|---|---|---|---|---|"]
            online_final = (s["online"] or {}).get("final", {})
            for p in s["parameters"]:
                err = p.get("batch_error_rel")
                out.append(
                    f"| {p['name']} | {p['batch']:.6g} | {p['uncertainty_95']:.2g} | "
                    f"{_fmt(p.get('true'))} | "
                    f"{'' if err is None else f'{100 * err:+.3f} %'}"
                    f"{' (inside)' if p.get('true_within_uncertainty') else ''} | "
                    f"{p['online_replay_final']:.6g} | {_fmt(online_final.get(p['name']))} | "
                    f"{_fmt(p['convergence_time_s'], '.2f')} |")
            fit, ex = s["fit"], s["excitation"]
            out += ["", f"Force fit: residual rms {fit['force']['residual_rms_nm']:.3g} N m, "
                        f"condition {fit['force']['condition']:.3g}. Flow fit: residual rms "
                        f"{fit['flow']['residual_rms_m2_s']:.3g} m^2/s, condition "
                        f"{fit['flow']['condition']:.3g}; pressure noise at most "
                        f"{fit['flow']['pressure_noise_bound_pa'][0]:.3g} / "
                        f"{fit['flow']['pressure_noise_bound_pa'][1]:.3g} Pa rms. "
                        f"Newey-West lags: {fit['hac_lags']}.", "",
                    f"Excitation lambda_min(P1), lambda_min(P2): final "
                    f"{ex['lambda_min_p1_final']:.3g}, {ex['lambda_min_p2_final']:.3g}; "
                    f"lowest over the second half {_fmt(ex['lambda_min_p1_min_second_half'], '.3g')}, "
                    f"{_fmt(ex['lambda_min_p2_min_second_half'], '.3g')}.", ""]
            on = s["online"]
            if on is None:
                out += ["The log holds no online estimates (ParameterEstimate).", ""]
            else:
                out += [f"Online estimates in the log: {on['frames']} frames, "
                        f"{on['equal_in_float32']} equal to the replay in float32 "
                        f"(largest relative difference {on['max_rel_difference']:.2g}): "
                        f"{'reproduced' if on['reproduced'] else 'not reproduced'}.", ""]
            counts = ", ".join(f"{k} {v}" for k, v in s["counts"].items() if v)
            out += [f"Log contents: {counts}.", ""]
            if s["source"] in plots:
                out += [f"![{s['source']}]({plots[s['source']]})", ""]
    return "\n".join(out)
