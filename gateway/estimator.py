"""Online parameter estimator of paper section III-B, in discrete time.

Derivation
----------
Paper eqs. (10) and (11), with gravity ``G(q) = G0 cos q`` known and the sign of ``d1``
as in eq. (1), give two linear regressions in ``theta = [I, f, Bf, d1n, 1/beta, d21n,
d22n]``::

    tau1 = Jx FL - G(q)          = I q'' + f s(q') + Bf q' - d1n        = phi1^T theta
    tau2 = QL - Jx f1 q'         = (1/beta) FL' - f2 d21n - f3 d22n     = phi2^T theta

with ``FL = P1 S1 - P2 S2``, ``QL = S1 Q1/V1 + S2 Q2/V2``, ``f1 = S1^2/V1 + S2^2/V2``,
``f2 = S1/V1``, ``f3 = S2/V2``. Both sides are passed through the same stable filter
``H(s) = 1/(k s + 1)^2``; since ``H`` is linear and ``theta`` constant,
``tau_f = phi_f^T theta`` holds exactly, and every derivative becomes a filter output:
``H[q''] = (q - 2 q_f1 + q_f2)/k^2``, ``H[q'] = (q_f1 - q_f2)/k``,
``H[FL'] = (FL_f1 - FL_f2)/k``, where ``x_f1 = x/(ks+1)``, ``x_f2 = x/(ks+1)^2``.
The term ``Jx f1 q'`` is the exact time derivative of ``Lambda(q) = S1 ln V1 - S2 ln V2``,
so ``H[Jx f1 q'] = (Lambda_f1 - Lambda_f2)/k``. Hence only the smooth-sign regressor
``s(q')`` needs a velocity; every other channel comes from the angle, the pressures and
the valve command. (The paper filters once and writes ``tau`` through an auxiliary
``Omega``; since ``(Omega - Omega_f)/k + l Omega_f = H[tau]``, its eq. (33) is
``Q' = -l Q + phi_f tau_f``, which is what is implemented. The second filter order
makes the angle's second derivative available and rolls off sensor noise, which would
otherwise bias ``1/beta`` through the regressor (errors in variables).)

The auxiliary matrices and the adaptation law are eqs. (33)-(35)::

    P_i' = -l P_i + phi_if phi_if^T,  Q_i' = -l Q_i + phi_if tau_if,  W_i = P_i theta_hat - Q_i
    theta_hat' = Proj(-Gamma1 W1 - Gamma2 W2)

Since ``phi1`` only touches entries 0-3 and ``phi2`` entries 4-6, ``P1`` and ``P2`` are
kept as their 4x4 and 3x3 non-zero blocks.

Discretisation (period ``T``): the first filter stage is exact for inputs linear
between samples (first-order hold); the second treats the first stage's output the same
way, which is off by about ``(T/k)^2 / 12`` relatively. The hold matters because
``tau2`` is the small difference of two large flows (they agree to about 1e-3 during a
move on the default plant). The valve command is held, so ``QL``
jumps at each sample; its start and end values over the interval are both used. ``P``
and ``Q`` decay exactly by ``exp(-l T)``; ``theta_hat`` takes an Euler step and is
clipped to its bounds, the discrete form of the projection (21).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .actuator import EPS, Actuator, kinematics, load_flow
from .config import EstimatorConfig

# Indices of the filtered signal vector.
_Q, _FL, _SGN, _LAM, _F2, _F3, _TAU1, _QL = range(8)

# The estimator's whole state is one float64 vector, so that the compiled update takes
# few arguments (numba's call overhead grows with each one); the attributes ``p1``,
# ``theta`` ... are views of it. Slices: filter stages y1, y2 and the last input x (8
# each), P1 (4x4), Q1, P2 (3x3), Q2, theta_hat (7), phi1, phi2, tau, and the last
# sample's p1, p2 (Pa), V1, V2 (m^3), from which the held command's flow starts.
_LAYOUT = {"y1": 8, "y2": 8, "x": 8, "p1": 16, "q1": 4, "p2": 9, "q2": 3, "theta": 7,
           "phi1": 4, "phi2": 3, "tau": 2, "prev": 4}
_SLICES: dict[str, slice] = {}
_at = 0
for _name, _n in _LAYOUT.items():
    _SLICES[_name] = slice(_at, _at + _n)
    _at += _n
_STATE_SIZE = _at
_Y1, _Y2, _X, _P1, _Q1, _P2, _Q2, _TH, _PHI1, _PHI2, _TAUS, _PREV = (
    (sl.start, sl.stop) for sl in _SLICES.values())


def regression_step_numpy(x0, x1, c, y1, y2, p1, q1, p2, q2, theta, g1, g2, tmin, tmax,
                          phi1, phi2, tau) -> None:
    """One period of the filters, auxiliary matrices and adaptation law, in place.

    The plain numpy statement of the algorithm; :func:`regression_step` is the same
    compiled, and a test holds the two equal. ``c = [a, b0, b1, k, exp(-l T), gain]``;
    ``g1``, ``g2`` are ``Gamma1 T``, ``Gamma2 T``.
    """
    a, b0, b1, k, decay, gain = c
    y1_old = y1.copy()
    y1[:] = a * y1_old + b0 * x0 + b1 * x1
    y2[:] = a * y2 + b0 * y1_old + b1 * y1
    phi1[0] = (x1[_Q] - 2.0 * y1[_Q] + y2[_Q]) / (k * k)  # H[q'']
    phi1[1] = y2[_SGN]                                      # H[s(q')]
    phi1[2] = (y1[_Q] - y2[_Q]) / k                         # H[q']
    phi1[3] = -1.0                                          # H[-1]
    tau[0] = y2[_TAU1]
    phi2[0] = (y1[_FL] - y2[_FL]) / k                       # H[FL']
    phi2[1] = -y2[_F2]
    phi2[2] = -y2[_F3]
    tau[1] = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k            # H[QL - Jx f1 q']
    p1[:] = decay * p1 + gain * np.outer(phi1, phi1)
    q1[:] = decay * q1 + gain * phi1 * tau[0]
    p2[:] = decay * p2 + gain * np.outer(phi2, phi2)
    q2[:] = decay * q2 + gain * phi2 * tau[1]
    theta[:4] -= g1 * (p1 @ theta[:4] - q1)
    theta[4:] -= g2 * (p2 @ theta[4:] - q2)
    np.clip(theta, tmin, tmax, out=theta)


@njit(cache=True)
def regression_step(x0, x1, c, y1, y2, p1, q1, p2, q2, theta, g1, g2, tmin, tmax,
                    phi1, phi2, tau) -> None:  # pragma: no cover - compiled
    """:func:`regression_step_numpy`, compiled (about 2 us instead of 30 us)."""
    a, b0, b1, k, decay, gain = c[0], c[1], c[2], c[3], c[4], c[5]
    for i in range(x1.shape[0]):
        y1_new = a * y1[i] + b0 * x0[i] + b1 * x1[i]
        y2[i] = a * y2[i] + b0 * y1[i] + b1 * y1_new
        y1[i] = y1_new
    phi1[0] = (x1[_Q] - 2.0 * y1[_Q] + y2[_Q]) / (k * k)
    phi1[1] = y2[_SGN]
    phi1[2] = (y1[_Q] - y2[_Q]) / k
    phi1[3] = -1.0
    tau[0] = y2[_TAU1]
    phi2[0] = (y1[_FL] - y2[_FL]) / k
    phi2[1] = -y2[_F2]
    phi2[2] = -y2[_F3]
    tau[1] = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k
    _block_update(p1, q1, phi1, tau[0], decay, gain, theta, 0, g1)
    _block_update(p2, q2, phi2, tau[1], decay, gain, theta, 4, g2)
    for i in range(theta.shape[0]):
        theta[i] = min(max(theta[i], tmin[i]), tmax[i])


@njit(cache=True)
def _block_update(p, q, phi, tau, decay, gain, theta, offset, g):  # pragma: no cover
    n = phi.shape[0]
    for i in range(n):
        for j in range(n):
            p[i, j] = decay * p[i, j] + gain * phi[i] * phi[j]
        q[i] = decay * q[i] + gain * phi[i] * tau
    w = np.empty(n)
    for i in range(n):
        acc = -q[i]
        for j in range(n):
            acc += p[i, j] * theta[offset + j]
        w[i] = acc
    for i in range(n):
        theta[offset + i] -= g[i] * w[i]


@njit(cache=True)
def update_step(st, c, act, q, w, p1, p2, u_held, supply_pa, first) -> None:  # pragma: no cover
    """:meth:`Estimator.update` compiled: the signals, then :func:`regression_step`.

    ``st`` is the state vector (see ``_LAYOUT``), ``c`` the filter constants then
    ``Gamma1 T``, ``Gamma2 T``, ``theta_min``, ``theta_max``; ``act`` the actuator's
    :attr:`~gateway.actuator.Actuator.constants`; the rest as :meth:`Estimator.update`
    takes them, with the valve map's supply pressure (Pa).
    """
    jx, _, v1, v2, gravity_nm, _ = kinematics(act, q)
    s1, s2 = act[0], act[1]  # areas S1, S2 (m^2)
    fl = p1 * s1 - p2 * s2
    x1 = np.empty(8)
    x1[_Q] = q
    x1[_FL] = fl
    x1[_SGN] = math.tanh(w / act[EPS])
    x1[_LAM] = s1 * math.log(v1) - s2 * math.log(v2)
    x1[_F2] = s1 / v1
    x1[_F3] = s2 / v2
    x1[_TAU1] = jx * fl - gravity_nm
    x1[_QL] = load_flow(act, u_held, p1, p2, v1, v2, supply_pa)
    x = st[_X[0]:_X[1]]
    prev = st[_PREV[0]:_PREV[1]]
    if first:  # Pitfall 1: start each filter at its signal's value, not at zero.
        st[_Y1[0]:_Y1[1]] = x1
        st[_Y2[0]:_Y2[1]] = x1
    else:
        x0 = x.copy()
        x0[_QL] = load_flow(act, u_held, prev[0], prev[1], prev[2], prev[3], supply_pa)
        regression_step(x0, x1, c[0:6], st[_Y1[0]:_Y1[1]], st[_Y2[0]:_Y2[1]],
                        st[_P1[0]:_P1[1]].reshape((4, 4)), st[_Q1[0]:_Q1[1]],
                        st[_P2[0]:_P2[1]].reshape((3, 3)), st[_Q2[0]:_Q2[1]],
                        st[_TH[0]:_TH[1]], c[6:10], c[10:13], c[13:20], c[20:27],
                        st[_PHI1[0]:_PHI1[1]], st[_PHI2[0]:_PHI2[1]], st[_TAUS[0]:_TAUS[1]])
    x[:] = x1
    prev[0], prev[1], prev[2], prev[3] = p1, p2, v1, v2


class Estimator:
    """Indirect parameter estimator; ``update`` once per control period."""

    def __init__(self, cfg: EstimatorConfig, actuator: Actuator, period_s: float,
                 compiled: bool = True) -> None:
        self.cfg = cfg
        self.act = actuator
        self.period_s = period_s
        self.compiled = compiled
        k = cfg.filter_time_constant_s
        self.k = k
        a = math.exp(-period_s / k)
        c = k * (1.0 - a) / period_s
        decay = math.exp(-cfg.forgetting_1_s * period_s)
        gain = (1.0 - decay) / cfg.forgetting_1_s
        self._c = np.concatenate([[a, c - a, 1.0 - c, k, decay, gain],
                                  np.array(cfg.gamma1) * period_s,
                                  np.array(cfg.gamma2) * period_s,
                                  cfg.theta_min, cfg.theta_max]).astype(float)
        self._coef, self.gamma1, self.gamma2, self.theta_min, self.theta_max = (
            self._c[0:6], self._c[6:10], self._c[10:13], self._c[13:20], self._c[20:27])
        self._st = np.zeros(_STATE_SIZE)
        view = {name: self._st[sl] for name, sl in _SLICES.items()}
        self._y1, self._y2, self._x, self._prev = view["y1"], view["y2"], view["x"], view["prev"]
        self.p1, self.q1 = view["p1"].reshape(4, 4), view["q1"]
        self.p2, self.q2 = view["p2"].reshape(3, 3), view["q2"]
        self.theta = view["theta"]
        self.theta[:] = cfg.theta_initial
        self.phi1, self.phi2, self._tau = view["phi1"], view["phi2"], view["tau"]
        self._first = True  # the next sample starts the filters
        if compiled:  # compile (or load from numba's cache) now, not in the first period
            scratch = self._st.copy()
            for first in (True, False):
                update_step(scratch, self._c, actuator.constants, 0.0, 0.0, 1.0, 1.0, 0.0,
                            2.0, first)

    @property
    def tau1(self) -> float:
        """``tau1_f`` of the last update (N m)."""
        return float(self._tau[0])

    @property
    def tau2(self) -> float:
        """``tau2_f`` of the last update (m^2/s)."""
        return float(self._tau[1])

    def _signals(self, q: float, w: float, p1: float, p2: float, u: float, kin) -> np.ndarray:
        act = self.act
        fl = p1 * act.s1 - p2 * act.s2
        return np.array([
            q, fl, math.tanh(w / act.cfg.friction_smoothing_rad_s), act.volume_potential(kin),
            act.s1 / kin.v1, act.s2 / kin.v2, kin.jx * fl - kin.gravity_nm,
            act.load_flow(u, p1, p2, kin.v1, kin.v2),
        ])

    def update(self, q: float, w: float, p1: float, p2: float, u_held: float) -> np.ndarray:
        """Advance one period and return ``theta_hat`` (a view: it changes in place).

        Parameters
        ----------
        q, w : float
            Angle (rad) and velocity estimate (rad/s) at the end of the period.
        p1, p2 : float
            Chamber pressures (Pa) at the end of the period.
        u_held : float
            Valve command (V) that was held over the period now ending.
        """
        act = self.act
        first, self._first = self._first, False
        if self.compiled:
            update_step(self._st, self._c, act.constants, q, w, p1, p2, u_held,
                        act.supply_pressure_pa, first)
            return self.theta
        kin = act.kinematics(q)
        # The plain statement: the same steps in Python and numpy.
        x1 = self._signals(q, w, p1, p2, u_held, kin)
        if first:  # Pitfall 1: start each filter at its signal's value, not at zero.
            self._y1[:] = x1
            self._y2[:] = x1
        else:
            x0 = self._x.copy()
            x0[_QL] = act.load_flow(u_held, *self._prev)
            regression_step_numpy(x0, x1, self._coef, self._y1, self._y2, self.p1, self.q1,
                                  self.p2, self.q2, self.theta, self.gamma1, self.gamma2,
                                  self.theta_min, self.theta_max, self.phi1, self.phi2,
                                  self._tau)
        self._x[:] = x1
        self._prev[:] = (p1, p2, kin.v1, kin.v2)
        return self.theta

    def restart_filters(self) -> None:
        """After a gap in the data: start the filters again at the next sample's values
        (as at start-up), keeping ``theta`` and what ``P`` and ``Q`` have learnt."""
        self._first = True

    def residuals(self, theta: np.ndarray) -> tuple[float, float]:
        """``tau_if - phi_if^T theta`` of the last update: zero for the true ``theta``."""
        return (self.tau1 - float(self.phi1 @ theta[:4]),
                self.tau2 - float(self.phi2 @ theta[4:]))

    def excitation(self) -> tuple[float, float]:
        """``lambda_min`` of ``P1`` and ``P2``: how well the data excite each regression."""
        return (float(np.linalg.eigvalsh(self.p1)[0]), float(np.linalg.eigvalsh(self.p2)[0]))
