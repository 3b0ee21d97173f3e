"""The industrial baseline: a PI position loop with velocity and gravity feed-forward, and
pressure (force) feedback on the cylinder, tuned from the told model by one rule.

What such booms run in the field, stated in this project's terms (SI units, angle in
rad; ``theta0`` = ``[estimator] theta_initial``, the model the user told, never
adapted)::

    e = qd - q
    w_cmd = qd' + kp e + ki integral(e)                       velocity demand (rad/s)
    F_t = (I qd'' + G0 cos q - d1n) / Jx                     the force that holds the load
                                                              and gives qd'' (N)
    Q_L = Jx f1 w_cmd - c_F (FL - F_t)                        load flow (the law's units)
    u = the command the valve map gives Q_L (measured pressures), then the spool model

``Jx f1 w_cmd`` is the flow that moves the cylinder at ``w_cmd`` (velocity feed-forward
through the valve map inverse, which the measured pressures load-compensate); the force
term is the classic pressure feedback: it damps the oil column's resonance and, with
``F_t``, holds gravity without the integrator having to (gravity feed-forward; the
reference's inertial force with it, so that the feedback does not brake the moves).

The tuning rule (:func:`pid_gains`): the oil column's natural frequency with the told
inertia and stiffness, ``wh(q) = Jx sqrt(f1 / ((1/beta) I))`` (rad/s), at its lowest over
``[safety]``'s range; the position loop's crossover ``kp = min(wh_min / 2, 2 pi
f_valve / 5, 0.3 / T)`` (half the column, a fifth of the valve's bandwidth, 0.3 of the
loop's rate in rad/s); the integrator's zero a quarter below it, ``ki = kp^2 / 4``; the
column damped to ``zeta = 0.4`` at each angle, ``c_F = 2 zeta wh(q) (1/beta)``. The
integrator holds while the command is at its limit, and at most a tenth of the full
command's speed.

Chosen on the realistic preset and plant (80 Hz spool, realistic sensing, seeds 0-2, at
1, 2, 5 and 10 ms): the static pressure feedback turns every force the told model
misses into a velocity error, so less damping tracks better, until the column rings
(``zeta = 0.2`` at 1 ms, or a crossover of ``2 wh_min / 3`` with ``zeta = 0.3``: limit
cycles of 7-8e-3 rad); this rule keeps a step from both edges. A high-passed
("dynamic") pressure feedback did no better: 2.4e-4 rad at best, limit cycles nearby.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .actuator import Actuator, SpoolModel, command_for_flow
from .config import GatewayConfig
from .controller import BacksteppingLaw, ControlOutput, SpoolFollower, StateEstimate
from .trajectory import Reference

#: The oil column's damping ratio the force feedback aims at.
COLUMN_DAMPING = 0.4
#: The position loop's crossover over the oil column's lowest natural frequency, the
#: valve's bandwidth and the loop's rate (rad/s per rad/s, per Hz, per Hz).
CROSSOVER_SHARES = (1 / 2, 2 * math.pi / 5, 0.3)
#: The integrator's share of the full command's speed, at most.
INTEGRAL_SPEED_SHARE = 0.1


class PidGains(NamedTuple):
    """:func:`pid_gains`' result."""

    kp_1_s: float  # position gain (1/s): the loop's crossover
    ki_1_s2: float  # integral gain (1/s^2)
    column_hz: float  # the oil column's lowest natural frequency (Hz), told model
    limited_by: str  # what set kp: "column", "valve" or "period"


def column_frequency_rad_s(act: Actuator, theta: np.ndarray, q: float) -> float:
    """The oil column's natural frequency (rad/s) at angle ``q``: ``Jx sqrt(f1 /
    ((1/beta) I))``, with ``f1 = S1^2/V1 + S2^2/V2`` (m^4/m^3)."""
    k = act.kinematics(q)
    f1 = act.s1 ** 2 / k.v1 + act.s2 ** 2 / k.v2
    return k.jx * math.sqrt(f1 / (theta[5] * theta[0]))


def pid_gains(cfg: GatewayConfig) -> PidGains:
    """The rule of this module's docstring on the told model (``theta_initial``)."""
    act, theta = Actuator(cfg.actuator), np.asarray(cfg.estimator.theta_initial)
    lo, hi = cfg.safety.angle_min_rad, cfg.safety.angle_max_rad
    wh = min(column_frequency_rad_s(act, theta, q) for q in np.linspace(lo, hi, 41))
    valve_hz = cfg.valve.bandwidth_hz if cfg.valve.order else math.inf
    limits = {"column": CROSSOVER_SHARES[0] * wh, "valve": CROSSOVER_SHARES[1] * valve_hz,
              "period": CROSSOVER_SHARES[2] / cfg.loop.period_s}
    limited_by = min(limits, key=limits.get)
    kp = limits[limited_by]
    return PidGains(kp, kp * kp / 4.0, wh / (2 * math.pi), limited_by)


class Pid(SpoolFollower):
    """PI position loop with velocity and gravity feed-forward and pressure feedback
    (this module's docstring); the controller protocol of :class:`gateway.controller.Diarc`
    without an estimator: ``theta`` is the told model throughout."""

    name = "pid"

    def __init__(self, cfg: GatewayConfig, actuator: Actuator) -> None:
        self.act = actuator
        self.law = BacksteppingLaw(cfg, actuator)  # the model's acceleration, the tare
        self.spool = SpoolModel(cfg.valve, cfg.loop.period_s, actuator.u_max)
        self.gains = pid_gains(cfg)
        self.dt = cfg.loop.period_s
        self._theta = np.array(cfg.estimator.theta_initial, dtype=float)
        self._integral_max = INTEGRAL_SPEED_SHARE * actuator.speed_limit_rad_s(
            cfg.safety.command_limit_v, cfg.safety.angle_min_rad, cfg.safety.angle_max_rad)
        self._limit_v = min(cfg.safety.command_limit_v, actuator.u_max)
        self._integral = 0.0  # ki times the integral of e (rad/s)
        self._u_held = 0.0
        self._started = False

    @property
    def theta(self) -> np.ndarray:
        """The told model (``[estimator] theta_initial``, ``d1n`` tared at the start)."""
        return self._theta

    def step(self, ref: Reference, x: StateEstimate, periods: int = 1) -> ControlOutput:
        """One control period; ``periods`` > 1 after samples lost on the bus."""
        self.spool.advance(self._u_held)
        th = self._theta
        if not self._started:
            self._started = True
            self.law.tare_static_load(x, th)
        q, w = x.angle_rad, x.velocity_rad_s
        e = ref.angle_rad - q
        kp, ki = self.gains.kp_1_s, self.gains.ki_1_s2
        w_cmd = ref.velocity_rad_s + kp * e + self._integral
        k = self.act.kinematics(q)
        f1 = self.act.s1 ** 2 / k.v1 + self.act.s2 ** 2 / k.v2
        fl = x.pressure_a_pa * self.act.s1 - x.pressure_b_pa * self.act.s2
        f_t = (th[0] * ref.accel_rad_s2 + th[4] * math.cos(q) - th[3]) / k.jx
        c_f = 2.0 * COLUMN_DAMPING * k.jx * math.sqrt(f1 / (th[5] * th[0])) * th[5]
        q_l = k.jx * f1 * w_cmd - c_f * (fl - f_t)
        u = command_for_flow(self.act.constants, q_l, x.pressure_a_pa, x.pressure_b_pa,
                             k.v1, k.v2, self.act.supply_pressure_pa)
        if abs(u) < self._limit_v:  # anti-windup: the integrator holds at the limit
            self._integral = min(max(self._integral + periods * self.dt * ki * e,
                                     -self._integral_max), self._integral_max)
        u = self.spool.command(u)
        self._u_held = u
        return ControlOutput(u, -e, w - ref.velocity_rad_s, fl - f_t,
                             self.law.model_accel(x, th))
