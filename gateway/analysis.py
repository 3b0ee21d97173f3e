"""Offline parameter estimation from a recorded run: the online estimator replayed, and
an independent batch least-squares fit on the same regressors.

Replay
------
The samples of a :class:`~gateway.recording.Run` go through the gateway's own code in
the order the online loop used it: :class:`~gateway.supervision.SampleChecks` (implausible
samples are skipped, a low supply changes the valve map), the
:class:`~gateway.measurement.SampleFeed` (observer, lost samples, restarts) and
:meth:`gateway.controller.Diarc.replay` (the estimator's update with the recorded held
command; the model's acceleration for the observer while the gateway was in control).
With the same configuration, the replayed ``theta_hat`` is the online one, to the
float32 rounding of the ParameterEstimate frame.

Batch fit
---------
Each update leaves the filtered regressions ``tau_1f = phi_1f^T theta[0:5]`` and
``tau_2f = phi_2f^T theta[5:8]`` (see :mod:`gateway.estimator`). The replay records
what the estimator's filters took in, update by update (:class:`Updates`), and
:func:`regressions` rebuilds the filtered regressors from it (with the replay's restarts
they are the replay's, bit for bit), restarting the filters also after each disturbed
span. Stacking every sample after the filters' start-up (``WARMUP_FILTER_CONSTANTS``
filter time constants after each (re)start), outside the disturbed spans, gives two
linear least-squares problems, solved with the estimator's bounds
``theta_min <= theta <= theta_max`` by :func:`scipy.optimize.lsq_linear`.

Disturbed spans
---------------
:func:`find_disturbances` finds what the fit must not trust (:data:`SPAN_REASONS`):
the gateway out of control (null commands, GatewayStatus GatewayMode), lost samples and
restarts, held pressures, unanswered samples, deadline misses (the command's time stamp
more than a period after its sample's), the checks' rejections, bursts and stuck values
in the data, the supply off nominal, the GatewayStatus flags. Overlapping ones merge;
each span is left out from ``MARGIN_FILTER_CONSTANTS`` before to
``SETTLE_FILTER_CONSTANTS`` filter time constants after it, and after a heavy one (its
data are wrong) the fit's filters restart.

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
over ``HAC_LAG_FILTER_CONSTANTS`` filter time constants of lags; the statistical
uncertainty is 1.96 of its standard deviations (95 %). To it is added a bound of what
the DBC's resolution can leave in the estimate (:func:`quantisation_floor`): a
systematic error, undithered, that no residual shows.

Also reported: the excitation ``lambda_min`` of the estimator's ``P1`` and ``P2`` over
time, and each parameter's convergence time: from when on the replayed estimate stays
within ``CONVERGED_FRACTION`` of the batch value, or within the batch value's
uncertainty where that is wider (None: it never settles there).
"""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numba import njit
from scipy.linalg import cho_solve, solve_triangular
from scipy.optimize import lsq_linear

from hydraulic_hil_dbc.values import PARAMETER_NAMES, FaultFlag, GatewayMode, fault_words

from .actuator import EPS, Actuator, _fp, kinematics, load_flow
from .config import FILTER_PERIODS, N_MECH, N_THETA, GatewayConfig
from .cycle import ControlCycle, with_period
from .estimator import _COS, _F2, _F3, _FL, _LAM, _NS, _Q, _QL, _SGN, _TAU1, Estimator
from .measurement import Measurement
from .parallel import parallel_map
from .recording import Run
from .timing import MAX_DELTA_COUNTER

MOVING_FRICTION_WIDTHS = 4.0  # force-regression rows: |H[q']| >= this x the smoothing
WARMUP_FILTER_CONSTANTS = 10.0  # rows dropped from the batch fit after a filter start
HAC_LAG_FILTER_CONSTANTS = 10.0  # Newey-West lags, in filter time constants
CONFIDENCE_Z = 1.96  # 95 %
CONVERGED_FRACTION = 0.05
EXCITATION_EVERY_S = 0.01
PLOT_POINTS = 4000  # time series are decimated to about this many points for plots


@dataclass(frozen=True)
class Updates:
    """Every estimator update of a replay, in order (one per sample fed, and one per
    sample lost in a short gap, interpolated): what the estimator's filters took in."""

    row: np.ndarray  # (m,) the sample row the update belongs to (the last one is its own)
    q: np.ndarray  # angle (rad)
    w: np.ndarray  # velocity estimate (rad/s)
    p1: np.ndarray  # chamber pressures (Pa)
    p2: np.ndarray
    u0: np.ndarray  # modelled spool position at the start and end of the period (V)
    u1: np.ndarray
    supply: np.ndarray  # supply pressure of the valve map (Pa)
    first: np.ndarray  # bool: the filters (re)start here

    def __len__(self) -> int:
        return len(self.row)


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
    updates: Updates | None = None
    row_update: np.ndarray | None = None  # (n,) index of each row's own update, -1: none
    skip_why: np.ndarray | None = None  # (n,) why the checks skipped it: SKIP_REASONS index


#: Why :class:`~gateway.supervision.SampleChecks` rejected a sample (``Replay.skip_why``).
SKIP_REASONS = ("", "range", "jump", "stuck")


def replay(run: Run, cfg: GatewayConfig, progress: Callable[[float], None] | None = None
           ) -> Replay:
    """Run the gateway's estimator over ``run`` as the online loop ran it."""
    period = run.period_s
    cycle = ControlCycle(with_period(cfg, period), "diarc")  # the loop's, sample by sample
    act, est = cycle.actuator, cycle.controller.estimator
    warmup = int(math.ceil(WARMUP_FILTER_CONSTANTS * est.k
                           / period))
    n = len(run)
    theta = np.empty((n, len(PARAMETER_NAMES)))
    phi1, phi2 = np.zeros((n, N_MECH)), np.zeros((n, N_THETA - N_MECH))
    tau1, tau2 = np.zeros(n), np.zeros(n)
    usable = np.zeros(n, dtype=bool)
    every = max(1, round(EXCITATION_EVERY_S / period))
    ex_t, ex = [], []
    cols = (run.k.tolist(), run.steps.tolist(), run.angle_rad.tolist(),
            run.velocity_rad_s.tolist(), run.pressure_a_pa.tolist(),
            run.pressure_b_pa.tolist(), run.pressure_supply_pa.tolist(),
            run.held_command_v.tolist(), run.in_control.tolist())
    since_start = 0
    skipped = 0
    step_every = max(1, n // 100)
    # What the estimator's filters take in, update by update (for the batch fit, which
    # rebuilds the filtered regressors with its own restarts): the estimator's own
    # update and restart, wrapped.
    log = array("d")  # per update: row, q, w, p1, p2, u0, u1, supply, first
    est_update, est_restart = est.update, est.restart_filters
    row = 0
    starting = True

    def update(q, w, p1, p2, spool_end_v, spool_start_v=None):
        nonlocal starting
        log.extend((row, q, w, p1, p2, spool_end_v if spool_start_v is None else
                    spool_start_v, spool_end_v, act.supply_pressure_pa, starting))
        starting = False
        return est_update(q, w, p1, p2, spool_end_v, spool_start_v)

    def restart_filters():
        nonlocal starting
        starting = True
        est_restart()

    est.update, est.restart_filters = update, restart_filters
    skip_why = np.zeros(n, dtype=np.int8)
    for i, (k, steps, q, w, p1, p2, ps, held, control) in enumerate(zip(*cols)):
        row = i
        sensed = cycle.follow(Measurement(k * period, q, None if math.isnan(w) else w,
                                          p1, p2, None if math.isnan(ps) else ps, steps),
                              control, held)
        why = sensed.implausible
        if why is None:
            if i == 0 or steps > MAX_DELTA_COUNTER:
                since_start = 0
        else:
            skipped += 1
            skip_why[i] = SKIP_REASONS.index(why) if why in SKIP_REASONS else 1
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
    del est.update, est.restart_filters
    u = np.array(log, dtype=np.float64).reshape(-1, 9).T
    upd = Updates(u[0].astype(np.int64), *(np.ascontiguousarray(c) for c in u[1:8]),
                  u[8] > 0.5)
    row_update = np.full(n, -1, dtype=np.int64)
    own = np.flatnonzero(np.diff(np.append(upd.row, -1)) != 0)  # a row's last update
    row_update[upd.row[own]] = own
    row_update[skip_why > 0] = -1
    return Replay(theta, phi1, tau1, phi2, tau2, usable, np.array(ex_t),
                  np.array(ex).reshape(-1, 2), skipped, upd, row_update, skip_why)


# -- the filtered regressors, rebuilt from the estimator's inputs -------------------------
@njit(cache=True)
def _regressions(coef, act, q, w, p1, p2, u0, u1, ps, first, out):  # pragma: no cover
    """The estimator's filters and regressors (:func:`gateway.estimator.update_step`,
    without the adaptation) over a whole series of updates; row ``j`` of ``out`` gets
    ``phi1 (5), phi2 (3), tau1, tau2`` after update ``j`` (NaN where ``first[j]``: the
    filters start there at the signals' values). ``coef = [a, b0, b1, k]``."""
    a, b0, b1, k = coef[0], coef[1], coef[2], coef[3]
    s1, s2 = act[0], act[1]
    y1 = np.zeros(_NS)
    y2 = np.zeros(_NS)
    x = np.zeros(_NS)
    x0 = np.zeros(_NS)
    x1 = np.zeros(_NS)
    prev = np.zeros(4)
    for j in range(q.shape[0]):
        jx, _, v1, v2 = kinematics(act, q[j])
        fl = p1[j] * s1 - p2[j] * s2
        x1[_Q] = q[j]
        x1[_FL] = fl
        x1[_SGN] = math.tanh(w[j] / act[EPS])
        x1[_LAM] = s1 * math.log(v1) - s2 * math.log(v2)
        x1[_F2] = s1 / v1
        x1[_F3] = s2 / v2
        x1[_TAU1] = jx * fl
        x1[_QL] = load_flow(act, u1[j], p1[j], p2[j], v1, v2, ps[j])
        x1[_COS] = math.cos(q[j])
        if first[j]:
            for i in range(_NS):
                y1[i] = x1[i]
                y2[i] = x1[i]
            for i in range(11):
                out[j, i] = np.nan
        else:
            for i in range(_NS):
                x0[i] = x[i]
            x0[_QL] = load_flow(act, u0[j], prev[0], prev[1], prev[2], prev[3], ps[j])
            for i in range(_NS):
                y1_new = a * y1[i] + b0 * x0[i] + b1 * x1[i]
                y2[i] = a * y2[i] + b0 * y1[i] + b1 * y1_new
                y1[i] = y1_new
            out[j, 0] = (x1[_Q] - 2.0 * y1[_Q] + y2[_Q]) / (k * k)
            out[j, 1] = y2[_SGN]
            out[j, 2] = (y1[_Q] - y2[_Q]) / k
            out[j, 3] = -1.0
            out[j, 4] = y2[_COS]
            out[j, 5] = (y1[_FL] - y2[_FL]) / k
            out[j, 6] = -y2[_F2]
            out[j, 7] = -y2[_F3]
            out[j, 8] = y2[_TAU1]
            out[j, 9] = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k
            out[j, 10] = (y1[_LAM] - y2[_LAM]) / k
        out[j, 11], out[j, 12], out[j, 13] = jx, v1, v2
        for i in range(_NS):
            x[i] = x1[i]
        prev[0], prev[1], prev[2], prev[3] = p1[j], p2[j], v1, v2


@njit(cache=True)
def _pressure_regressions(coef, act, base, p1, p2, u0, u1, ps, first, out
                          ):  # pragma: no cover - compiled
    """:func:`_regressions` with other pressures only: the channels that take them
    (``FL``, ``Jx FL``, ``QL``) filtered again, the rest from ``base`` (its output)."""
    a, b0, b1, k = coef[0], coef[1], coef[2], coef[3]
    s1, s2 = act[0], act[1]
    y1 = np.zeros(3)
    y2 = np.zeros(3)
    x = np.zeros(3)
    x1 = np.zeros(3)
    x0 = np.zeros(3)
    pv1 = pv2 = pvv1 = pvv2 = 0.0
    for j in range(p1.shape[0]):
        jx, v1, v2 = base[j, 11], base[j, 12], base[j, 13]
        fl = p1[j] * s1 - p2[j] * s2
        x1[0] = fl
        x1[1] = jx * fl
        x1[2] = load_flow(act, u1[j], p1[j], p2[j], v1, v2, ps[j])
        for i in range(base.shape[1]):
            out[j, i] = base[j, i]
        if first[j]:
            for i in range(3):
                y1[i] = x1[i]
                y2[i] = x1[i]
        else:
            x0[0], x0[1] = x[0], x[1]
            x0[2] = load_flow(act, u0[j], pv1, pv2, pvv1, pvv2, ps[j])
            for i in range(3):
                y1_new = a * y1[i] + b0 * x0[i] + b1 * x1[i]
                y2[i] = a * y2[i] + b0 * y1[i] + b1 * y1_new
                y1[i] = y1_new
            out[j, 5] = (y1[0] - y2[0]) / k
            out[j, 8] = y2[1]
            out[j, 9] = y2[2] - base[j, 10]
        for i in range(3):
            x[i] = x1[i]
        pv1, pv2, pvv1, pvv2 = p1[j], p2[j], v1, v2


def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def regressions(est: Estimator, upd: Updates, first: np.ndarray | None = None,
                q: np.ndarray | None = None, w: np.ndarray | None = None,
                p1: np.ndarray | None = None, p2: np.ndarray | None = None,
                base: np.ndarray | None = None) -> np.ndarray:
    """``(m, 14)``: ``phi1 (5), phi2 (3), tau1, tau2`` after each update of ``upd`` as
    ``est``'s filters make them (equal to the replay's where ``first`` is the replay's),
    then internals (the angle's share of ``tau2``, ``Jx``, ``V1``, ``V2``); with the
    filters (re)started where ``first`` says and, for the quantisation floor, other
    values of the signals. With ``base`` (this function's output for the same angle and
    velocity), only the pressures' channels are filtered again."""
    out = np.empty((len(upd), 14))
    coef = _f64(est._coef[:4])
    first = np.ascontiguousarray(upd.first if first is None else first, dtype=np.bool_)
    p1 = _f64(upd.p1 if p1 is None else p1)
    p2 = _f64(upd.p2 if p2 is None else p2)
    if base is not None:
        _pressure_regressions(coef, est.act.constants, base, p1, p2, _f64(upd.u0),
                              _f64(upd.u1), _f64(upd.supply), first, out)
        return out
    _regressions(coef, est.act.constants, _f64(upd.q if q is None else q),
                 _f64(upd.w if w is None else w), p1, p2, _f64(upd.u0), _f64(upd.u1),
                 _f64(upd.supply), first, out)
    return out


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


def _unexcited(source: str, rows: int, equation: str) -> str:
    return (f"{source}: the {equation} equation's regressors are not excited in its "
            f"{rows} usable samples (their matrix is singular): the boom hardly moved; "
            f"record a longer run or one with more motion")


def batch_fit(a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              lags: int, noise_cov: np.ndarray | None = None) -> Fit:
    """``min ||a theta - b||`` subject to ``lower <= theta <= upper``, with uncertainty.

    The columns are scaled to unit rms first. The problem is reduced to its Cholesky
    factor (``||a x - b||^2 = ||R x - c||^2 + const``), so :func:`scipy.optimize.lsq_linear`
    works on a p x p system whatever the number of rows. ``noise_cov`` (p x p, units of
    ``a``'s columns squared) is the covariance of noise in each row of ``a``; it is taken
    out of ``a^T a`` (corrected least squares).

    Raises
    ------
    numpy.linalg.LinAlgError
        When ``a^T a`` (less the noise) is not positive definite: a column not excited.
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


def noise_bound_pa(p: np.ndarray, contiguous: np.ndarray | None = None) -> float:
    """An upper bound (Pa rms) of the white noise on a pressure series: from its 4th
    difference, whose variance is ``70 sigma^2`` for white noise (plus the series' own
    fast motion, hence a bound). ``contiguous[i]``: ``p[i]`` follows ``p[i - 1]``
    directly (differences across a gap are left out)."""
    if len(p) < 5:
        return 0.0
    d4 = np.convolve(p, (1.0, -4.0, 6.0, -4.0, 1.0), "valid")
    if contiguous is not None:
        c = contiguous
        d4 = d4[c[1:-3] & c[2:-2] & c[3:-1] & c[4:]]
        if len(d4) == 0:
            return 0.0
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
    excluded: tuple[tuple[float, float], ...] = ()  # (from, to) s: left out of the fits

    def summary(self) -> dict[str, Any]:
        return self.summary_dict


def _float_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


# -- disturbed spans ---------------------------------------------------------------------
#: What makes a span of a run disturbed: its name -> (what it means, heavy). After a
#: heavy one the batch fit's filters restart (the data inside are wrong, and the
#: filters would carry them on); after a light one (a small error in one period) they
#: run on. Either way the rows up to ``SETTLE_FILTER_CONSTANTS`` after it are left out.
SPAN_REASONS: dict[str, tuple[str, bool]] = {
    "safe": ("the gateway not in control (null commands, GatewayMode not run)", True),
    "restart": ("samples lost for more than 7 periods: the filters restarted", True),
    "lost": ("samples lost (alive-counter steps), interpolated", False),
    "held_pressures": ("a Pressures frame lost: older pressures held in", False),
    "unanswered": ("no command answered the sample", False),
    "deadline": ("deadline miss: the command later than a period after its sample, "
                 "or the GatewayStatus deadline flag", False),
    "implausible": ("samples the gateway's checks rejected (range, jump, stuck)", True),
    "burst": ("a burst of noise, a jump or the loop oscillating in a signal (the local "
              "rms of its 2nd difference far above the run's median)", True),
    "stuck": ("a signal stuck while the boom moved (or the valve was open)", True),
    "supply": ("supply pressure off its nominal value", True),
    "frame_flags": ("GatewayStatus flags of frames lost or rejected (CRC, counter)",
                    False),
    "flags": ("GatewayStatus fault flags", True),
}
# GatewayStatus FaultFlags: a deadline miss goes to its own reason; the valve status being
# stale is monitoring only (control goes on, the data are good).
_FLAG_DEADLINE = int(FaultFlag.DEADLINE_MISS)
_FLAGS_IGNORED = int(FaultFlag.VALVE_STATUS_STALE)
_FLAGS_FRAMES = int(FaultFlag.CRC_ERROR | FaultFlag.COUNTER_ANOMALY)  # as lost samples
#: Encoder, pressures stale and no complete sample: in the first status frame (sent with
#: the first command) they tell of the wait for the first sample, not of a sample.
_FLAGS_WAITING = int(FaultFlag.ENCODER_STALE | FaultFlag.PRESSURES_STALE
                     | FaultFlag.NO_COMPLETE_SAMPLE)
SETTLE_FILTER_CONSTANTS = WARMUP_FILTER_CONSTANTS  # rows left out after a span
MARGIN_FILTER_CONSTANTS = 2.0  # and before it: the onset may precede what shows
BURST_WINDOW = 20  # samples: the local rms of the 2nd difference
BURST_RATIO = 8.0  # a burst: that rms above this x the run's median (or the quantum's)
SUPPLY_TOLERANCE = 0.05  # relative: the valve map takes the nominal supply
#: Light spans are kept (and said so) where leaving them out would drop more than this
#: fraction of the run: deadline misses all through a run on a loaded machine.
LIGHT_MAX_FRACTION = 0.5


@dataclass(frozen=True)
class Span:
    """A disturbed stretch of a run, left out of the batch fit (``excluded``) from
    ``margin`` before ``start_s`` to ``settle`` after ``end_s`` (sample times, s)."""

    start_s: float
    end_s: float
    reasons: dict[str, int]  # reason -> samples (periods for lost ones, events for flags)
    flags: tuple[str, ...]  # GatewayStatus flags seen in it
    restart: bool  # heavy: the batch fit's filters restart after it
    excluded_from_s: float
    excluded_to_s: float
    excluded: bool = True

    def as_dict(self) -> dict[str, Any]:
        return {"start_s": self.start_s, "end_s": self.end_s,
                "excluded_from_s": self.excluded_from_s, "excluded_to_s": self.excluded_to_s,
                "excluded": self.excluded, "filters_restarted": self.restart,
                "reasons": dict(self.reasons), "flags": list(self.flags),
                "why": describe_span(self)}


def describe_span(span: Span) -> str:
    """One line: what disturbed it."""
    parts = []
    for name, count in span.reasons.items():
        text = name.replace("_", " ")
        if name in ("flags", "frame_flags"):
            text = "flags " + ", ".join(
                f for f in span.flags
                if (f in ("CRC error", "counter anomaly")) == (name == "frame_flags"))
        parts.append(f"{text} ({count})")
    return "; ".join(parts) + ("" if span.excluded else " - kept: all through the run")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(first, last)`` rows of each stretch of True."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


def _local_rms(x: np.ndarray, width: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x * x)])
    n = len(x)
    lo = np.clip(np.arange(n) - width // 2, 0, n)
    hi = np.clip(np.arange(n) + (width - width // 2), 0, n)
    return np.sqrt(np.maximum(c[hi] - c[lo], 0.0) / np.maximum(hi - lo, 1))


def bursts(x: np.ndarray, steps: np.ndarray, quantum: float,
           held: np.ndarray | None = None) -> np.ndarray:
    """Rows of a noise burst or a jump: where the local rms (``BURST_WINDOW`` samples)
    of the 2nd difference exceeds ``BURST_RATIO`` times its median over the run, or
    times that of the quantisation alone (``quantum / sqrt 2``), whichever is larger."""
    n = len(x)
    out = np.zeros(n, dtype=bool)
    if n < BURST_WINDOW + 2:
        return out
    d2 = np.zeros(n)
    d2[1:-1] = x[2:] - 2.0 * x[1:-1] + x[:-2]
    ok = np.zeros(n, dtype=bool)  # three consecutive samples, all finite
    ok[1:-1] = (steps[1:-1] == 1) & (steps[2:] == 1) & np.isfinite(d2[1:-1])
    if held is not None and len(held) == n:  # an older value held in: not the signal's
        ok[1:-1] &= ~(held[:-2] | held[1:-1] | held[2:])
    d2[~ok] = 0.0
    level = _local_rms(d2, BURST_WINDOW)
    base = max(float(np.median(level[ok])) if ok.any() else 0.0, quantum / math.sqrt(2.0))
    if base <= 0.0:
        return out
    return level > BURST_RATIO * base


def stuck_rows(run: Run, cfg: GatewayConfig) -> dict[str, np.ndarray]:
    """Rows where a signal stood still while it should have moved, by the gateway's
    rules (:class:`~gateway.supervision.SampleChecks`) but in hindsight: the whole stretch of
    the unchanged value counts, from its start, not only from when the rule tripped.
    A pressure: unchanged while the boom travelled ``stuck_travel_rad`` (not at tank or
    supply pressure); the angle: unchanged over ``stuck_samples`` samples with the valve
    open by ``stuck_command_v``."""
    sup = cfg.supervision
    n = len(run)
    out = {}
    if n == 0:
        return out
    q = run.angle_rad
    tank = cfg.actuator.tank_pressure_pa
    for name, x in (("angle", q), ("pressure_a", run.pressure_a_pa),
                    ("pressure_b", run.pressure_b_pa)):
        starts = np.concatenate([[0], np.flatnonzero(np.diff(x) != 0) + 1])
        ends = np.append(starts[1:], n)
        if name == "angle":
            open_ = (np.abs(run.held_command_v) >= sup.stuck_command_v).astype(np.int64)
            bad = np.add.reduceat(open_, starts) >= sup.stuck_samples
        else:
            travel = np.maximum.reduceat(q, starts) - np.minimum.reduceat(q, starts)
            v = x[starts]
            supply = run.pressure_supply_pa[starts]  # NaN: no supply transmitter
            supply = np.where(np.isnan(supply), cfg.actuator.supply_pressure_pa, supply)
            held = ~((tank * 1.01 < v) & (v < supply * 0.99))
            bad = (travel >= sup.stuck_travel_rad) & ~held
        mask = np.zeros(n, dtype=bool)
        for lo, hi in zip(starts[bad].tolist(), ends[bad].tolist()):
            mask[lo:hi] = True
        if mask.any():
            out[name] = mask
    return out


def find_disturbances(run: Run, rep: Replay, cfg: GatewayConfig) -> list[Span]:
    """The disturbed spans of a run (see :data:`SPAN_REASONS`), merged where their
    left-out windows overlap, in time order."""
    n = len(run)
    if n == 0:
        return []
    t = run.t_s
    period = run.period_s
    events: list[tuple[float, float, str, int, int]] = []  # t0, t1, reason, count, flags

    def add_mask(mask: np.ndarray, reason: str, flags: int = 0) -> None:
        for lo, hi in _runs(mask):
            events.append((float(t[lo]), float(t[hi]), reason, hi - lo + 1, flags))

    answered = ~np.isnan(run.command_v)
    safe = answered & ~run.in_control
    status_lo = np.zeros(0, dtype=np.int64)
    if len(run.status_row):  # a status frame speaks for the rows since the one before
        status_lo = np.concatenate([[0], run.status_row[:-1] + 1])
        for lo, hi, mode in zip(status_lo.tolist(), run.status_row.tolist(),
                                run.status_mode.tolist()):
            if mode == GatewayMode.SAFE:  # (init: no command in control yet; stopped: the end)
                safe[lo:hi + 1] = True
    add_mask(safe, "safe")
    for i in np.flatnonzero(run.steps > 1).tolist():
        steps = int(run.steps[i])
        events.append((float(t[i] - (steps - 1) * period), float(t[i]),
                       "restart" if steps > MAX_DELTA_COUNTER else "lost", steps - 1, 0))
    if len(run.pressures_held) == n:
        add_mask(run.pressures_held, "held_pressures")
    add_mask(~answered, "unanswered")
    if not run.lockstep:  # a plant in lockstep waits for the command: no deadline
        if len(run.command_t_s) == n and len(run.sample_t_s) == n:
            with np.errstate(invalid="ignore"):
                add_mask(run.command_t_s - run.sample_t_s > period, "deadline")
    if rep.skip_why is not None:
        add_mask(rep.skip_why > 0, "implausible")
    res = run.resolution
    # (Not the velocity: its jerk is genuine, and it only enters the friction's sign.)
    for x, key in ((run.angle_rad, "angle_rad"), (run.pressure_a_pa, "pressure_a_pa"),
                   (run.pressure_b_pa, "pressure_b_pa")):
        add_mask(bursts(x, run.steps, res.get(key, 0.0),
                        None if key == "angle_rad" else run.pressures_held), "burst")
    for mask in stuck_rows(run, cfg).values():
        add_mask(mask, "stuck")
    nominal = cfg.actuator.supply_pressure_pa
    with np.errstate(invalid="ignore"):
        add_mask(np.abs(run.pressure_supply_pa - nominal) > SUPPLY_TOLERANCE * nominal,
                 "supply")
    for i, (lo, hi, flags) in enumerate(zip(status_lo.tolist(), run.status_row.tolist(),
                                            run.status_flags.tolist())):
        if i == 0 and hi == 0:
            flags &= ~_FLAGS_WAITING
        if flags & _FLAG_DEADLINE and not run.lockstep:
            events.append((float(t[lo]), float(t[hi]), "deadline", 1, 0))
        if flags & _FLAGS_FRAMES:
            events.append((float(t[lo]), float(t[hi]), "frame_flags", 1,
                           flags & _FLAGS_FRAMES))
        rest = flags & ~(_FLAG_DEADLINE | _FLAGS_IGNORED | _FLAGS_FRAMES)
        if rest:
            events.append((float(t[lo]), float(t[hi]), "flags", 1, rest))
    if not events:
        return []

    k_s = max(cfg.estimator.filter_time_constant_s, FILTER_PERIODS * period)
    margin, settle = MARGIN_FILTER_CONSTANTS * k_s, SETTLE_FILTER_CONSTANTS * k_s
    events.sort()
    heavy = [e for e in events if SPAN_REASONS[e[2]][1]]
    light = [e for e in events if not SPAN_REASONS[e[2]][1]]

    def merge(evs: list) -> list[list]:
        out: list[list] = []  # [t0, t1, reasons, flags]
        for t0, t1, reason, count, flags in evs:
            if out and t0 - margin <= out[-1][1] + settle:
                m = out[-1]
                m[1] = max(m[1], t1)
            else:
                m = [t0, t1, {}, 0]
                out.append(m)
            m[2][reason] = m[2].get(reason, 0) + count
            m[3] |= flags
        return out

    order = {name: i for i, name in enumerate(SPAN_REASONS)}

    def spans_of(group: list[list], excluded: bool = True) -> list[Span]:
        out = []
        for t0, t1, reasons, flags in group:
            names = fault_words(flags)
            reasons = dict(sorted(reasons.items(), key=lambda kv: order[kv[0]]))
            out.append(Span(t0, t1, reasons, names,
                            any(SPAN_REASONS[r][1] for r in reasons), t0 - margin,
                            t1 + settle, excluded))
        return out

    # Light disturbances all through a run (deadline misses on a loaded machine) would
    # leave nothing to fit: then they are kept (and listed so), the heavy ones still go.
    light_spans = spans_of(merge(light), excluded=False)
    light_s = sum(min(sp.excluded_to_s, t[-1]) - max(sp.excluded_from_s, t[0])
                  for sp in light_spans)
    if light_s > LIGHT_MAX_FRACTION * (t[-1] - t[0] + period):
        spans = spans_of(merge(heavy)) + light_spans
    else:
        spans = spans_of(merge(events))
    spans.sort(key=lambda sp: sp.start_s)
    return spans


def excluded_rows(t_s: np.ndarray, spans: list[Span]) -> np.ndarray:
    """Rows inside an excluded span's window."""
    out = np.zeros(len(t_s), dtype=bool)
    for s in spans:
        if s.excluded:
            lo, hi = np.searchsorted(t_s, [s.excluded_from_s - 1e-9, s.excluded_to_s + 1e-9])
            out[lo:hi] = True
    return out


def fit_restarts(upd: Updates, t_s: np.ndarray, spans: list[Span]) -> np.ndarray:
    """``upd.first`` with the batch fit's own restarts: the first update after each
    heavy span."""
    first = upd.first.copy()
    if len(upd) == 0:
        return first
    t_upd = t_s[upd.row]
    for s in spans:
        if s.excluded and s.restart:
            j = int(np.searchsorted(t_upd, s.end_s + 1e-9))
            if j < len(upd):
                first[j] = True
    return first


# -- the quantisation floor --------------------------------------------------------------
QUANT_OFFSETS = 8  # re-quantisations of each reconstructed signal (grid offsets)
#: A longer run's bound comes from its first this many seconds: the systematic error
#: does not average out over a longer run, and the cost grows with it.
QUANT_MAX_S = 120.0
QUANT_SEED = 0
#: The pressure reconstruction follows the samples below about 1/(2 pi this) and the
#: model's chamber dynamics above (a complementary filter, first order).
RECONSTRUCT_TIME_S = 0.05
RECONSTRUCT_SUBSTEPS = 10  # Euler steps of the chamber model per period


def dequantise(x: np.ndarray, quantum: float) -> np.ndarray:
    """A continuous signal consistent with the quantised samples ``x``: straight lines
    through the midpoints of its steps (a staircase climbs through the middle of each
    step), held at the ends, and kept inside each sample's quantisation cell (so that
    quantising it again gives ``x``)."""
    if quantum <= 0.0 or len(x) < 2:
        return x.copy()
    step = np.flatnonzero(np.diff(x) != 0.0)
    if len(step) == 0:
        return x.copy()
    xs = np.interp(np.arange(len(x), dtype=float), step + 0.5, 0.5 * (x[step] + x[step + 1]))
    return np.clip(xs, x - 0.499 * quantum, x + 0.499 * quantum)


@njit(cache=True)
def _chamber_pressures(act, q, w, p1, p2, u0, u1, ps, first, period, beta, d21, d22,
                       gain, substeps, out1, out2):  # pragma: no cover - compiled
    """The chamber pressures the gateway's model gives between the samples (valve map,
    the modelled spool from ``u0`` to ``u1`` over each period, the cylinder's motion from
    the angle and velocity, ``beta`` and the leakage flows ``d21``, ``d22`` of the
    estimate), pulled towards the samples by ``gain`` per period."""
    s1, s2, kq, umax, pcr2, pt = act[0], act[1], act[2], act[3], act[4], act[5]
    a1 = p1[0]
    a2 = p2[0]
    h = period / substeps
    for j in range(q.shape[0]):
        if first[j] or j == 0:
            a1, a2 = p1[j], p2[j]
        else:
            for i in range(substeps):
                f = (i + 0.5) / substeps
                qq = q[j - 1] + f * (q[j] - q[j - 1])
                xd = w[j - 1] + f * (w[j] - w[j - 1])
                u = min(max(u0[j] + f * (u1[j] - u0[j]), -umax), umax)
                jx, _, v1, v2 = kinematics(act, qq)
                xd *= jx
                if u >= 0.0:
                    f1 = kq * u * _fp(ps[j] - a1, pcr2)
                    f2 = kq * u * _fp(a2 - pt, pcr2)
                else:
                    f1 = kq * u * _fp(a1 - pt, pcr2)
                    f2 = kq * u * _fp(ps[j] - a2, pcr2)
                a1 = min(max(a1 + h * beta / v1 * (f1 - s1 * xd + d21), pt), ps[j])
                a2 = min(max(a2 + h * beta / v2 * (-f2 + s2 * xd - d22), pt), ps[j])
            a1 += gain * (p1[j] - a1)
            a2 += gain * (p2[j] - a2)
        out1[j] = a1
        out2[j] = a2


def reconstruct_pressures(act: Actuator, upd: Updates, first: np.ndarray, theta: np.ndarray,
                          period: float, quanta: tuple[float, float], seed: int = 0
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Continuous chamber pressures consistent with the quantised samples: the model's
    (:func:`_chamber_pressures` with the estimate ``theta``) where the samples say
    nothing finer, kept inside each sample's quantisation cell. Undithered, the fine
    structure below one step (the slope changing with each step of the command) is what
    makes the quantisation error follow the motion; the samples cannot show it."""
    out1, out2 = np.empty(len(upd)), np.empty(len(upd))
    beta = 1.0 / theta[N_MECH] if theta[N_MECH] > 0.0 else 0.0
    _chamber_pressures(act.constants, upd.q, upd.w, upd.p1, upd.p2, upd.u0, upd.u1,
                       upd.supply, first, period, beta, float(theta[N_MECH + 1]),
                       float(theta[N_MECH + 2]), min(1.0, period / RECONSTRUCT_TIME_S),
                       RECONSTRUCT_SUBSTEPS, out1, out2)
    out = []
    rng = np.random.default_rng(seed)
    for x, p, d in ((out1, upd.p1, quanta[0]), (out2, upd.p2, quanta[1])):
        if d > 0.0:  # outside the sample's cell (noise, the model's error): anywhere in it
            x = np.where(np.abs(x - p) < 0.5 * d, x, p + rng.uniform(-0.5, 0.5, len(p)) * d)
        out.append(x if d > 0.0 else p.copy())
    return out[0], out[1]


def requantise(x: np.ndarray, quantum: float, offset: float) -> np.ndarray:
    """``x`` quantised to ``quantum`` on a grid shifted by ``offset``."""
    return quantum * np.round((x - offset) / quantum) + offset


def _normal_solve(m: np.ndarray, cols: list[int], out_col: int, n: int, var0: float = 0.0
                  ) -> np.ndarray:
    """Least squares from the normal equations ``m = X^T X`` of the stacked columns
    (columns scaled to unit diagonal first); ``var0`` is taken out of the first column's
    ``n`` rows (the noise correction)."""
    h = m[np.ix_(cols, cols)].copy()
    h[0, 0] -= n * var0
    g = m[cols, out_col]
    d = np.sqrt(np.diag(m)[cols])
    d[d == 0.0] = 1.0
    return np.linalg.solve(h / np.outer(d, d), g / d) / d


def point_fit(reg: np.ndarray, rows1: np.ndarray, rows2: np.ndarray, var_phi: float
              ) -> np.ndarray:
    """The batch estimate as :func:`analyze_run` makes it (force rows ``rows1``, flow
    rows ``rows2``: the midpoint of the flow fits without and with the noise correction
    ``var_phi`` on ``H[FL']``), without bounds and uncertainty."""
    x1 = reg[rows1, :10]
    x2 = reg[rows2, :10]
    m1, m2 = x1.T @ x1, x2.T @ x2
    th1 = _normal_solve(m1, [0, 1, 2, 3, 4], 8, len(rows1))
    raw = _normal_solve(m2, [5, 6, 7], 9, len(rows2))
    full = raw
    if var_phi > 0.0:
        try:
            full = _normal_solve(m2, [5, 6, 7], 9, len(rows2), var_phi)
        except np.linalg.LinAlgError:
            pass
    return np.concatenate([th1, 0.5 * (raw + full)])


@dataclass(frozen=True)
class QuantisationFloor:
    """What the DBC's resolution does to the batch estimate (:func:`quantisation_floor`):
    a bound, per parameter, of the error it can leave."""

    bias: np.ndarray  # estimate from the logged signals minus that from the reconstruction
    worst: np.ndarray  # sum over the signals of the largest deviation over grid offsets
    reconstructed: np.ndarray  # the estimate from the reconstructed signals
    per_signal: dict[str, np.ndarray]  # each signal's largest deviation
    offsets: int
    resolution: dict[str, float]

    @property
    def bound(self) -> np.ndarray:
        """The bound: ``|bias| + worst``."""
        return np.abs(self.bias) + self.worst


def quantisation_floor(est: Estimator, upd: Updates, first: np.ndarray, rows1: np.ndarray,
                       rows2: np.ndarray, resolution: dict[str, float], theta: np.ndarray,
                       var_phi: float,
                       offsets: int = QUANT_OFFSETS, seed: int = QUANT_SEED
                       ) -> QuantisationFloor:
    """Propagate the DBC's quantisation through the filters and the batch fit.

    The signals are reconstructed below their resolution: the pressures with the model
    (:func:`reconstruct_pressures`, the estimate ``theta``), the angle and a sensed
    velocity by :func:`dequantise`; this stands in for the true signals. Each signal in
    turn is then quantised again to the DBC's resolution on ``offsets`` grids shifted by
    a fraction of a step (stratified), the filtered regressors are rebuilt and the fit
    is made again (rows ``rows1``, ``rows2`` of the updates, the noise correction
    ``var_phi`` fixed). Undithered, the quantisation error follows the motion, and a
    closed loop locks it there (the controller answers each step): a log's error can
    be as large as the worst grid offset's, and the signals' add up. So the bound is
    the largest deviation over the offsets, summed over the signals, plus the
    difference between the estimates from the logged and the reconstructed signals.
    """
    period = est.period_s
    span = int(round(QUANT_MAX_S / period))
    if len(upd) > span and len(rows1) and len(rows2):  # a long run: its first minutes
        upd = Updates(*(getattr(upd, f.name)[:span] for f in fields(Updates)))
        first, rows1, rows2 = first[:span], rows1[rows1 < span], rows2[rows2 < span]
    # (Not the velocity: it enters only the friction's sign, saturated where the boom
    # moves; re-quantising it changes nothing there.)
    keys = {"q": "angle_rad", "p1": "pressure_a_pa", "p2": "pressure_b_pa"}
    quanta = {s: float(resolution.get(key, 0.0)) for s, key in keys.items()}
    quanta = {s: v for s, v in quanta.items() if v > 0.0}
    if not quanta or len(rows1) == 0 or len(rows2) == 0:
        zero = np.zeros(N_THETA)
        return QuantisationFloor(zero, zero, zero, {}, 0, {})
    smooth = {"q": upd.q, "p1": upd.p1, "p2": upd.p2}
    if "q" in quanta:
        smooth["q"] = dequantise(upd.q, quanta["q"])
    if "p1" in quanta or "p2" in quanta:
        smooth["p1"], smooth["p2"] = reconstruct_pressures(
            est.act, upd, first, theta, period, (quanta.get("p1", 0.0), quanta.get("p2", 0.0)))
    base = {}  # the full regressors for each angle series; pressures alone refiltered

    def estimate(sig: dict[str, np.ndarray]) -> np.ndarray:
        key = id(sig["q"])
        if key not in base:
            reg = regressions(est, upd, first, sig["q"], upd.w, sig["p1"], sig["p2"])
            base[key] = (sig["q"], reg)  # (the series is kept: its id stays unique)
        else:
            reg = regressions(est, upd, first, p1=sig["p1"], p2=sig["p2"], base=base[key][1])
        return point_fit(reg, rows1, rows2, var_phi)

    logged = estimate({"q": upd.q, "p1": upd.p1, "p2": upd.p2})
    ref = estimate(smooth)
    rng = np.random.default_rng(seed)
    per_signal = {}
    for s, d in quanta.items():
        grid = (np.arange(offsets) + rng.random()) / offsets * d
        dev = np.array([estimate({**smooth, s: requantise(smooth[s], d, o)}) - ref
                        for o in grid])
        if s == "q":
            base.clear()
        per_signal[keys[s]] = np.abs(dev).max(axis=0)
    worst = np.sum(list(per_signal.values()), axis=0)
    return QuantisationFloor(logged - ref, worst, ref, per_signal, offsets,
                             {keys[s]: d for s, d in quanta.items()})


def analyze_run(run: Run, cfg: GatewayConfig,
                progress: Callable[[float], None] | None = None) -> Analysis:
    """Replay, disturbed spans, batch fit, uncertainty (with the quantisation floor),
    excitation, convergence and the online comparison."""
    rep = replay(run, cfg, progress)
    t = run.t_s
    period = run.period_s
    act = Actuator(cfg.actuator)
    est = Estimator(cfg.estimator, act, period, compiled=False)
    upd = rep.updates
    spans = find_disturbances(run, rep, cfg)
    first = fit_restarts(upd, t, spans)
    reg = regressions(est, upd, first)
    warmup = int(math.ceil(WARMUP_FILTER_CONSTANTS * est.k / period))
    idx = np.arange(len(upd))
    since = idx - np.maximum.accumulate(np.where(first, idx, 0))
    fed = rep.row_update >= 0
    use = fed.copy()
    use[fed] = since[rep.row_update[fed]] >= warmup
    left_out = excluded_rows(t, spans)
    use &= ~left_out
    if use.sum() < 10 * len(PARAMETER_NAMES):
        why = f" ({len([s for s in spans if s.excluded])} disturbed spans left out)" \
            if spans else ""
        raise ValueError(f"{run.source}: only {int(use.sum())} usable samples of its "
                         f"{len(run)} ({run.counts.get('frames', 0)} frames){why}: too "
                         f"short to fit (the filters need {WARMUP_FILTER_CONSTANTS:g} time "
                         f"constants after each start)")
    rows = np.flatnonzero(use)
    u_rows = rep.row_update[rows]  # the updates the fits take
    lo, hi = np.array(cfg.estimator.theta_min), np.array(cfg.estimator.theta_max)
    filter_s = max(cfg.estimator.filter_time_constant_s, FILTER_PERIODS * period)
    lags = int(math.ceil(HAC_LAG_FILTER_CONSTANTS * filter_s / period))
    eps = cfg.actuator.friction_smoothing_rad_s
    moving = np.abs(reg[u_rows, 2]) >= MOVING_FRICTION_WIDTHS * eps
    if moving.sum() < 10 * len(PARAMETER_NAMES):
        moving = np.ones(len(u_rows), dtype=bool)
    u_moving = u_rows[moving]
    try:
        fit1 = batch_fit(reg[u_moving, :5], reg[u_moving, 8], lo[:N_MECH], hi[:N_MECH], lags)
    except np.linalg.LinAlgError:
        raise ValueError(_unexcited(run.source, len(u_moving), "motion")) from None
    gain = derivative_noise_gain(est)
    contiguous = np.concatenate([[False], np.diff(u_rows) == 1])

    sigma = (noise_bound_pa(upd.p1[u_rows], contiguous),
             noise_bound_pa(upd.p2[u_rows], contiguous))
    noise = np.zeros((N_THETA - N_MECH, N_THETA - N_MECH))
    noise[0, 0] = ((act.s1 * sigma[0]) ** 2 + (act.s2 * sigma[1]) ** 2) * gain
    a2, b2 = reg[u_rows, 5:8], reg[u_rows, 9]
    try:
        raw2 = batch_fit(a2, b2, lo[N_MECH:], hi[N_MECH:], lags)
    except np.linalg.LinAlgError:
        raise ValueError(_unexcited(run.source, len(u_rows), "pressure")) from None
    try:
        full2 = batch_fit(a2, b2, lo[N_MECH:], hi[N_MECH:], lags, noise)
    except np.linalg.LinAlgError:  # the bound exceeds the regressor's own spread
        full2 = raw2
    mid2 = 0.5 * (raw2.theta + full2.theta)
    sys2 = 0.5 * np.abs(full2.theta - raw2.theta)
    fit2 = Fit(mid2, np.sqrt(raw2.std ** 2 + (sys2 / CONFIDENCE_Z) ** 2), raw2.at_bound,
               raw2.residual_rms, raw2.condition, raw2.residuals)
    batch = np.concatenate([fit1.theta, fit2.theta])
    std = np.concatenate([fit1.std, fit2.std])
    at_bound = np.concatenate([fit1.at_bound, fit2.at_bound])
    qf = quantisation_floor(est, upd, first, u_moving, u_rows, run.resolution, batch,
                            float(noise[0, 0]))
    u_stat = CONFIDENCE_Z * std
    u95 = u_stat + qf.bound  # a bound on a systematic error adds to the 95 % band
    truth = run.truth if all(v is not None for v in run.truth) else None

    params = []
    for i, name in enumerate(PARAMETER_NAMES):
        tol = max(CONVERGED_FRACTION * abs(batch[i]), u95[i])
        row: dict[str, Any] = {
            "name": name,
            "batch": float(batch[i]),
            "uncertainty_95": float(u95[i]),
            "uncertainty_95_statistical": float(u_stat[i]),
            "uncertainty_95_quantisation": float(qf.bound[i]),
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
            row["true_within_uncertainty"] = bool(abs(batch[i] - tv) <= u95[i])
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
            "final": {n: _float_or_none(v) for n, v in zip(PARAMETER_NAMES, _last_online(run))},
        }
    ex_late = rep.excitation[len(rep.excitation) // 2:]
    k_s = filter_s
    summary = {
        "source": run.source,
        "samples": len(run),
        "duration_s": float(t[-1] - t[0] + period) if len(t) else 0.0,
        "plant_clock": "lockstep" if run.lockstep else "realtime",
        "usable_samples": int(use.sum()),
        "skipped_implausible": rep.skipped,
        "parameters": params,
        "disturbances": {
            "spans": [s.as_dict() for s in spans],
            "excluded_spans": sum(s.excluded for s in spans),
            "excluded_samples": int(left_out.sum()),
            "excluded_s": float(sum(min(sp.excluded_to_s, t[-1] + period)
                                    - max(sp.excluded_from_s, t[0])
                                    for sp in spans if sp.excluded)),
            "margin_before_s": MARGIN_FILTER_CONSTANTS * k_s,
            "settle_after_s": SETTLE_FILTER_CONSTANTS * k_s,
        },
        "quantisation": {
            "resolution": qf.resolution,
            "grid_offsets": qf.offsets,
            "reconstructed": [float(v) for v in qf.reconstructed],
            "logged_minus_reconstructed": [float(v) for v in qf.bias],
            "worst_offset": {k: [float(x) for x in v] for k, v in qf.per_signal.items()},
        },
        "fit": {"force": {"rows": int(moving.sum()), "residual_rms_nm": fit1.residual_rms,
                          "condition": fit1.condition},
                "flow": {"rows": int(len(u_rows)), "residual_rms_m2_s": fit2.residual_rms,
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
    du = _decimate(len(rows))
    res = np.zeros((len(du), 2))
    res[:, 1] = fit2.residuals[du]
    res[:, 0] = (reg[u_rows[du], 8] - reg[u_rows[du], :5] @ fit1.theta)
    return Analysis(run.source, summary, t[d], rep.theta[d], t[run.estimate_row],
                    run.estimate_index, run.estimate_value, rep.excitation_t_s,
                    rep.excitation, t[rows[du]], res,
                    tuple((s.excluded_from_s, s.excluded_to_s) for s in spans if s.excluded))


def _last_online(run: Run) -> list[float | None]:
    last: list[float | None] = [None] * len(PARAMETER_NAMES)
    for i in range(len(PARAMETER_NAMES)):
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
    truncated: str | None = None  # how the file shows it was cut short, if it does


def analyze_log(path: str, dbc: str | None = None, config: str = "default",
                progress: Callable[[float], None] | None = None,
                profile: str | None = None) -> LogResult:
    """Read, rebuild and analyse every run of one log file; errors are returned, not
    raised, so that one bad file among many is a row of the table (picklable: this is
    what ``--jobs`` processes and Dask workers run). ``profile``: the device profile
    the gateway ran with (default: the project's, on ``dbc``)."""
    from .codec import open_codec
    from .config import GatewayError, load_config
    from .recording import build_runs, read_frames

    start = time.perf_counter()
    frames = None
    try:
        cfg = load_config(config)
        codec = open_codec(profile, dbc)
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
        cut = None if frames is None else frames.truncated
        return LogResult(path, error=str(exc) + (f" (the file is truncated: {cut})"
                                                 if cut else ""),
                         wall_s=time.perf_counter() - start, truncated=cut)
    return LogResult(path, tuple(out), None, time.perf_counter() - start, len(frames),
                     frames.truncated)


def analyze_logs(paths: list[str], dbc: str | None = None, config: str = "default",
                 jobs: int = 1, scheduler: str | None = None,
                 progress: Callable[[float], None] | None = None,
                 profile: str | None = None) -> list[LogResult]:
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
            results.append(analyze_log(p, dbc, config, part, profile))
        return results
    return parallel_map(analyze_log, paths, jobs, scheduler, progress, dbc=dbc, config=config,
                        profile=profile)


def _fmt(v: float | None, spec: str = ".5g") -> str:
    return "" if v is None else format(v, spec)


def table(results: list[LogResult]) -> str:
    """One row per run (per log, unless a log holds several): batch estimates with
    their 95 % uncertainty, relative errors where the truth is known."""
    head = ["log", "samples", "left out"] + [f"{n} (±95 %)" for n in PARAMETER_NAMES] + \
        ["online"]
    rows = []
    notes = []
    for res in results:
        if res.error is not None:
            rows.append([Path(res.path).name, "error: " + res.error])
            continue
        for a in res.analyses:
            s = a.summary()
            dist = s.get("disturbances", {})
            spans = [d for d in dist.get("spans", []) if d["excluded"]]
            cells = [s["source"], str(s["samples"]),
                     f"{len(spans)} span{'' if len(spans) == 1 else 's'}, "
                     f"{dist.get('excluded_s', 0.0):.2f} s" if spans else "-"]
            for d in dist.get("spans", []):
                notes.append(f"{s['source']}: {d['start_s']:.3f}-{d['end_s']:.3f} s "
                             + (f"(left out {max(d['excluded_from_s'], 0.0):.3f}-"
                                f"{d['excluded_to_s']:.3f} s): " if d["excluded"] else ": ")
                             + d["why"])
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
    if notes:
        lines += ["", "disturbed spans (sample time; left out of the batch fit):"]
        lines += ["  " + n for n in notes]
    cut = [f"  {Path(r.path).name}: {r.truncated}" for r in results
           if r.truncated and r.error is None]
    if cut:
        lines += ["", "truncated logs (analysed up to where they end):", *cut]
    return "\n".join(lines)


def _spans_markdown(s: dict[str, Any]) -> list[str]:
    dist = s.get("disturbances", {})
    spans = dist.get("spans", [])
    q = s.get("quantisation", {})
    out = [""]
    if q.get("resolution"):
        res = ", ".join(f"{k} {v:g}" for k, v in q["resolution"].items())
        out += [f"The ± 95 % holds the statistical band (Newey-West and the noise "
                f"correction) plus a bound of what the DBC's resolution ({res}) can leave "
                f"in the estimate ({q['grid_offsets']} grid offsets per signal).", ""]
    if not spans:
        return out + ["No disturbed spans found.", ""]
    out += [f"Disturbed spans ({dist['excluded_s']:.2f} s left out of the batch fit; "
            f"{dist['margin_before_s']:.3g} s before and {dist['settle_after_s']:.3g} s "
            f"after each, for the filters to settle):", "",
            "| from (s) | to (s) | left out | filters restarted | why |",
            "|---|---|---|---|---|"]
    for d in spans:
        left = f"{max(d['excluded_from_s'], 0.0):.3f}-{d['excluded_to_s']:.3f} s" \
            if d["excluded"] else "kept"
        out.append(f"| {d['start_s']:.3f} | {d['end_s']:.3f} | {left} | "
                   f"{'yes' if d['filters_restarted'] else 'no'} | {d['why']} |")
    return out + [""]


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
                    f"force regression; analysed in {res.wall_s:.1f} s."
                    + (f" **The file is truncated:** {res.truncated}." if res.truncated
                       else ""), "",
                    "| parameter | batch | ± 95 % | of which quantisation | true | error "
                    "| online replay (final) | online in log (final) | converged after (s) |",
                    "|---|---|---|---|---|---|---|---|---|"]
            online_final = (s["online"] or {}).get("final", {})
            for p in s["parameters"]:
                err = p.get("batch_error_rel")
                out.append(
                    f"| {p['name']} | {p['batch']:.6g} | {p['uncertainty_95']:.2g} | "
                    f"{p.get('uncertainty_95_quantisation', 0.0):.2g} | "
                    f"{_fmt(p.get('true'))} | "
                    f"{'' if err is None else f'{100 * err:+.3f} %'}"
                    f"{' (inside)' if p.get('true_within_uncertainty') else ''} | "
                    f"{p['online_replay_final']:.6g} | {_fmt(online_final.get(p['name']))} | "
                    f"{_fmt(p['convergence_time_s'], '.2f')} |")
            out += _spans_markdown(s)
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
