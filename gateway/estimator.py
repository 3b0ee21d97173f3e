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

from .actuator import Actuator
from .config import EstimatorConfig

# Indices of the filtered signal vector.
_Q, _FL, _SGN, _LAM, _F2, _F3, _TAU1, _QL = range(8)


class Estimator:
    """Indirect parameter estimator; ``update`` once per control period."""

    def __init__(self, cfg: EstimatorConfig, actuator: Actuator, period_s: float) -> None:
        self.cfg = cfg
        self.act = actuator
        self.period_s = period_s
        k = cfg.filter_time_constant_s
        self.k = k
        a = math.exp(-period_s / k)
        c = k * (1.0 - a) / period_s
        self._a, self._b0, self._b1 = a, c - a, 1.0 - c
        self._decay = math.exp(-cfg.forgetting_1_s * period_s)
        self._gain = (1.0 - self._decay) / cfg.forgetting_1_s
        self.gamma1 = np.array(cfg.gamma1) * period_s
        self.gamma2 = np.array(cfg.gamma2) * period_s
        self.theta_min = np.array(cfg.theta_min)
        self.theta_max = np.array(cfg.theta_max)
        self.theta = np.array(cfg.theta_initial, dtype=float)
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
        a, b0, b1 = self._a, self._b0, self._b1
        y1_old = self._y1
        y1 = a * y1_old + b0 * x0 + b1 * x1
        y2 = a * self._y2 + b0 * y1_old + b1 * y1
        self._y1, self._y2, self._x, self._prev = y1, y2, x1, (q, p1, p2)

        k = self.k
        phi1 = self.phi1
        phi1[0] = (x1[_Q] - 2.0 * y1[_Q] + y2[_Q]) / (k * k)
        phi1[1] = y2[_SGN]
        phi1[2] = (y1[_Q] - y2[_Q]) / k
        phi1[3] = -1.0
        tau1 = y2[_TAU1]
        phi2 = self.phi2
        phi2[0] = (y1[_FL] - y2[_FL]) / k
        phi2[1] = -y2[_F2]
        phi2[2] = -y2[_F3]
        tau2 = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k
        self.tau1, self.tau2 = tau1, tau2

        d, g = self._decay, self._gain
        self.p1 = d * self.p1 + g * np.outer(phi1, phi1)
        self.q1 = d * self.q1 + g * phi1 * tau1
        self.p2 = d * self.p2 + g * np.outer(phi2, phi2)
        self.q2 = d * self.q2 + g * phi2 * tau2
        th = self.theta
        th[:4] -= self.gamma1 * (self.p1 @ th[:4] - self.q1)
        th[4:] -= self.gamma2 * (self.p2 @ th[4:] - self.q2)
        np.clip(th, self.theta_min, self.theta_max, out=th)
        return th

    def residuals(self, theta: np.ndarray) -> tuple[float, float]:
        """``tau_if - phi_if^T theta`` of the last update: zero for the true ``theta``."""
        return (self.tau1 - float(self.phi1 @ theta[:4]),
                self.tau2 - float(self.phi2 @ theta[4:]))

    def excitation(self) -> tuple[float, float]:
        """``lambda_min`` of ``P1`` and ``P2``: how well the data excite each regression."""
        return (float(np.linalg.eigvalsh(self.p1)[0]), float(np.linalg.eigvalsh(self.p2)[0]))
