"""Online parameter estimator of paper section III-B, in discrete time.

Derivation
----------
Paper eqs. (10) and (11), with the sign of ``d1`` as in eq. (1) and the gravity torque
``G(q) = G0 cos q`` estimated too (the paper takes it as known; a payload changes it),
give two linear regressions in ``theta = [I, f, Bf, d1n, G0, 1/beta, d21n, d22n]``::

    tau1 = Jx FL                 = I q'' + f s(q') + Bf q' - d1n + G0 cos q = phi1^T theta
    tau2 = QL - Jx f1 q'         = (1/beta) FL' - f2 d21n - f3 d22n         = phi2^T theta

with ``FL = P1 S1 - P2 S2``, ``QL = S1 Q1/V1 + S2 Q2/V2``, ``f1 = S1^2/V1 + S2^2/V2``,
``f2 = S1/V1``, ``f3 = S2/V2``. Both sides are passed through the same stable filter
``H(s) = 1/(k s + 1)^2``; since ``H`` is linear and ``theta`` constant,
``tau_f = phi_f^T theta`` holds exactly, and every derivative becomes a filter output:
``H[q''] = (q - 2 q_f1 + q_f2)/k^2``, ``H[q'] = (q_f1 - q_f2)/k``,
``H[FL'] = (FL_f1 - FL_f2)/k``, where ``x_f1 = x/(ks+1)``, ``x_f2 = x/(ks+1)^2``.
The term ``Jx f1 q'`` is the exact time derivative of ``Lambda(q) = S1 ln V1 - S2 ln V2``,
so ``H[Jx f1 q'] = (Lambda_f1 - Lambda_f2)/k``. Hence only the smooth-sign regressor
``s(q')`` needs a velocity; every other channel comes from the angle, the pressures and
the modelled spool position. (The paper filters once and writes ``tau`` through an auxiliary
``Omega``; since ``(Omega - Omega_f)/k + l Omega_f = H[tau]``, its eq. (33) is
``Q' = -l Q + phi_f tau_f``, which is what is implemented. The second filter order
makes the angle's second derivative available and rolls off sensor noise, which would
otherwise bias ``1/beta`` through the regressor (errors in variables).)

The auxiliary matrices and the adaptation law are eqs. (33)-(35)::

    P_i' = -l P_i + phi_if phi_if^T,  Q_i' = -l Q_i + phi_if tau_if,  W_i = P_i theta_hat - Q_i
    theta_hat' = Proj(-Gamma1 W1 - Gamma2 W2)

Since ``phi1`` only touches entries 0-4 and ``phi2`` entries 5-7, ``P1`` and ``P2`` are
kept as their 5x5 and 3x3 non-zero blocks.

Discretisation (period ``T``): the first filter stage is exact for inputs linear
between samples (first-order hold); the second treats the first stage's output the same
way, which is off by about ``(T/k)^2 / 12`` relatively. The hold matters because
``tau2`` is the small difference of two large flows (they agree to about 1e-3 during a
move on the default plant). ``QL`` is taken with the spool position at the start and at
the end of the interval (the controller's :class:`~gateway.actuator.SpoolModel`; an
instant valve holds the command, so ``QL`` jumps at each sample); both values are used.
``P2`` and ``Q2`` decay exactly by ``exp(-l T)``. ``theta_hat`` takes an implicit
(backward Euler) step, ``(I + T Gamma P) theta_k+1 = theta_k + T Gamma Q``, stable at any
period (the explicit step ``theta -= T Gamma (P theta - Q)`` diverges once
``T Gamma lambda_max(P)`` passes 2), and is clipped to its bounds, the discrete form of
the projection (21).

Forgetting per parameter, and the payload as one parameter
------------------------------------------------------------
The force block forgets each parameter at its own rate (``[estimator]
force_forgetting_1_s``), in the coordinates ``theta' = M theta1`` where a payload is one
parameter: ``theta'_0 = I - (a/g) G0`` with ``a = [estimator] payload_arm_m``, the
distance (m) from the joint to where a payload hangs, and ``g`` the standard gravity. A
point mass ``m`` at ``a`` adds ``m a^2`` to ``I`` and ``m g a`` to ``G0``, so it moves
``G0`` alone and leaves ``theta'_0`` (the boom's own ``I_b - (a/g) G0_b``) where it
was. Hence ``f``, ``Bf`` and ``theta'_0`` can be remembered long (the seals' friction
and the boom do not change) while ``d1n`` and ``G0`` (a load, a payload) are forgotten
fast, and the inertia follows the gravity estimate. (With one rate for all, a payload set
down at the top, where ``G0 cos q`` is zero, is seen only on the way down, and the
fresh data were explained by ``I`` and ``Bf`` against the older data's ``G0``: ``I``
fell to a fifth of its truth and the pressure loop chattered at +-10 V. Vahidi,
Stefanopoulou and Peng, Vehicle System Dynamics 43(1), 2005, meet the same in a
vehicle's mass and the road's grade, which vary at different rates.) The quadratic
cost that ``P1``, ``Q1`` hold, ``theta^T P theta - 2 Q^T theta``, is forgotten about the
current estimate, ``D`` (``sqrt exp(-l_i T)``) acting in ``theta'``::

    B = M^-1 D M,   P1 <- B^T P1 B + phi phi^T T,
    Q1 <- B^T P1 B theta_hat + (B^2)^T W + phi tau T

with ``W = Q1 - P1 theta_hat`` (the data the estimate has not yet followed, forgotten
as ``D^2``). With all rates equal, ``B = exp(-l T / 2)``, and this is the plain
exponential forgetting of eq. (33). A detected change (see :func:`_detect_change`)
forgets by ``B_change = M^-1 D K M``, ``K`` dropping ``d1n`` and ``G0``: the payload and
the load are learnt again from the new data, the rest is kept. Until the change
detector's long window has filled (``2/l``: 2 s), the force block forgets as the flow
block does, at ``l``: the first estimates rest on the first, poorest data, which a long
memory would keep (20 % of the sensor frames lost, from the start: 4.5e-5 rad against
2.5e-5 with per-parameter forgetting from the first sample).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .actuator import EPS, Actuator, kinematics, load_flow
from .config import FILTER_PERIODS, N_MECH, N_THETA, EstimatorConfig

# Indices of the filtered signal vector.
_Q, _FL, _SGN, _LAM, _F2, _F3, _TAU1, _QL, _COS = range(9)
_NS = 9
_NF = N_THETA - N_MECH
#: The change detector compares the residual with ``tau1`` over this many forgetting
#: time constants ``1/l``: the scale of the data the estimator remembers.
CHANGE_REFERENCE_WINDOWS = 2.0
#: After a change the force regression's data are dropped for this many filter time
#: constants ``k``: the filtered signals still mix the old parameters with the new.
CHANGE_BLANK_FILTER_CONSTANTS = 5.0
#: What a change leaves of the force block's information: that of ``theta'_0 = I - (a/g)
#: G0, f, Bf`` (the boom and friction do not step, and ``I`` is seen only in
#: accelerations, which a load step need not bring); that of ``d1n`` and ``G0``, which a
#: load or a payload changes, is dropped (see "Forgetting per parameter" above).
_KEEP_ON_CHANGE = 3
#: Standard gravity (m/s^2): a payload's ``G0`` per kg and metre of arm.
STANDARD_GRAVITY_M_S2 = 9.80665


def forgetting_matrices(rates_1_s, payload_arm_m: float, period_s: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The force block's forgetting over one period (see "Forgetting per parameter").

    Parameters
    ----------
    rates_1_s : sequence of 5 float
        Forgetting rate ``l_i`` (1/s) of ``[I - (a/g) G0, f, Bf, d1n, G0]``.
    payload_arm_m : float
        ``a``: the distance (m) from the joint to where a payload hangs; 0 takes ``I``
        and ``G0`` apart.
    period_s : float
        The estimator's period ``T`` (s).

    Returns
    -------
    b, b_change, c : ndarray
        ``B``, ``B_change`` and ``(B^2)^T`` (5 x 5), acting on ``theta1 = [I, f, Bf,
        d1n, G0]``.
    """
    m = np.eye(N_MECH)
    m[0, 4] = -payload_arm_m / STANDARD_GRAVITY_M_S2
    m_inv = np.linalg.inv(m)
    d = np.sqrt(np.exp(-np.asarray(rates_1_s, dtype=float) * period_s))
    keep = (np.arange(N_MECH) < _KEEP_ON_CHANGE).astype(float)
    b = m_inv @ np.diag(d) @ m
    return b, m_inv @ np.diag(d * keep) @ m, (b @ b).T

# The estimator's whole state is one float64 vector, so that the compiled update takes
# few arguments (numba's call overhead grows with each one); the attributes ``p1``,
# ``theta`` ... are views of it. Slices: filter stages y1, y2 and the last input x (9
# each), P1 (5x5), Q1, P2 (3x3), Q2, theta_hat (8), phi1, phi2, tau, the last
# sample's p1, p2 (Pa), V1, V2 (m^3), from which the period's flow starts, and the change
# detector's state (see :func:`_detect_change`).
_LAYOUT = {"y1": _NS, "y2": _NS, "x": _NS, "p1": N_MECH * N_MECH, "q1": N_MECH,
           "p2": _NF * _NF, "q2": _NF, "theta": N_THETA, "phi1": N_MECH, "phi2": _NF,
           "tau": 2, "prev": 4, "det": 5}
_SLICES: dict[str, slice] = {}
_at = 0
for _name, _n in _LAYOUT.items():
    _SLICES[_name] = slice(_at, _at + _n)
    _at += _n
_STATE_SIZE = _at
_Y1, _Y2, _X, _P1, _Q1, _P2, _Q2, _TH, _PHI1, _PHI2, _TAUS, _PREV, _DET = (
    (sl.start, sl.stop) for sl in _SLICES.values())


@njit(cache=True)
def _detect_change(det, cd, e1, tau1) -> bool:  # pragma: no cover - compiled
    """Whether the motion's parameters have just changed (a payload, a load step).

    ``e1 = tau1_f - phi1_f^T theta_hat`` before the update is the a-priori residual of the
    force regression: noise and the estimate's remaining error while the parameters
    hold, the size of the change when they jump. ``det = [mean e1^2 over the last
    cd[0] s, mean tau1^2 over the last cd[1] s, armed, periods left blank, periods left
    before the long window has filled]`` (exponential windows, ``cd[2]``, ``cd[3]``
    their per-period weights; until it has filled the detector neither fires nor arms:
    the first learning is no change); a change is a short-window
    RMS of ``e1`` above ``cd[4]`` times the long-window RMS of ``tau1`` itself. It then
    blanks ``cd[5]`` periods: the filters still hold data from before the change. After
    one the detector re-arms once the ratio has fallen below half the threshold.
    ``cd[4] = 0`` switches it off. Returns whether the force block is to take no data now
    (at the change and through the blank: see :func:`regression_step_numpy`).
    """
    det[0] += cd[2] * (e1 * e1 - det[0])
    det[1] += cd[3] * (tau1 * tau1 - det[1])
    if cd[4] <= 0.0:
        return False
    if det[4] > 0.0:
        det[4] -= 1.0
        return False
    if det[3] > 0.0:
        det[3] -= 1.0
        return True
    ratio2 = det[0] / max(det[1], 1e-300)
    limit2 = cd[4] * cd[4]
    if det[2] > 0.5 and ratio2 > limit2:
        det[2] = 0.0
        det[3] = cd[5]
        return True
    if det[2] <= 0.5 and ratio2 < 0.25 * limit2:
        det[2] = 1.0
    return False


def regression_step_numpy(x0, x1, c, y1, y2, p1, q1, p2, q2, theta, g1, g2, tmin, tmax,
                          phi1, phi2, tau, det, cd, forget, learn=True) -> bool:
    """One period of the filters, auxiliary matrices and adaptation law, in place.

    The plain numpy statement of the algorithm; :func:`regression_step` is the same
    compiled, and a test holds the two equal. ``c = [a, b0, b1, k, exp(-l T), gain]``;
    ``g1``, ``g2`` are ``Gamma1 T``, ``Gamma2 T``; ``det``, ``cd`` the change detector's
    state and constants (:func:`_detect_change`); ``forget`` the force block's
    ``(B, B_change, (B^2)^T)`` (:func:`forgetting_matrices`; the decay ``exp(-l T)`` in
    ``c`` is the flow block's). When it sees a change, what ``P1`` and
    ``Q1`` hold is re-anchored at the current estimate (``Q1 = P1 theta1``): the old
    data no longer say where the parameters are (they would pull the estimates of the
    new ones away, to their bounds), only how sure the estimator is of each direction,
    so that the new data move the estimates they excite and the rest stay. Through the
    blank after it the force block takes no data and holds ``theta1``. With ``learn``
    False (a sensor suspect) only the filters run: ``P``, ``Q``, ``theta_hat`` and the
    change detector hold. Returns whether it re-anchored.
    """
    a, b0, b1, k, decay, gain = c
    y1_old = y1.copy()
    y1[:] = a * y1_old + b0 * x0 + b1 * x1
    y2[:] = a * y2 + b0 * y1_old + b1 * y1
    phi1[0] = (x1[_Q] - 2.0 * y1[_Q] + y2[_Q]) / (k * k)  # H[q'']
    phi1[1] = y2[_SGN]                                      # H[s(q')]
    phi1[2] = (y1[_Q] - y2[_Q]) / k                         # H[q']
    phi1[3] = -1.0                                          # H[-1]
    phi1[4] = y2[_COS]                                      # H[cos q]
    tau[0] = y2[_TAU1]
    phi2[0] = (y1[_FL] - y2[_FL]) / k                       # H[FL']
    phi2[1] = -y2[_F2]
    phi2[2] = -y2[_F3]
    tau[1] = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k            # H[QL - Jx f1 q']
    if not learn:
        return False
    first = det[4] > 0.0  # the first learning: one rate for all, as in the flow block
    reset = _detect_change(det, cd, tau[0] - float(phi1 @ theta[:N_MECH]), tau[0])
    b, b_change, c_w = forget
    th1 = theta[:N_MECH]
    if first:
        p1[:] = decay * p1 + gain * np.outer(phi1, phi1)
        q1[:] = decay * q1 + gain * phi1 * tau[0]
    elif reset:  # keep what the old data say of I - (a/g) G0, f, Bf, re-anchored: W1 = 0
        p1[:] = b_change.T @ p1 @ b_change
        q1[:] = p1 @ th1
    else:
        w = q1 - p1 @ th1
        p1[:] = b.T @ p1 @ b
        q1[:] = p1 @ th1 + c_w @ w + gain * phi1 * tau[0]
        p1 += gain * np.outer(phi1, phi1)
    p2[:] = decay * p2 + gain * np.outer(phi2, phi2)
    q2[:] = decay * q2 + gain * phi2 * tau[1]
    for th, p, q, g in ((theta[:N_MECH], p1, q1, g1), (theta[N_MECH:], p2, q2, g2)):
        th -= np.linalg.solve(np.eye(len(g)) + g[:, None] * p, g * (p @ th - q))
    np.clip(theta, tmin, tmax, out=theta)
    return reset


@njit(cache=True)
def regression_step(x0, x1, c, y1, y2, p1, q1, p2, q2, theta, g1, g2, tmin, tmax,
                    phi1, phi2, tau, det, cd, b, b_change, c_w,
                    learn) -> bool:  # pragma: no cover - compiled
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
    phi1[4] = y2[_COS]
    tau[0] = y2[_TAU1]
    phi2[0] = (y1[_FL] - y2[_FL]) / k
    phi2[1] = -y2[_F2]
    phi2[2] = -y2[_F3]
    tau[1] = y2[_QL] - (y1[_LAM] - y2[_LAM]) / k
    if not learn:
        return False
    e1 = tau[0]
    for i in range(phi1.shape[0]):
        e1 -= phi1[i] * theta[i]
    first = det[4] > 0.0  # the first learning: one rate for all, as in the flow block
    reset = _detect_change(det, cd, e1, tau[0])
    if first:
        _block_update(p1, q1, phi1, tau[0], decay, gain, theta, 0, g1)
    else:
        _force_update(p1, q1, phi1, tau[0], b_change if reset else b, c_w, gain, theta,
                      g1, reset)
    _block_update(p2, q2, phi2, tau[1], decay, gain, theta, N_MECH, g2)
    for i in range(theta.shape[0]):
        theta[i] = min(max(theta[i], tmin[i]), tmax[i])
    return reset


@njit(cache=True)
def _force_update(p, q, phi, tau, b, c_w, gain, theta, g, blank):  # pragma: no cover
    """The force block's period of :func:`regression_step_numpy`: ``P1 <- B^T P1 B``,
    ``Q1 <- B^T P1 B theta1 + c_w W1`` and the new data, then the implicit step; in a
    change's blank (``b`` then ``B_change``) no data and ``Q1 = P1 theta1`` (``W1 =
    0``: the estimate held)."""
    n = phi.shape[0]
    w = np.empty(n)
    for i in range(n):
        acc = q[i]
        for j in range(n):
            acc -= p[i, j] * theta[j]
        w[i] = acc
    btpb = np.empty((n, n))  # B^T P B
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                for m in range(n):
                    acc += b[k, i] * p[k, m] * b[m, j]
            btpb[i, j] = acc
    p[:, :] = btpb
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += p[i, j] * theta[j]
        if not blank:
            for j in range(n):
                acc += c_w[i, j] * w[j]
            acc += gain * phi[i] * tau
        q[i] = acc
    if blank:
        return
    for i in range(n):
        for j in range(n):
            p[i, j] += gain * phi[i] * phi[j]
    _implicit_step(p, q, theta, 0, g)


@njit(cache=True)
def _block_update(p, q, phi, tau, decay, gain, theta, offset, g):  # pragma: no cover
    n = phi.shape[0]
    for i in range(n):
        for j in range(n):
            p[i, j] = decay * p[i, j] + gain * phi[i] * phi[j]
        q[i] = decay * q[i] + gain * phi[i] * tau
    _implicit_step(p, q, theta, offset, g)


@njit(cache=True)
def _implicit_step(p, q, theta, offset, g):  # pragma: no cover - compiled
    """``(I + Gamma T P) step = Gamma T (P theta - Q)``, ``theta -= step`` for the block
    at ``offset``."""
    n = q.shape[0]
    a = np.empty((n, n))
    w = np.empty(n)
    for i in range(n):
        acc = -q[i]
        for j in range(n):
            acc += p[i, j] * theta[offset + j]
            a[i, j] = g[i] * p[i, j]
        a[i, i] += 1.0
        w[i] = g[i] * acc
    step = np.linalg.solve(a, w)
    for i in range(n):
        theta[offset + i] -= step[i]


@njit(cache=True)
def update_step(st, c, act, q, w, p1, p2, spool_start, spool_end, supply_pa,
                first, learn) -> bool:  # pragma: no cover
    """:meth:`Estimator.update` compiled: the signals, then :func:`regression_step`.

    ``st`` is the state vector (see ``_LAYOUT``), ``c`` the filter constants then
    ``Gamma1 T``, ``Gamma2 T``, ``theta_min``, ``theta_max``, the change detector's
    constants and the force block's forgetting ``B``, ``B_change``, ``(B^2)^T`` (row
    by row); ``act`` the actuator's :attr:`~gateway.actuator.Actuator.constants`; the
    rest as :meth:`Estimator.update` takes them, with the valve map's supply pressure
    (Pa) and ``learn`` (False: the filters only, see :func:`regression_step_numpy`).
    Returns whether the change detector reset ``P1``, ``Q1``.
    """
    jx, _, v1, v2 = kinematics(act, q)
    s1, s2 = act[0], act[1]  # areas S1, S2 (m^2)
    fl = p1 * s1 - p2 * s2
    x1 = np.empty(_NS)
    x1[_Q] = q
    x1[_FL] = fl
    x1[_SGN] = math.tanh(w / act[EPS])
    x1[_LAM] = s1 * math.log(v1) - s2 * math.log(v2)
    x1[_F2] = s1 / v1
    x1[_F3] = s2 / v2
    x1[_TAU1] = jx * fl
    x1[_QL] = load_flow(act, spool_end, p1, p2, v1, v2, supply_pa)
    x1[_COS] = math.cos(q)
    x = st[_X[0]:_X[1]]
    prev = st[_PREV[0]:_PREV[1]]
    reset = False
    if first:  # Pitfall 1: start each filter at its signal's value, not at zero.
        st[_Y1[0]:_Y1[1]] = x1
        st[_Y2[0]:_Y2[1]] = x1
    else:
        x0 = x.copy()
        x0[_QL] = load_flow(act, spool_start, prev[0], prev[1], prev[2], prev[3], supply_pa)
        g = 6 + N_THETA  # Gamma1 T, Gamma2 T from c[6], then theta_min, theta_max
        f = g + 2 * N_THETA + 6  # after the change detector's constants: B, B_change, c_w
        nn = N_MECH * N_MECH
        reset = regression_step(x0, x1, c[0:6], st[_Y1[0]:_Y1[1]], st[_Y2[0]:_Y2[1]],
                        st[_P1[0]:_P1[1]].reshape((N_MECH, N_MECH)), st[_Q1[0]:_Q1[1]],
                        st[_P2[0]:_P2[1]].reshape((_NF, _NF)), st[_Q2[0]:_Q2[1]],
                        st[_TH[0]:_TH[1]], c[6:6 + N_MECH], c[6 + N_MECH:g], c[g:g + N_THETA],
                        c[g + N_THETA:g + 2 * N_THETA],
                        st[_PHI1[0]:_PHI1[1]], st[_PHI2[0]:_PHI2[1]], st[_TAUS[0]:_TAUS[1]],
                        st[_DET[0]:_DET[1]], c[g + 2 * N_THETA:f],
                        c[f:f + nn].reshape((N_MECH, N_MECH)),
                        c[f + nn:f + 2 * nn].reshape((N_MECH, N_MECH)),
                        c[f + 2 * nn:f + 3 * nn].reshape((N_MECH, N_MECH)), learn)
    x[:] = x1
    prev[0], prev[1], prev[2], prev[3] = p1, p2, v1, v2
    return reset


class Estimator:
    """Indirect parameter estimator; ``update`` once per control period."""

    def __init__(self, cfg: EstimatorConfig, actuator: Actuator, period_s: float,
                 compiled: bool = True) -> None:
        self.cfg = cfg
        self.act = actuator
        self.period_s = period_s
        self.compiled = compiled
        k = max(cfg.filter_time_constant_s, FILTER_PERIODS * period_s)  # slow loops
        self.k = k
        a = math.exp(-period_s / k)
        c = k * (1.0 - a) / period_s
        decay = math.exp(-cfg.forgetting_1_s * period_s)
        gain = (1.0 - decay) / cfg.forgetting_1_s
        self._forget = forgetting_matrices(cfg.force_forgetting_1_s, cfg.payload_arm_m,
                                           period_s)
        fast = cfg.change_window_s
        slow = CHANGE_REFERENCE_WINDOWS / cfg.forgetting_1_s
        self._c = np.concatenate([[a, c - a, 1.0 - c, k, decay, gain],
                                  np.array(cfg.gamma1) * period_s,
                                  np.array(cfg.gamma2) * period_s,
                                  cfg.theta_min, cfg.theta_max,
                                  [fast, slow, 1.0 - math.exp(-period_s / fast),
                                   1.0 - math.exp(-period_s / slow), cfg.change_ratio,
                                   round(CHANGE_BLANK_FILTER_CONSTANTS * k / period_s)],
                                  *(m.ravel() for m in self._forget)]).astype(float)
        #: Parameter changes the detector has seen (each re-anchors ``P1``, ``Q1``).
        self.changes = 0
        g = 6 + N_THETA
        self._coef, self.gamma1, self.gamma2, self.theta_min, self.theta_max = (
            self._c[0:6], self._c[6:6 + N_MECH], self._c[6 + N_MECH:g], self._c[g:g + N_THETA],
            self._c[g + N_THETA:g + 2 * N_THETA])
        self._st = np.zeros(_STATE_SIZE)
        view = {name: self._st[sl] for name, sl in _SLICES.items()}
        self._y1, self._y2, self._x, self._prev = view["y1"], view["y2"], view["x"], view["prev"]
        self.p1, self.q1 = view["p1"].reshape(N_MECH, N_MECH), view["q1"]
        self.p2, self.q2 = view["p2"].reshape(_NF, _NF), view["q2"]
        self.theta = view["theta"]
        self.theta[:] = cfg.theta_initial
        self.phi1, self.phi2, self._tau = view["phi1"], view["phi2"], view["tau"]
        self._det = view["det"]
        # Disarmed until its long window has filled, then until the residual has
        # fallen below half its threshold, as after a change: the first learning is no
        # change (armed from the start: one at 0.07 s in 1 of 10 seeds, realistic machine).
        self._det[2] = 0.0
        self._det[4] = round(slow / period_s)
        self._cd = self._c[6 + 3 * N_THETA:6 + 3 * N_THETA + 6]
        self._first = True  # the next sample starts the filters
        #: False while a sensor is suspect (a pressure offset taken out): the filters
        #: run, the estimates and what they rest on hold.
        self.learning = True
        if compiled:  # compile (or load from numba's cache) now, not in the first period
            scratch = self._st.copy()
            for first in (True, False):
                update_step(scratch, self._c, actuator.constants, 0.0, 0.0, 1.0, 1.0, 0.0,
                            0.0, 2.0, first, True)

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
            act.s1 / kin.v1, act.s2 / kin.v2, kin.jx * fl,
            act.load_flow(u, p1, p2, kin.v1, kin.v2), math.cos(q),
        ])

    def update(self, q: float, w: float, p1: float, p2: float, spool_end_v: float,
               spool_start_v: float | None = None) -> np.ndarray:
        """Advance one period and return ``theta_hat`` (a view: it changes in place).

        Parameters
        ----------
        q, w : float
            Angle (rad) and velocity estimate (rad/s) at the end of the period.
        p1, p2 : float
            Chamber pressures (Pa) at the end of the period.
        spool_end_v, spool_start_v : float
            Spool position (V, as the valve map takes it) at the end and at the start of
            the period now ending; ``spool_start_v`` defaults to ``spool_end_v``: an
            instant valve holding the command over the period.
        """
        act = self.act
        first, self._first = self._first, False
        u0 = spool_end_v if spool_start_v is None else spool_start_v
        if self.compiled:
            if update_step(self._st, self._c, act.constants, q, w, p1, p2, u0, spool_end_v,
                           act.supply_pressure_pa, first, self.learning):
                self._count_change()
            return self.theta
        kin = act.kinematics(q)
        # The plain statement: the same steps in Python and numpy.
        x1 = self._signals(q, w, p1, p2, spool_end_v, kin)
        if first:  # Pitfall 1: start each filter at its signal's value, not at zero.
            self._y1[:] = x1
            self._y2[:] = x1
        else:
            x0 = self._x.copy()
            x0[_QL] = act.load_flow(u0, *self._prev)
            if regression_step_numpy(
                    x0, x1, self._coef, self._y1, self._y2, self.p1, self.q1, self.p2,
                    self.q2, self.theta, self.gamma1, self.gamma2, self.theta_min,
                    self.theta_max, self.phi1, self.phi2, self._tau, self._det, self._cd,
                    self._forget, self.learning):
                self._count_change()
        self._x[:] = x1
        self._prev[:] = (p1, p2, kin.v1, kin.v2)
        return self.theta

    def _count_change(self) -> None:
        """A period of the change blank: the first one of a blank is a new change."""
        if self._det[3] == self._cd[5]:
            self.changes += 1

    def restart_filters(self) -> None:
        """After a gap in the data: start the filters again at the next sample's values
        (as at start-up), keeping ``theta`` and what ``P`` and ``Q`` have learnt."""
        self._first = True

    def residuals(self, theta: np.ndarray) -> tuple[float, float]:
        """``tau_if - phi_if^T theta`` of the last update: zero for the true ``theta``."""
        return (self.tau1 - float(self.phi1 @ theta[:N_MECH]),
                self.tau2 - float(self.phi2 @ theta[N_MECH:]))

    def excitation(self) -> tuple[float, float]:
        """``lambda_min`` of ``P1`` and ``P2``: how well the data excite each regression."""
        return (float(np.linalg.eigvalsh(self.p1)[0]), float(np.linalg.eigvalsh(self.p2)[0]))
