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

from .actuator import Actuator
from .config import EstimatorConfig

# Indices of the filtered signal vector.
_Q, _FL, _SGN, _LAM, _F2, _F3, _TAU1, _QL = range(8)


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


class Estimator:
    """Indirect parameter estimator; ``update`` once per control period."""

    def __init__(self, cfg: EstimatorConfig, actuator: Actuator, period_s: float,
                 compiled: bool = True) -> None:
        self.cfg = cfg
        self.act = actuator
        self.period_s = period_s
        k = cfg.filter_time_constant_s
        self.k = k
        a = math.exp(-period_s / k)
        c = k * (1.0 - a) / period_s
        self._decay = math.exp(-cfg.forgetting_1_s * period_s)
        self._gain = (1.0 - self._decay) / cfg.forgetting_1_s
        self.gamma1 = np.array(cfg.gamma1) * period_s
        self.gamma2 = np.array(cfg.gamma2) * period_s
        self.theta_min = np.array(cfg.theta_min)
        self.theta_max = np.array(cfg.theta_max)
        self.theta = np.array(cfg.theta_initial, dtype=float)
        self._coef = np.array([a, c - a, 1.0 - c, k, self._decay, self._gain])
        self._tau = np.zeros(2)
        self._step = regression_step if compiled else regression_step_numpy
        self.p1 = np.zeros((4, 4))
        self.q1 = np.zeros(4)
        self.p2 = np.zeros((3, 3))
        self.q2 = np.zeros(3)
        self._y1 = self._y2 = self._x = None  # filter states and last input
        self._prev: tuple[float, float, float] | None = None  # q, p1, p2 of last sample
        self._kin = None  # kinematics of the last sample
        self.phi1 = np.zeros(4)
        self.phi2 = np.zeros(3)
        self.tau1 = 0.0
        self.tau2 = 0.0
        if compiled:  # compile (or load from numba's cache) now, not in the first period
            z = np.zeros(8)
            regression_step(z, z, self._coef, z.copy(), z.copy(), self.p1.copy(),
                            self.q1.copy(), self.p2.copy(), self.q2.copy(), self.theta.copy(),
                            self.gamma1, self.gamma2, self.theta_min, self.theta_max,
                            self.phi1.copy(), self.phi2.copy(), self._tau.copy())

    def _signals(self, q: float, w: float, p1: float, p2: float, u: float) -> np.ndarray:
        act = self.act
        kin = act.kinematics(q)
        self._kin = kin
        fl = p1 * act.s1 - p2 * act.s2
        return np.array([
            q, fl, math.tanh(w / act.cfg.friction_smoothing_rad_s), act.volume_potential(kin),
            act.s1 / kin.v1, act.s2 / kin.v2, kin.jx * fl - kin.gravity_nm,
            act.load_flow(u, p1, p2, kin.v1, kin.v2),
        ])

    def update(self, q: float, w: float, p1: float, p2: float, u_held: float) -> np.ndarray:
        """Advance one period and return ``theta_hat``.

        Parameters
        ----------
        q, w : float
            Angle (rad) and velocity estimate (rad/s) at the end of the period.
        p1, p2 : float
            Chamber pressures (Pa) at the end of the period.
        u_held : float
            Valve command (V) that was held over the period now ending.
        """
        kin_prev = self._kin
        x1 = self._signals(q, w, p1, p2, u_held)
        if self._y1 is None:
            # Pitfall 1: start each filter at its signal's value, not at zero.
            self._y1, self._y2 = x1.copy(), x1.copy()
            self._x, self._prev = x1, (q, p1, p2)
            return self.theta
        x0 = self._x.copy()
        _, p1p, p2p = self._prev
        x0[_QL] = self.act.load_flow(u_held, p1p, p2p, kin_prev.v1, kin_prev.v2)
        self._x, self._prev = x1, (q, p1, p2)
        self._step(x0, x1, self._coef, self._y1, self._y2, self.p1, self.q1, self.p2, self.q2,
                   self.theta, self.gamma1, self.gamma2, self.theta_min, self.theta_max,
                   self.phi1, self.phi2, self._tau)
        self.tau1, self.tau2 = float(self._tau[0]), float(self._tau[1])
        return self.theta

    def restart_filters(self) -> None:
        """After a gap in the data: start the filters again at the next sample's values
        (as at start-up), keeping ``theta`` and what ``P`` and ``Q`` have learnt."""
        self._y1 = self._y2 = self._x = None

    def residuals(self, theta: np.ndarray) -> tuple[float, float]:
        """``tau_if - phi_if^T theta`` of the last update: zero for the true ``theta``."""
        return (self.tau1 - float(self.phi1 @ theta[:4]),
                self.tau2 - float(self.phi2 @ theta[4:]))

    def excitation(self) -> tuple[float, float]:
        """``lambda_min`` of ``P1`` and ``P2``: how well the data excite each regression."""
        return (float(np.linalg.eigvalsh(self.p1)[0]), float(np.linalg.eigvalsh(self.p2)[0]))
