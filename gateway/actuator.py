"""The controller's nominal model of the actuator: kinematics, chambers and valve map.

This is what the gateway knows of the machine, from its configuration; it never sees
the plant emulator's model. Conventions (shared with the DBC contract):

- joint angle ``q`` (rad), positive lifts the boom; rod fully retracted at ``q = 0``;
- chamber A is the piston side (area ``S1``), B the rod side (``S2``);
- ``FL = P1 S1 - P2 S2`` (N) is the cylinder force, positive extends the rod;
- valve command ``u`` (V), positive connects A to supply and B to tank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import ActuatorConfig, ValveConfig

# The actuator's constants, in the flat array the compiled functions take
# (``Actuator.constants``): areas S1, S2 (m^2); valve flow gain kq (m^3/(s V sqrt(Pa)));
# command limit (V); transition pressure squared (Pa^2); tank pressure (Pa); linkage
# a*b, a^2+b^2 (m^2), rod length at q = 0 (m), phi0 (rad); dead volumes A, B (m^3);
# friction smoothing velocity (rad/s).
(_S1, _S2, _KQ, _UMAX, _PCR2, _PT, _AB, _A2B2, _LC0, _PHI0, _VA0, _VB0,
 EPS) = range(13)


@njit(cache=True)
def kinematics(c: np.ndarray, q: float) -> tuple:  # pragma: no cover - compiled
    """``(Jx, dJx/dq, V1, V2)`` at angle ``q`` (rad): see :class:`Kinematics`.

    ``Lc = sqrt(a^2 + b^2 - 2 a b cos(q + phi0))`` is the cylinder's length, so
    ``Jx = a b sin(q + phi0) / Lc``; the chambers' volumes grow and shrink by ``S1 x``
    and ``S2 x`` with the stroke ``x = Lc - Lc(0)``. Gravity, ``G0 cos q``, is not
    geometry: its amplitude ``G0`` is estimated (a payload changes it).
    """
    phi = q + c[_PHI0]
    lc = math.sqrt(c[_A2B2] - 2.0 * c[_AB] * math.cos(phi))
    jx = c[_AB] * math.sin(phi) / lc
    djx = (c[_AB] * math.cos(phi) - jx * jx) / lc
    x = lc - c[_LC0]
    return jx, djx, c[_VA0] + c[_S1] * x, c[_VB0] - c[_S2] * x


@njit(cache=True)
def _fp(dp: float, pcr2: float) -> float:  # pragma: no cover - compiled
    """The regularised signed root ``dp / (dp^2 + pcr^2)^(1/4)`` (sqrt(Pa))."""
    return dp / (dp * dp + pcr2) ** 0.25


@njit(cache=True)
def chamber_roots(c: np.ndarray, positive: bool, p1: float, p2: float,
                  supply_pa: float) -> tuple:  # pragma: no cover - compiled
    """``(r1, r2)`` (sqrt(Pa)): each metering edge's regularised root of its pressure
    drop for that sign of the spool, so that ``Q1 = kq xv r1`` flows into chamber A and
    ``Q2 = kq xv r2`` out of chamber B (paper eq. (5)). Positive: supply to A, B to tank.
    """
    if positive:
        return _fp(supply_pa - p1, c[_PCR2]), _fp(p2 - c[_PT], c[_PCR2])
    return _fp(p1 - c[_PT], c[_PCR2]), _fp(supply_pa - p2, c[_PCR2])


@njit(cache=True)
def flow_map(c: np.ndarray, positive: bool, p1: float, p2: float, v1: float, v2: float,
             supply_pa: float) -> float:  # pragma: no cover - compiled
    """``g`` (m^2 / (s V)) such that the load flow is ``QL = kq u g`` for that sign of ``u``.

    ``QL = S1 Q1 / V1 + S2 Q2 / V2`` with paper eq. (5) and the regularised root
    (:func:`chamber_roots`); ``c`` is :attr:`Actuator.constants`, pressures in Pa,
    volumes in m^3.
    """
    r1, r2 = chamber_roots(c, positive, p1, p2, supply_pa)
    return c[_S1] * r1 / v1 + c[_S2] * r2 / v2


@njit(cache=True)
def load_flow(c: np.ndarray, u: float, p1: float, p2: float, v1: float, v2: float,
              supply_pa: float) -> float:  # pragma: no cover - compiled
    """``QL`` (m^2/s) for command ``u`` (V, saturated) at pressures ``p1``, ``p2`` (Pa)."""
    u = min(max(u, -c[_UMAX]), c[_UMAX])
    return c[_KQ] * u * flow_map(c, u >= 0.0, p1, p2, v1, v2, supply_pa)


@njit(cache=True)
def command_for_flow(c: np.ndarray, q_ld: float, p1: float, p2: float, v1: float,
                     v2: float, supply_pa: float) -> float:  # pragma: no cover - compiled
    """Invert the valve map: the command (V, saturated) that gives load flow ``q_ld``."""
    g = flow_map(c, q_ld >= 0.0, p1, p2, v1, v2, supply_pa)
    if g <= 0.0:
        return 0.0
    u = q_ld / (c[_KQ] * g)
    return min(max(u, -c[_UMAX]), c[_UMAX])


@dataclass(frozen=True)
class Kinematics:
    """Linkage geometry at one angle.

    Attributes
    ----------
    jx : float
        ``dLc/dq`` (m/rad), the joint Jacobian of paper eq. (1).
    djx : float
        ``d Jx / dq`` (m/rad^2).
    v1, v2 : float
        Chamber volumes (m^3).
    """

    jx: float
    djx: float
    v1: float
    v2: float


class Actuator:
    """Nominal actuator model; all methods are pure functions of their arguments and of
    :attr:`supply_pressure_pa`. The math is in the module's compiled functions, which
    the compiled estimator and control law call directly."""

    def __init__(self, cfg: ActuatorConfig) -> None:
        self.cfg = cfg
        self.s1 = cfg.area_a_m2
        self.s2 = cfg.area_b_m2
        self.kq = cfg.valve_flow_gain_m3_s_v_sqrtpa
        self.u_max = cfg.command_limit_v
        ab = cfg.linkage_a_m * cfg.linkage_b_m
        a2b2 = cfg.linkage_a_m**2 + cfg.linkage_b_m**2
        self.constants = np.array([
            self.s1, self.s2, self.kq, self.u_max, cfg.valve_transition_pressure_pa**2,
            cfg.tank_pressure_pa, ab, a2b2, math.sqrt(a2b2 - 2 * ab * math.cos(cfg.linkage_phi0_rad)),
            cfg.linkage_phi0_rad, cfg.dead_volume_a_m3, cfg.dead_volume_b_m3,
            cfg.friction_smoothing_rad_s])
        #: Supply pressure (Pa) of the valve map: the configured one, or the measured one
        #: while the gateway runs degraded on a low supply.
        self.supply_pressure_pa = cfg.supply_pressure_pa
        self._kin_q: float | None = None
        self._kin: Kinematics | None = None

    def speed_limit_rad_s(self, command_v: float, angle_min_rad: float,
                          angle_max_rad: float) -> float:
        """The joint's speed (rad/s) at the command ``command_v`` (V), extending (the
        larger area: the slower way), with half the supply across the metering edge,
        at the linkage's largest ``Jx`` over ``[angle_min_rad, angle_max_rad]``: the
        valve map's model, no load (the default boom: 1.43 rad/s at 10 V)."""
        jx = max(self.kinematics(float(q)).jx
                 for q in np.linspace(angle_min_rad, angle_max_rad, 33))
        flow = self.kq * command_v * math.sqrt(0.5 * self.cfg.supply_pressure_pa)
        return flow / (self.s1 * jx)

    def response_limits(self, theta: np.ndarray, command_v: float, angle_min_rad: float,
                        angle_max_rad: float) -> tuple[float, float]:
        """The joint's largest acceleration (rad/s^2) and jerk (rad/s^3) from rest, the
        lower of up and down at the worst angle of ``[angle_min_rad, angle_max_rad]``,
        under the parameters ``theta = [I, f, Bf, d1n, G0, 1/beta, ...]``.

        Acceleration: the force balance of paper eq. (1) with the full supply on one side
        and the tank on the other: up ``I a = Jx FL - f + d1n - G0 cos q`` with ``FL = Ps
        S1 - Pt S2``, down ``I a = G0 cos q - d1n - f - Jx FL`` with ``FL = Pt S1 - Ps
        S2``; 0 where the cylinder cannot hold the load. Jerk: the force's fastest rise
        at rest, the flow of ``command_v`` (V) with half the supply across each edge into
        both chambers, ``dFL/dt = beta Q (S1/V1 + S2/V2)``, ``j = Jx (dFL/dt) / I``. The
        valve map's model: no valve dynamics, no leakage.
        """
        inertia, f, d1n, g0, inv_beta = theta[0], theta[1], theta[3], theta[4], theta[5]
        ps, pt = self.cfg.supply_pressure_pa, self.cfg.tank_pressure_pa
        flow = self.kq * command_v * math.sqrt(0.5 * ps)
        accel = jerk = math.inf
        for q in np.linspace(angle_min_rad, angle_max_rad, 33):
            kin = self.kinematics(float(q))
            gravity = g0 * math.cos(q) - d1n  # N m, held up by the cylinder
            up = kin.jx * (ps * self.s1 - pt * self.s2) - f - gravity
            down = gravity - f - kin.jx * (pt * self.s1 - ps * self.s2)
            accel = min(accel, up / inertia, down / inertia)
            rate = flow / inv_beta * (self.s1 / kin.v1 + self.s2 / kin.v2)  # N/s
            jerk = min(jerk, kin.jx * rate / inertia)
        return max(accel, 0.0), jerk

    def kinematics(self, q: float) -> Kinematics:
        """:func:`kinematics` at angle ``q`` (rad); the last result is kept."""
        if q != self._kin_q:
            self._kin_q, self._kin = q, Kinematics(*kinematics(self.constants, q))
        return self._kin

    def volume_potential(self, kin: Kinematics) -> float:
        """``Lambda(q) = S1 ln V1 - S2 ln V2`` (m^2) at ``kin = kinematics(q)``.

        Its time derivative is ``dLambda/dt = Jx f1 q'``.

        ``f1 = S1^2/V1 + S2^2/V2`` is paper eq. (11)'s; this lets the estimator take the
        compressibility-free flow ``Jx f1 q'`` as an exact derivative of the angle,
        without a velocity estimate.
        """
        return self.s1 * math.log(kin.v1) - self.s2 * math.log(kin.v2)

    def flow_map(self, positive: bool, p1: float, p2: float, v1: float, v2: float) -> float:
        """:func:`flow_map` at the current supply pressure."""
        return flow_map(self.constants, positive, p1, p2, v1, v2, self.supply_pressure_pa)

    def load_flow(self, u: float, p1: float, p2: float, v1: float, v2: float) -> float:
        """:func:`load_flow` at the current supply pressure."""
        return load_flow(self.constants, u, p1, p2, v1, v2, self.supply_pressure_pa)

    def command_for_flow(self, q_ld: float, p1: float, p2: float, v1: float, v2: float) -> float:
        """:func:`command_for_flow` at the current supply pressure."""
        return command_for_flow(self.constants, q_ld, p1, p2, v1, v2, self.supply_pressure_pa)


class SpoolModel:
    """The controller's model of the valve's spool, and the command that shapes it.

    The spool (order ``n`` of :class:`~gateway.config.ValveConfig`: 1, a lag
    ``1/(tau s + 1)``; 2, ``wn^2/(s^2 + 2 zeta wn s + wn^2)``) takes the command ``u``
    (V) to the spool position ``xv`` (V: the orifice opening in command volts, which is
    what the valve map uses). Sampled with the command held over each period ``T``
    (zero-order hold, exact) it is ``G(z) = N(z)/D(z)``, ``D(z) = z^n + a1 z^(n-1) + ...
    + an``, ``N(z) = b1 z^(n-1) + ... + bn`` (``N(1) = D(1)``: unit static gain). The model
    is kept in the coordinates ``xi`` with ``D(z) xi = u`` and ``xv = N(z) xi``.

    Compensation: the law asks for a spool position ``xv_d`` (the opening that gives the
    flow it wants). The command ``u = K D(z)/Df(z) xv_d`` makes the modelled spool answer
    ``xv = K N(z)/Df(z) xv_d``, where ``Df`` has the sampled poles of the same spool
    ``compensation_hz / bandwidth_hz`` times faster and ``K = Df(1)/N(1)`` keeps the static
    gain 1. Since ``D(z) xi = u``, the command is
    ``u_k = K xv_d,k + sum_i (a_i - af_i) xi_(k+n-i)``: no state beyond the model's own.
    The model advances with the command as actually held (saturated, limited, quantised:
    :meth:`advance`), so the compensation cannot wind up, and :attr:`position_v` is the
    spool position that the estimator's flow regressors use. The price is noise: the
    command's high-frequency gain is ``(compensation_hz / bandwidth_hz)^n``.

    Order 0 (an instant valve) passes the command through and the position is the
    command held.
    """

    def __init__(self, cfg: ValveConfig, period_s: float, command_limit_v: float) -> None:
        self.order = n = int(cfg.order)
        self.u_max = command_limit_v
        self.compensating = bool(n and cfg.compensation_hz)
        self._xi = [0.0] * n  # xi_k .. xi_(k+n-1)
        self._u = 0.0  # order 0: the command held
        if n == 0:
            self._a = self._b = self._af = np.zeros(0)
            self._k = 1.0
            return
        from scipy.signal import cont2discrete  # only where a spool is modelled

        def poles(hz: float) -> np.ndarray:
            wn = 2.0 * math.pi * hz
            den = [1.0 / wn, 1.0] if n == 1 else [1.0, 2.0 * cfg.damping * wn, wn * wn]
            return np.roots(den)

        den = np.real(np.poly(poles(cfg.bandwidth_hz)))
        num, dend, _ = cont2discrete(([den[-1]], den), period_s, method="zoh")
        self._a = np.asarray(dend, dtype=float)[1:]  # a1 .. an
        self._b = np.asarray(num, dtype=float).ravel()[1:]  # b1 .. bn
        if self.compensating:
            af = np.real(np.poly(np.exp(poles(cfg.compensation_hz) * period_s)))[1:]
        else:
            af = self._a
        self._af = af
        self._k = float((1.0 + af.sum()) / self._b.sum())

    @property
    def position_v(self) -> float:
        """The modelled spool position now (V): ``N(z) xi`` at the current sample."""
        if self.order == 0:
            return self._u
        xi = self._xi  # xi_k .. xi_(k+n-1); N(z) xi_k = b1 xi_(k+n-1) + ... + bn xi_k
        return float(sum(b * x for b, x in zip(self._b, reversed(xi))))

    def start_v(self, held_v: float) -> float:
        """The spool position (V) at the start of the period now ending, over which
        ``held_v`` (V) was held: the position now, or (an instant valve) ``held_v``."""
        return held_v if self.order == 0 else self.position_v

    def command(self, spool_wanted_v: float) -> float:
        """The command (V, saturated) that makes the modelled spool answer
        ``spool_wanted_v`` as the compensation's filter would."""
        if not self.compensating:
            return spool_wanted_v
        u = self._k * spool_wanted_v
        for a, af, x in zip(self._a, self._af, reversed(self._xi)):
            u += (a - af) * x
        return min(max(u, -self.u_max), self.u_max)

    def advance(self, held_v: float) -> tuple[float, float]:
        """One period with ``held_v`` (V) held on the valve: the spool position (V) at
        its start and at its end (an instant valve: ``held_v`` at both)."""
        if self.order == 0:
            self._u = held_v
            return held_v, held_v
        start = self.position_v
        xi = self._xi
        new = min(max(held_v, -self.u_max), self.u_max)
        for a, x in zip(self._a, reversed(xi)):
            new -= a * x
        xi.append(new)
        del xi[0]
        return start, self.position_v

    def settle(self, held_v: float) -> None:
        """At rest with ``held_v`` (V) held for long: after a long gap in the samples."""
        if self.order == 0:
            self._u = held_v
            return
        x = held_v / (1.0 + float(self._a.sum()))
        self._xi = [x] * self.order
