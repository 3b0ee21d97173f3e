"""Hydraulic boom joint dynamics, ``dx/dt = f(t, x, u, params)``, and its integrator.

State ``x = [q, q', P1, P2, xv, xv']``:

- ``q`` joint angle (rad), positive lifts the boom; ``q'`` its rate (rad/s);
- ``P1``, ``P2`` chamber pressures (Pa); chamber A (piston side, area S1) extends the rod
  and lifts the boom, chamber B (rod side, area S2) retracts it;
- ``xv``, ``xv'`` spool position in command volts and its rate (V, V/s); with spool
  dynamics off they are not used and the orifice opening is the command ``u`` itself.

Equations (paper eqs. 1-7 with gravity, leakage and end stops)::

    I q''  = Jx(q) (P1 S1 - P2 S2) - G0 cos(q) - Bf q' - f tanh(q'/eps) + d1
    P1'    = beta/V1 (-S1 Jx q' + Q1 - Ct (P1 - P2) + d21)
    P2'    = beta/V2 ( S2 Jx q' - Q2 + Ct (P1 - P2) - d22)
    V1     = Vh1 + S1 x,  V2 = Vh2 - S2 x,  x = Lc(q) - Lc(0)
    Q1     = kq xv fp(Ps - P1) (xv >= 0),  kq xv fp(P1 - Pr) (xv < 0)
    Q2     = kq xv fp(P2 - Pr) (xv >= 0),  kq xv fp(Ps - P2) (xv < 0)
    fp(dp) = dp / (dp^2 + p_cr^2)^(1/4)       (regularised signed square root)
    xv''   = wn^2 (u - xv) - 2 zeta wn xv'     (spool, when enabled)

The rod is fully retracted at ``q = 0``. End stops are inelastic; port relief and
anti-cavitation valves keep the pressures between tank and supply.

The numerical kernels are compiled with numba; they work on a flat parameter array
built by :func:`param_array` so that a 20 s run costs well under a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .params import ConfigError, PlantParams

N_STATE = 6
(_I, _G0, _A, _B, _PHI0, _S1, _S2, _VH1, _VH2, _CT, _PS, _PR, _BETA, _KQ, _UMAX, _PCR,
 _SPOOL, _WN, _ZETA, _BF, _FC, _EPS, _D1, _D21, _D22, _QMIN, _QMAX, _LC0) = range(28)


def param_array(p: PlantParams) -> np.ndarray:
    """Flatten :class:`PlantParams` into the array the compiled kernels read."""
    lk = p.linkage
    qmin, qmax = p.angle_limits_rad
    lc0 = math.sqrt(lk.a_m**2 + lk.b_m**2 - 2 * lk.a_m * lk.b_m * math.cos(lk.phi0_rad))
    return np.array([
        p.inertia_kg_m2, p.gravity_torque_nm, lk.a_m, lk.b_m, lk.phi0_rad,
        p.area_a_m2, p.area_b_m2, p.cylinder.dead_volume_a_m3, p.cylinder.dead_volume_b_m3,
        p.cylinder.leakage_m3_s_pa, p.supply.supply_pressure_pa, p.supply.tank_pressure_pa,
        p.supply.bulk_modulus_pa, p.valve.flow_gain_m3_s_v_sqrtpa, p.valve.command_limit_v,
        p.valve.transition_pressure_pa, 1.0 if p.valve.spool_dynamics else 0.0,
        2 * math.pi * p.valve.spool_natural_frequency_hz, p.valve.spool_damping,
        p.friction.viscous_nm_s_rad, p.friction.coulomb_nm, p.friction.smoothing_rad_s,
        p.disturbance.torque_nm, p.disturbance.flow_a_m3_s, p.disturbance.flow_b_m3_s,
        qmin, qmax, lc0,
    ])


@njit(cache=True)
def _fp(dp: float, pcr: float) -> float:
    return dp / (dp * dp + pcr * pcr) ** 0.25


@njit(cache=True)
def _rhs(x: np.ndarray, u: float, p: np.ndarray, dx: np.ndarray) -> None:
    q, w, p1, p2, xv, vv = x[0], x[1], x[2], x[3], x[4], x[5]
    a, b = p[_A], p[_B]
    lc = math.sqrt(a * a + b * b - 2.0 * a * b * math.cos(q + p[_PHI0]))
    jx = a * b * math.sin(q + p[_PHI0]) / lc
    xr = lc - p[_LC0]
    s1, s2 = p[_S1], p[_S2]
    v1 = p[_VH1] + s1 * xr
    v2 = p[_VH2] - s2 * xr

    torque = (jx * (p1 * s1 - p2 * s2) - p[_G0] * math.cos(q) - p[_BF] * w
              - p[_FC] * math.tanh(w / p[_EPS]) + p[_D1])
    acc = torque / p[_I]
    # Inelastic end stops: no motion into a stop.
    if (q <= p[_QMIN] and w <= 0.0 and acc < 0.0) or (q >= p[_QMAX] and w >= 0.0 and acc > 0.0):
        acc = 0.0
        w = 0.0

    umax = p[_UMAX]
    if p[_SPOOL] > 0.5:
        opening = min(max(xv, -umax), umax)
        wn = p[_WN]
        dx[4] = vv
        dx[5] = wn * wn * (min(max(u, -umax), umax) - xv) - 2.0 * p[_ZETA] * wn * vv
    else:
        opening = min(max(u, -umax), umax)
        dx[4] = 0.0
        dx[5] = 0.0
    kq, ps, pr, pcr = p[_KQ], p[_PS], p[_PR], p[_PCR]
    if opening >= 0.0:
        q1 = kq * opening * _fp(ps - p1, pcr)
        q2 = kq * opening * _fp(p2 - pr, pcr)
    else:
        q1 = kq * opening * _fp(p1 - pr, pcr)
        q2 = kq * opening * _fp(ps - p2, pcr)
    leak = p[_CT] * (p1 - p2)
    beta = p[_BETA]
    dp1 = beta / v1 * (-s1 * jx * w + q1 - leak + p[_D21])
    dp2 = beta / v2 * (s2 * jx * w - q2 + leak - p[_D22])
    # Relief at supply pressure and anti-cavitation from tank.
    if (p1 >= ps and dp1 > 0.0) or (p1 <= pr and dp1 < 0.0):
        dp1 = 0.0
    if (p2 >= ps and dp2 > 0.0) or (p2 <= pr and dp2 < 0.0):
        dp2 = 0.0
    dx[0] = w
    dx[1] = acc
    dx[2] = dp1
    dx[3] = dp2


@njit(cache=True)
def _advance(x: np.ndarray, u: float, p: np.ndarray, duration: float, h_max: float) -> None:
    """RK4 with ``ceil(duration / h_max)`` equal sub-steps, ``u`` held; ``x`` in place."""
    n = max(1, int(math.ceil(duration / h_max - 1e-9)))
    h = duration / n
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    xt = np.empty(N_STATE)
    for _ in range(n):
        _rhs(x, u, p, k1)
        for i in range(N_STATE):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _rhs(xt, u, p, k2)
        for i in range(N_STATE):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _rhs(xt, u, p, k3)
        for i in range(N_STATE):
            xt[i] = x[i] + h * k3[i]
        _rhs(xt, u, p, k4)
        for i in range(N_STATE):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        _clamp(x, p)


@njit(cache=True)
def _clamp(x: np.ndarray, p: np.ndarray) -> None:
    if x[0] < p[_QMIN]:
        x[0] = p[_QMIN]
        x[1] = max(x[1], 0.0)
    elif x[0] > p[_QMAX]:
        x[0] = p[_QMAX]
        x[1] = min(x[1], 0.0)
    for i in (2, 3):
        x[i] = min(max(x[i], p[_PR]), p[_PS])


def dynamics(t: float, x: np.ndarray, u: float, params: np.ndarray) -> np.ndarray:
    """Right-hand side ``dx/dt`` (python-control style), for ``scipy.integrate.solve_ivp``.

    Parameters
    ----------
    t : float
        Time (s); the plant is time-invariant, so it is unused.
    x : ndarray, shape (6,)
        State ``[q (rad), q' (rad/s), P1 (Pa), P2 (Pa), xv (V), xv' (V/s)]``.
    u : float
        Valve command (V), positive extends the rod.
    params : ndarray
        Output of :func:`param_array`.
    """
    dx = np.empty(N_STATE)
    _rhs(np.asarray(x, dtype=float), float(u), params, dx)
    return dx


def equilibrium(p: PlantParams, angle_rad: float | None = None) -> np.ndarray:
    """Static equilibrium at rest at ``angle_rad`` (default: the file's initial angle).

    The load fixes ``F = P1 S1 - P2 S2 = (G(q) - d1) / Jx``. Of all pressure pairs with that
    force, take the one the cylinder settles at while creeping with the valve barely open:
    equal flow per area through both orifices, ``(Ps - P1) = (S1/S2)^2 (P2 - Pr)``.
    The balance is mechanical: with leakage on, the pressures drift slowly from there.

    Raises
    ------
    ConfigError
        When no pressure pair between tank and supply holds the load.
    """
    q = p.initial.angle_rad if angle_rad is None else angle_rad
    arr = param_array(p)
    a, b, phi0 = arr[_A], arr[_B], arr[_PHI0]
    lc = math.sqrt(a * a + b * b - 2 * a * b * math.cos(q + phi0))
    jx = a * b * math.sin(q + phi0) / lc
    force = (p.gravity_torque_nm * math.cos(q) - p.disturbance.torque_nm) / jx
    s1, s2 = p.area_a_m2, p.area_b_m2
    ps, pr = p.supply.supply_pressure_pa, p.supply.tank_pressure_pa
    r2 = (s1 / s2) ** 2
    p2 = (s1 * ps + s1 * r2 * pr - force) / (s1 * r2 + s2)
    p1 = (force + p2 * s2) / s1
    if not (pr <= p1 <= ps and pr <= p2 <= ps):
        raise ConfigError(f"no static equilibrium between tank and supply at q = {q} rad: "
                          f"the load needs {force:.4g} N from the cylinder")
    return np.array([q, 0.0, p1, p2, 0.0, 0.0])


@dataclass
class Plant:
    """The boom joint with its state; ``advance`` integrates one held-input interval.

    ``t_s`` (s) is the sum of the intervals advanced, summed with compensation so that
    after ``k`` periods of ``T`` it is ``k T`` to within an ulp rather than ``k`` rounding
    errors off: schedules compare it with sample times.
    """

    params: PlantParams
    x: np.ndarray
    t_s: float = 0.0

    @classmethod
    def at_rest(cls, params: PlantParams) -> "Plant":
        return cls(params, equilibrium(params))

    def __post_init__(self) -> None:
        self._p = param_array(self.params)
        self.x = np.array(self.x, dtype=float)
        self._t_carry = 0.0  # what the running sum t_s has lost to rounding (s)
        # Compile (or load from numba's cache) now, not inside the first timed period.
        _advance(self.x.copy(), 0.0, self._p, self.params.integrator.substep_s,
                 self.params.integrator.substep_s)

    def advance(self, u_v: float, dt_s: float) -> None:
        """Hold the valve command ``u_v`` (V) for ``dt_s`` (s)."""
        _advance(self.x, float(u_v), self._p, float(dt_s), self.params.integrator.substep_s)
        step = float(dt_s) - self._t_carry  # Kahan summation of the intervals
        t = self.t_s + step
        self._t_carry = (t - self.t_s) - step
        self.t_s = t

    def set_params(self, params: PlantParams) -> None:
        """Change the parameters from now on, keeping the state ``x`` and the time ``t_s``.

        A supply pressure set through :attr:`supply_pressure_pa` (a failing pump) that
        differs from the old parameters' stays in force; otherwise the supply is the new
        parameters'.

        Parameters
        ----------
        params : PlantParams
            The plant from now on, already validated.
        """
        ps = float(self._p[_PS])
        overridden = ps != self.params.supply.supply_pressure_pa
        self.params = params
        self._p = param_array(params)
        if overridden:
            self._p[_PS] = ps

    @property
    def supply_pressure_pa(self) -> float:
        return float(self._p[_PS])

    @supply_pressure_pa.setter
    def supply_pressure_pa(self, value_pa: float) -> None:
        """Change the supply pressure (Pa) from now on, as a failing pump would."""
        self._p[_PS] = float(value_pa)

    @property
    def angle_rad(self) -> float:
        return float(self.x[0])

    @property
    def velocity_rad_s(self) -> float:
        return float(self.x[1])

    @property
    def pressure_a_pa(self) -> float:
        return float(self.x[2])

    @property
    def pressure_b_pa(self) -> float:
        return float(self.x[3])
