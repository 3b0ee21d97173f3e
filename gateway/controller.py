"""DIARC and DARC control laws (paper section III-A), one sample at a time.

Notation (paper eqs. 13-27; units SI, angle in rad)::

    z1 = q - qd,  xr = qd' - k1 z1,  z2 = q' - xr                    (13)
    Psi1^T theta = I xr' + f s(q') + Bf q' - d1n + G0 cos q   (d1n as in eq. 1; G0 estimated)
    F_Ld = [Psi1^T theta_hat - I_min kF1 z2 - dc1_hat] / Jx    (15), (22)
    z3 = FL - F_Ld
    Q_Ld = Jx f1 q' + Psi2^T theta_hat + Y_Q - dc2_hat - (1/beta)_min kQ1 z3   (18), (22)
    Psi2^T theta = (1/beta) F_Ld'c - f2 d21n - f3 d22n,  Y_Q = -Jx (w1/w2) z2
    dc_i_hat' = Proj(gamma_i z_{i+1})                                  (23)
    xv_d = Q_Ld / (kq g(P1, P2)),  saturated                           (valve map inverse)
    u = the command that makes the modelled spool answer xv_d          (SpoolModel)

``F_Ld'c`` is the calculable part of ``dF_Ld/dt``: the partial derivatives of ``F_Ld``
taken analytically, with ``q''`` replaced by the model's acceleration
``(Jx FL - G0 cos q - f s - Bf q' + d1n) / I`` under ``theta_hat``.

The valve map gives the spool position ``xv_d`` (V) that passes the flow wanted; with a
spool model in the configuration (:class:`gateway.actuator.SpoolModel`) the command sent
is shaped so that the modelled spool answers ``xv_d`` faster than the bare spool would,
and the estimator learns from the modelled spool position, not from the command.

DIARC takes ``theta_hat`` from the indirect estimator (:mod:`gateway.estimator`) and
adds the fast dynamic compensation ``dc1_hat, dc2_hat``. DARC (Yao and Tomizuka's direct
ARC) adapts ``theta_hat`` from the tracking errors,
``theta_hat' = Proj(-G_z2 Psi1 z2 - G_z3 Psi2 z3)``, and has no ``dc`` terms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
from numba import njit

from .actuator import EPS, Actuator, SpoolModel, command_for_flow, kinematics
from .config import (DARC_PERIOD_EXPONENTS, N_MECH, N_THETA, PERIOD_EXPONENTS, GatewayConfig,
                     tuning)
from .estimator import Estimator
from .trajectory import Reference


class StateEstimate(NamedTuple):  # a per-sample record: see gateway.measurement.Measurement
    """What the controller uses: angle (rad), velocity (rad/s), pressures (Pa)."""

    angle_rad: float
    velocity_rad_s: float
    pressure_a_pa: float
    pressure_b_pa: float


class ControlOutput(NamedTuple):  # a per-sample record: see gateway.measurement.Measurement
    """One sample's result: valve command (V) and the errors that produced it."""

    command_v: float
    z1_rad: float
    z2_rad_s: float
    z3_n: float
    model_accel_rad_s2: float  # under theta_hat, for the observer (predicted_accel)


@njit(cache=True)
def model_accel(jx: float, cos_q: float, fl: float, s: float, w: float,
                theta: np.ndarray) -> float:  # pragma: no cover - compiled
    """Paper eq. (1) solved for ``q''`` (rad/s^2) under ``theta``: Jacobian ``jx``
    (m/rad), ``cos q``, cylinder force ``fl`` (N), ``s = s(q')``, ``w = q'`` (rad/s)."""
    return (jx * fl - theta[4] * cos_q - theta[1] * s - theta[2] * w + theta[3]) / theta[0]


@njit(cache=True)
def predicted_accel(acc: float, ds: float, theta: np.ndarray,
                    period_s: float) -> float:  # pragma: no cover - compiled
    """The mean acceleration (rad/s^2) over the next period ``T = period_s`` (s) that
    the velocity observer predicts with: the model's ``acc`` integrated exactly over the
    period under its damping linearised at this velocity, ``v' = acc - c (v - v0)``::

        acc (1 - exp(-T c)) / (T c),   c = (f ds + Bf) / I   (1/s, ds = s'(q'), s/rad)

    The friction's smoothing makes ``c`` large near rest (``f / (I eps)``: 250 /s at
    10 ms), and the explicit step ``v + T acc`` is unstable once ``T c > 2``: the observed
    velocity then oscillates, growing, with the boom at rest, and the valve chatters.
    This step is stable at any period and is the explicit one where ``T c`` is small
    (1 ms: the same tracking, ten seeds). An implicit Euler step, ``acc / (1 + T c)``,
    is stable too but damps more: 2 ms 9.7e-5 rad against 7.3e-5 (README: slower loops).
    """
    x = period_s * (theta[1] * ds + theta[2]) / theta[0]
    return acc * (-math.expm1(-x) / x) if x > 1e-9 else acc


@njit(cache=True)
def backstepping_law(act, gains, qd, wd, ad, jd, q, w, p1, p2, theta, dc1, dc2, supply_pa,
                     psi):  # pragma: no cover - compiled
    """The law of the module docstring for one sample.

    Parameters
    ----------
    act : ndarray
        :attr:`gateway.actuator.Actuator.constants`.
    gains : ndarray
        ``k1`` (1/s), ``I_min kF1`` (N m s/rad), ``(1/beta)_min kQ1`` (m^2/(s N)),
        ``w1/w2`` (m), the loop's period (s); ``w T gamma_dc1``, ``w T gamma_dc2``, the
        part of the fast compensation's step this sample's ``z2``, ``z3`` enter now
        (0: none; see :meth:`Diarc.step`), and the bounds ``dc1_max``, ``dc2_max``.
    qd, wd, ad, jd : float
        Reference angle (rad), velocity, acceleration and jerk (rad/s^n).
    q, w, p1, p2 : float
        Angle (rad), velocity (rad/s), chamber pressures (Pa).
    theta : ndarray
        ``theta_hat`` (8).
    dc1, dc2 : float
        Fast compensation ``dc1_hat`` (N m), ``dc2_hat`` (m^2/s) before this sample.
    supply_pa : float
        The valve map's supply pressure (Pa).
    psi : ndarray
        Out: ``Psi1`` (5) then ``Psi2`` (3), for direct adaptation.

    Returns
    -------
    tuple of float
        Spool position wanted (V, saturated), ``z1`` (rad), ``z2`` (rad/s), ``z3`` (N),
        the model's acceleration (rad/s^2) under ``theta`` for the observer
        (:func:`predicted_accel`), and the ``dc1_hat``, ``dc2_hat`` the command used.
    """
    k1, c1, c2, coupling = gains[0], gains[1], gains[2], gains[3]
    i_h, f_h, bf_h, d1_h, g0_h, ib_h, d21_h, d22_h = (
        theta[0], theta[1], theta[2], theta[3], theta[4], theta[5], theta[6], theta[7])
    jx, djx, v1, v2 = kinematics(act, q)
    cos_q = math.cos(q)
    g, dg = g0_h * cos_q, -g0_h * math.sin(q)
    s1, s2, eps = act[0], act[1], act[EPS]

    z1 = q - qd
    xr = wd - k1 * z1
    z2 = w - xr
    xr_dot = ad - k1 * (w - wd)
    s = math.tanh(w / eps)
    ds = (1.0 - s * s) / eps

    if gains[5] > 0.0:  # the part of dc1's step taken on this sample's z2 (Diarc.step)
        dc1 = min(max(dc1 + gains[5] * z2, -gains[7]), gains[7])
    n = i_h * xr_dot + f_h * s + bf_h * w - d1_h + g - c1 * z2 - dc1
    f_ld = n / jx
    fl = p1 * s1 - p2 * s2
    z3 = fl - f_ld
    if gains[6] > 0.0:  # the same for dc2 on z3
        dc2 = min(max(dc2 + gains[6] * z3, -gains[8]), gains[8])

    acc = model_accel(jx, cos_q, fl, s, w, theta)
    acc_obs = predicted_accel(acc, ds, theta, gains[4])
    n_q = dg - c1 * k1
    n_w = -i_h * k1 + f_h * ds + bf_h - c1
    n_t = i_h * (jd + k1 * ad) + c1 * (ad + k1 * wd)
    f_ld_dot = (n_q * w + n_w * acc + n_t) / jx - n * djx * w / (jx * jx)

    f1 = s1 * s1 / v1 + s2 * s2 / v2
    f2 = s1 / v1
    f3 = s2 / v2
    q_ld = (jx * f1 * w + ib_h * f_ld_dot - f2 * d21_h - f3 * d22_h
            - jx * coupling * z2 - dc2 - c2 * z3)
    u = command_for_flow(act, q_ld, p1, p2, v1, v2, supply_pa)

    psi[0], psi[1], psi[2], psi[3], psi[4] = xr_dot, s, w, -1.0, cos_q
    psi[5], psi[6], psi[7] = f_ld_dot, -f2, -f3
    return u, z1, z2, z3, acc_obs, dc1, dc2


class BacksteppingLaw:
    """The shared control structure; ``compute`` is a pure function of its inputs."""

    def __init__(self, cfg: GatewayConfig, actuator: Actuator,
                 exponents: Mapping[str, float] = PERIOD_EXPONENTS) -> None:
        self.act = actuator
        g = tuning(cfg, exponents=exponents)  # the gains at this loop's period
        #: The actuator's constants with the friction smoothing of this loop rate.
        self.constants = actuator.constants.copy()
        self.constants[EPS] = g.friction_smoothing_rad_s
        self.k1 = g.k1
        self.c1 = cfg.estimator.theta_min[0] * g.kf1  # I_min kF1 (N m s/rad)
        self.c2 = cfg.estimator.theta_min[N_MECH] * g.kq1  # (1/beta)_min kQ1 (m^2/(s N))
        self.coupling = cfg.diarc.coupling_w1_w2_m
        self.period_s = cfg.loop.period_s
        # [5], [6]: the fast compensation's step within the law, set by Diarc
        self._gains = np.array([self.k1, self.c1, self.c2, self.coupling, self.period_s,
                                0.0, 0.0, cfg.diarc.dc1_max_nm, cfg.diarc.dc2_max_m2_s])
        #: ``dc1_hat``, ``dc2_hat`` that the last :meth:`compute` used.
        self.dc_used = (0.0, 0.0)
        self.theta_min = cfg.estimator.theta_min
        self.theta_max = cfg.estimator.theta_max
        self.eps = g.friction_smoothing_rad_s
        # Regressors of the last call, for direct adaptation (DARC): views of one array.
        self._psi = np.zeros(N_THETA)
        self.psi1, self.psi2 = self._psi[:N_MECH], self._psi[N_MECH:]
        # Compile (or load from numba's cache) now, not in the first period.
        self.compute(Reference(0.0, 0.0, 0.0, 0.0), StateEstimate(0.0, 0.0, 1.0, 1.0),
                     np.array(cfg.estimator.theta_initial, dtype=float), 0.0, 0.0)
        self.model_accel(StateEstimate(0.0, 0.0, 1.0, 1.0),
                         np.array(cfg.estimator.theta_initial, dtype=float))

    def tare_static_load(self, x: StateEstimate, theta: np.ndarray) -> None:
        """Start ``d1n_hat`` at the load that the measured force holds (boom at rest).

        At rest eq. (1) reads ``0 = Jx FL - G0 cos q + d1``, so the first sample gives
        ``d1n`` exactly under the initial ``G0_hat`` (a payload error goes into ``d1n``
        first, and the estimator tells the two apart once the boom moves); starting from
        the configured 0 instead would make the boom drop by the 5 N m of the default
        plant before the estimator has caught up (a start-up bump, like a load cell
        before its tare). The estimate stays within its bounds.
        """
        kin = self.act.kinematics(x.angle_rad)
        fl = x.pressure_a_pa * self.act.s1 - x.pressure_b_pa * self.act.s2
        d1 = theta[4] * math.cos(x.angle_rad) - kin.jx * fl
        theta[3] = min(max(d1, self.theta_min[3]), self.theta_max[3])

    def model_accel(self, x: StateEstimate, theta: np.ndarray) -> float:
        """The model's acceleration (rad/s^2) at state ``x`` under ``theta`` for the
        observer, as :meth:`compute` gives it (:func:`predicted_accel`)."""
        fl = x.pressure_a_pa * self.act.s1 - x.pressure_b_pa * self.act.s2
        kin = self.act.kinematics(x.angle_rad)
        s = math.tanh(x.velocity_rad_s / self.eps)
        acc = model_accel(kin.jx, math.cos(x.angle_rad), fl, s, x.velocity_rad_s, theta)
        return predicted_accel(acc, (1.0 - s * s) / self.eps, theta, self.period_s)

    def compute(self, ref: Reference, x: StateEstimate, theta: np.ndarray,
                dc1: float, dc2: float) -> ControlOutput:
        """:func:`backstepping_law` for reference ``ref`` at state ``x``."""
        res = backstepping_law(
            self.constants, self._gains, ref.angle_rad, ref.velocity_rad_s,
            ref.accel_rad_s2, ref.jerk_rad_s3, x.angle_rad, x.velocity_rad_s,
            x.pressure_a_pa, x.pressure_b_pa, theta, dc1, dc2, self.act.supply_pressure_pa,
            self._psi)
        self.dc_used = (res[5], res[6])
        return ControlOutput(res[0], res[1], res[2], res[3], res[4])


class SpoolFollower:
    """The controller protocol's parts that only keep the spool model following the
    valve (``spool``, ``_u_held``): a controller that learns nothing between its steps
    (DARC, :class:`gateway.pid.Pid`) takes them as they are."""

    spool: SpoolModel
    _u_held: float

    def observe(self, x: StateEstimate) -> None:
        """A sample while not in control (safe state): the spool model follows the valve."""
        self.spool.advance(self._u_held)

    def applied(self, command_v: float) -> None:
        """The command actually held on the valve: the spool model's input."""
        self._u_held = command_v

    def restart(self) -> None:
        """After a long gap: the spool is taken to have settled at the command held."""
        self.spool.settle(self._u_held)


class Diarc(SpoolFollower):
    """Direct/indirect ARC: indirect ``theta_hat`` plus fast dynamic compensation."""

    name = "diarc"

    def __init__(self, cfg: GatewayConfig, actuator: Actuator) -> None:
        self.law = BacksteppingLaw(cfg, actuator)
        self.estimator = Estimator(cfg.estimator, actuator, cfg.loop.period_s)
        self.spool = SpoolModel(cfg.valve, cfg.loop.period_s, actuator.u_max)
        g = tuning(cfg)
        self.dt = cfg.loop.period_s
        self.gamma_dc1, self.gamma_dc2 = g.gamma_dc1, g.gamma_dc2
        self.dc1_max, self.dc2_max = cfg.diarc.dc1_max_nm, cfg.diarc.dc2_max_m2_s
        self.dc1 = 0.0
        self.dc2 = 0.0
        #: The share of each period's step of ``dc1``, ``dc2`` taken on the sample's own
        #: errors before the command (:data:`gateway.config.DC_STEP_WEIGHT`).
        self.dc_weight = g.dc_step_weight
        self.law._gains[5] = self.dc_weight * self.dt * self.gamma_dc1
        self.law._gains[6] = self.dc_weight * self.dt * self.gamma_dc2
        self._u_held = 0.0
        self._started = False

    @property
    def theta(self) -> np.ndarray:
        return self.estimator.theta

    def step(self, ref: Reference, x: StateEstimate, periods: int = 1) -> ControlOutput:
        """One control period; ``periods`` > 1 after samples lost on the bus (the fast
        compensation integrates over the time that passed).

        The fast compensation ``dc' = gamma z`` is stepped so that with weight
        ``w = dc_weight`` the command of sample ``k`` uses
        ``dc_k = dc_k-1 + T gamma ((1 - w) z_k-1 + w z_k)`` (clipped to its bounds):
        ``w = 0`` is the forward Euler step (``z_k`` first acts at ``k + 1``), ``w = 1/2``
        the trapezoidal rule. ``z2`` does not depend on ``dc1`` nor ``z3`` on ``dc2``, so
        the law can take the ``w`` part on the sample's own errors before its command.
        """
        theta = self._learn(x)
        out = self.law.compute(ref, x, theta, self.dc1, self.dc2)
        w = self.dc_weight
        if w:
            self.dc1, self.dc2 = self.law.dc_used
        dt = self.dt * (periods - w)  # the rest of this period's step, and lost ones
        self.dc1 = min(max(self.dc1 + dt * self.gamma_dc1 * out.z2_rad_s, -self.dc1_max),
                       self.dc1_max)
        self.dc2 = min(max(self.dc2 + dt * self.gamma_dc2 * out.z3_n, -self.dc2_max),
                       self.dc2_max)
        u = self.spool.command(out.command_v)
        self._u_held = u
        return out if u == out.command_v else ControlOutput(
            u, out.z1_rad, out.z2_rad_s, out.z3_n, out.model_accel_rad_s2)

    def _update(self, x: StateEstimate) -> np.ndarray:
        """The estimator's update over the period now ending, with the spool position
        the model gives at its start and end under the command held."""
        start, end = self.spool.advance(self._u_held)
        return self.estimator.update(x.angle_rad, x.velocity_rad_s, x.pressure_a_pa,
                                     x.pressure_b_pa, end, start)

    def _learn(self, x: StateEstimate) -> np.ndarray:
        """:meth:`_update`; the first sample in control also tares ``d1n``."""
        theta = self._update(x)
        if not self._started:
            self._started = True
            self.law.tare_static_load(x, theta)
        return theta

    def replay(self, x: StateEstimate) -> float:
        """A recorded sample in control: learn as :meth:`step` does, without computing a
        command (the log has it; :meth:`applied` books it), and return the model's
        acceleration (rad/s^2) for the observer. Offline analysis runs through this."""
        return self.law.model_accel(x, self._learn(x))

    def observe(self, x: StateEstimate) -> None:
        """A sample while not in control (safe state): keep the estimator's filters fed."""
        self._update(x)

    def restart(self) -> None:
        """After a long gap in the samples: the estimator's filters start again, and the
        spool is taken to have settled at the command held."""
        self.estimator.restart_filters()
        self.spool.settle(self._u_held)


class Darc(SpoolFollower):
    """Direct ARC baseline: ``theta_hat`` adapted from the tracking errors z2, z3."""

    name = "darc"

    def __init__(self, cfg: GatewayConfig, actuator: Actuator) -> None:
        self.law = BacksteppingLaw(cfg, actuator, DARC_PERIOD_EXPONENTS)
        self.spool = SpoolModel(cfg.valve, cfg.loop.period_s, actuator.u_max)
        dt = cfg.loop.period_s
        self.g_z2 = np.array(cfg.darc.gamma_z2) * dt
        self.g_z3 = np.array(cfg.darc.gamma_z3) * dt
        self.theta_min = np.array(cfg.estimator.theta_min)
        self.theta_max = np.array(cfg.estimator.theta_max)
        self._theta = np.array(cfg.estimator.theta_initial, dtype=float)
        self._u_held = 0.0
        self._started = False

    @property
    def theta(self) -> np.ndarray:
        return self._theta

    def step(self, ref: Reference, x: StateEstimate, periods: int = 1) -> ControlOutput:
        """One control period; ``periods`` > 1 after samples lost on the bus."""
        self.spool.advance(self._u_held)
        if not self._started:
            self._started = True
            self.law.tare_static_load(x, self._theta)
        out = self.law.compute(ref, x, self._theta, 0.0, 0.0)
        th = self._theta
        th[:N_MECH] -= periods * self.g_z2 * self.law.psi1 * out.z2_rad_s
        th[N_MECH:] -= periods * self.g_z3 * self.law.psi2 * out.z3_n
        np.clip(th, self.theta_min, self.theta_max, out=th)
        u = self.spool.command(out.command_v)
        self._u_held = u
        return out if u == out.command_v else ControlOutput(
            u, out.z1_rad, out.z2_rad_s, out.z3_n, out.model_accel_rad_s2)
