"""Reference trajectory: a C3 point-to-point cycle with derivatives up to jerk.

One cycle: dwell at ``low``, move up, dwell at ``high``, move down (engineering notes,
section 2). Each move follows the septic ``s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 -
20 tau^7``, whose first three derivatives vanish at both ends, so position, velocity,
acceleration and jerk are continuous, as the backstepping controller needs. A move
asked faster than the valve can drive the joint is slowed to what it can
(:class:`PointToPoint`'s ``speed_max_rad_s``), not asked of a saturated valve.
"""

from __future__ import annotations

from typing import NamedTuple

from numba import njit

from .config import TrajectoryConfig


class Reference(NamedTuple):  # a per-sample record: see gateway.measurement.Measurement
    """Desired angle (rad) and its derivatives (rad/s, rad/s^2, rad/s^3)."""

    angle_rad: float
    velocity_rad_s: float
    accel_rad_s2: float
    jerk_rad_s3: float


@njit(cache=True)
def septic(tau: float) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """``s(tau)`` and its first three derivatives with respect to ``tau`` in [0, 1]."""
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
    d2s = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
    d3s = tau * (840.0 - 5040.0 * tau + 8400.0 * t2 - 4200.0 * t3)
    return s, ds, d2s, d3s


#: The septic's largest slope, ``max s'(tau) = 35/16`` (at ``tau = 1/2``): a move of
#: ``x`` rad in ``T`` s peaks at ``35/16 x / T`` rad/s.
SEPTIC_PEAK_SLOPE = 35.0 / 16.0


class PointToPoint:
    """Periodic dwell / up / dwell / down cycle.

    Parameters
    ----------
    cfg : TrajectoryConfig
        The cycle asked: ``low_rad``, ``high_rad`` (rad), ``dwell_s``, ``move_s`` (s).
    speed_max_rad_s : float, optional
        The fastest the joint may be asked to move (rad/s): a move asked faster is
        slowed to it, its time stretched to ``35/16 |high - low| / speed_max_rad_s``
        (:attr:`move_asked_s` keeps what was asked). None: as asked.
    """

    def __init__(self, cfg: TrajectoryConfig, speed_max_rad_s: float | None = None) -> None:
        self.low = cfg.low_rad
        self.span = cfg.high_rad - cfg.low_rad
        self.dwell = cfg.dwell_s
        #: The move time asked (s); :attr:`move` is the one run.
        self.move_asked_s = cfg.move_s
        self.move = cfg.move_s
        if speed_max_rad_s is not None and speed_max_rad_s > 0.0:
            self.move = max(cfg.move_s, SEPTIC_PEAK_SLOPE * abs(self.span) / speed_max_rad_s)
        self.period = 2.0 * (cfg.dwell_s + self.move)

    @property
    def stretch(self) -> float:
        """The move time run over the one asked (1: as asked)."""
        return self.move / self.move_asked_s

    def summary(self) -> dict[str, float]:
        """What the reference is, asked against run: for reports."""
        return {"move_asked_s": self.move_asked_s, "move_s": self.move,
                "extra_s_per_move": self.move - self.move_asked_s,
                "speed_peak_rad_s": SEPTIC_PEAK_SLOPE * abs(self.span) / self.move}

    def at(self, t_s: float) -> Reference:
        """The reference at time ``t_s`` (s); constant at ``low`` for ``t_s < 0``."""
        return Reference(*point_to_point(self.low, self.span, self.dwell, self.move,
                                         self.period, float(t_s)))


@njit(cache=True)
def point_to_point(low: float, span: float, dwell: float, move: float, period: float,
                   t_s: float) -> tuple:  # pragma: no cover - compiled
    """:meth:`PointToPoint.at` as ``(angle, velocity, acceleration, jerk)`` (rad,
    rad/s^n): compiled, so that the compiled sample kernel (:mod:`gateway.kernel`) runs
    this same rule. ``period = 2 (dwell + move)`` (s)."""
    if t_s < 0.0:
        return low, 0.0, 0.0, 0.0
    phase = t_s % period
    half = dwell + move
    up = phase < half
    local = phase if up else phase - half
    if local < dwell:
        return (low if up else low + span), 0.0, 0.0, 0.0
    s, ds, d2s, d3s = septic((local - dwell) / move)
    sign = 1.0 if up else -1.0
    start = low if up else low + span
    k = sign * span
    m = move
    return start + k * s, k * ds / m, k * d2s / m ** 2.0, k * d3s / m ** 3.0


def resume(reference_at, tau0_s: float, offset_rad: float, ramp_s: float,
           t_s: float) -> tuple[Reference, float]:
    """Back onto a reference after a pause, from rest: the reference ``t_s`` s after
    resuming, and the reference time it has reached.

    Reference time runs at a rate ``sigma = s(t / ramp_s)`` that rises from 0 to 1 along
    the septic, so it starts at rest, and the offset between the boom and the reference
    at the pause, ``offset_rad``, fades along ``1 - s``. With ``r(tau)`` the nominal
    reference (``reference_at``)::

        tau = tau0 + ramp_s S(t / ramp_s),  S(u) = 7u^5 - 14u^6 + 10u^7 - 2.5u^8
        q_d = r(tau) + offset (1 - s),  and its derivatives by the chain rule.

    After the ramp ``tau = tau0 + t_s - ramp_s / 2``: the cycle runs on half a ramp
    late. All four derivatives are continuous, as the backstepping law needs.
    """
    if t_s >= ramp_s:
        return reference_at(tau0_s + t_s - 0.5 * ramp_s), tau0_s + t_s - 0.5 * ramp_s
    u = max(t_s, 0.0) / ramp_s
    u4 = u ** 4
    tau = tau0_s + ramp_s * u4 * u * (7.0 - 14.0 * u + 10.0 * u * u - 2.5 * u ** 3)
    s, ds, d2s, d3s = septic(u)
    r = ramp_s
    sig, sig1, sig2 = s, ds / r, d2s / (r * r)
    ref = reference_at(tau)
    fade = offset_rad
    return Reference(
        ref.angle_rad + fade * (1.0 - s),
        ref.velocity_rad_s * sig - fade * ds / r,
        ref.accel_rad_s2 * sig * sig + ref.velocity_rad_s * sig1 - fade * d2s / r**2,
        ref.jerk_rad_s3 * sig**3 + 3.0 * ref.accel_rad_s2 * sig * sig1
        + ref.velocity_rad_s * sig2 - fade * d3s / r**3,
    ), tau
