"""Reference trajectories with derivatives up to jerk (C3, as the backstepping law needs).

Four kinds (:class:`ReferenceKind`), each an object with ``at(t_s)``:

- :class:`PointToPoint` (the config's ``[trajectory]``): dwell at ``low``, move up,
  dwell at ``high``, move down (engineering notes, section 2). Each move follows the
  septic ``s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7``, whose first three
  derivatives vanish at both ends.
- :class:`Sine`: ``center + amplitude sin(2 pi f t)``.
- :class:`Recorded`: a file of ``(t, angle)`` points (an operator's or a planner's
  setpoints, steps allowed), shaped into a C3 reference by a speed limit and a
  critically damped fourth-order filter (:func:`shape`).
- :class:`Streamed`: the same shaping on setpoints (angles, or velocity demands: a
  joystick) that come over the bus as the loop runs; a silent source holds.

A reference asked faster than the valve can drive the joint is slowed to what it can
(:class:`Limits`: a move stretched, a sine's frequency lowered to the speed, the
acceleration and the jerk the valve's flow and the cylinder's force allow; a recorded
setpoint's speed limited), not asked of a saturated valve; ``summary()`` says by how
much. Where the loop takes control, the reference starts where the boom stands and from
rest (:func:`resume`, :class:`gateway.cycle.ControlCycle`). :func:`parse_reference`
reads ``--reference``. Pure: no clock, no bus.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from numba import njit

from .config import ConfigError, GatewayConfig, TrajectoryConfig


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
#: Its largest second and third derivatives, ``84 sqrt(5) / 25`` (at ``tau = 1/2 -+
#: sqrt(5)/10``) and ``105/2`` (at ``tau = 1/2``): ``x / T^2`` and ``x / T^3`` times these
#: are the move's peak acceleration and jerk.
SEPTIC_PEAK_ACCEL = 84.0 * math.sqrt(5.0) / 25.0
SEPTIC_PEAK_JERK = 105.0 / 2.0


#: What slowed a reference, in its summary's words.
_SLOWED_TO = {"speed": "what the valve can drive", "acceleration": "the acceleration the "
              "cylinder can give", "jerk": "the jerk the valve's flow can give"}


class Limits(NamedTuple):
    """What a reference may ask of the joint: speed (rad/s), acceleration (rad/s^2) and
    jerk (rad/s^3); ``inf`` where nothing limits it (see
    :func:`gateway.cycle.reference_limits`)."""

    speed_rad_s: float = math.inf
    accel_rad_s2: float = math.inf
    jerk_rad_s3: float = math.inf


def _limits(limits: Limits | float | None) -> Limits:
    """``limits`` as :class:`Limits` (a float: the speed alone; None: none); a value
    that is not positive limits nothing (a cylinder that cannot hold its load at some
    angle: no move is feasible there, and the law does what it can)."""
    if limits is None:
        return Limits()
    if not isinstance(limits, Limits):
        limits = Limits(float(limits))
    return Limits(*(v if v > 0.0 else math.inf for v in limits))


def _slowest(candidates: dict[str, float], asked: float) -> tuple[float, str | None]:
    """The largest of ``asked`` and the ``candidates`` (name: value), and the name of the
    one that set it (None: as asked)."""
    name = max(candidates, key=candidates.__getitem__, default=None)
    if name is None or not candidates[name] > asked:
        return asked, None
    return candidates[name], name


class ReferenceKind(IntEnum):
    """The reference's kind: its ``params()[0]`` for the compiled :func:`reference_at`."""

    POINT_TO_POINT = 0
    SINE = 1
    RECORDED = 2  # a table: the Python path only
    STREAMED = 3  # setpoints from the bus: the Python path only


class PointToPoint:
    """Periodic dwell / up / dwell / down cycle.

    Parameters
    ----------
    cfg : TrajectoryConfig
        The cycle asked: ``low_rad``, ``high_rad`` (rad), ``dwell_s``, ``move_s`` (s).
    limits : Limits or float, optional
        What the joint may be asked (a float: the speed alone, rad/s): a move asked
        faster, or with more acceleration or jerk, is slowed to the first of them it
        meets, its time stretched to ``35/16 x / v``, ``sqrt(7.51 x / a)`` or ``(52.5 x /
        j)^(1/3)`` for ``x = |high - low|`` (:attr:`move_asked_s` keeps what was asked;
        :attr:`limited_by` names which). None: as asked.
    """

    kind = ReferenceKind.POINT_TO_POINT

    def __init__(self, cfg: TrajectoryConfig, limits: Limits | float | None = None) -> None:
        self.low = cfg.low_rad
        self.span = cfg.high_rad - cfg.low_rad
        self.dwell = cfg.dwell_s
        #: The move time asked (s); :attr:`move` is the one run.
        self.move_asked_s = cfg.move_s
        lim = _limits(limits)
        x = abs(self.span)
        #: The move time run (s), and what set it ("speed", "acceleration", "jerk").
        self.move, self.limited_by = _slowest(
            {"speed": SEPTIC_PEAK_SLOPE * x / lim.speed_rad_s,
             "acceleration": math.sqrt(SEPTIC_PEAK_ACCEL * x / lim.accel_rad_s2),
             "jerk": (SEPTIC_PEAK_JERK * x / lim.jerk_rad_s3) ** (1.0 / 3.0)}, cfg.move_s)
        self.period = 2.0 * (cfg.dwell_s + self.move)

    @property
    def stretch(self) -> float:
        """The move time run over the one asked (1: as asked)."""
        return self.move / self.move_asked_s

    def summary(self) -> dict:
        """What the reference is, asked against run: for reports (``slowed``: one line,
        None where it runs as asked)."""
        extra = self.move - self.move_asked_s
        x, m = abs(self.span), self.move
        peak = SEPTIC_PEAK_SLOPE * x / m
        return {"kind": "point_to_point", "move_asked_s": self.move_asked_s,
                "move_s": self.move, "extra_s_per_move": extra, "speed_peak_rad_s": peak,
                "accel_peak_rad_s2": SEPTIC_PEAK_ACCEL * x / m ** 2,
                "jerk_peak_rad_s3": SEPTIC_PEAK_JERK * x / m ** 3,
                "limited_by": self.limited_by,
                "slowed": None if self.limited_by is None else
                f"moves slowed to {_SLOWED_TO[self.limited_by]}: {self.move:.2f} s each, not "
                f"{self.move_asked_s:.2f} (+{extra:.2f} s, peak {peak:.2f} rad/s)"}

    def params(self) -> tuple[float, ...]:
        """``(kind, low, span, dwell, move, period)``: :func:`reference_at`'s."""
        return (float(self.kind), self.low, self.span, self.dwell, self.move, self.period)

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


class Sine:
    """``q_d = center + amplitude sin(2 pi f t)`` (rad), from ``t = 0``.

    Parameters
    ----------
    center_rad, amplitude_rad : float
        Its middle and half its swing (rad, amplitude > 0).
    frequency_hz : float
        The frequency asked (Hz, > 0).
    limits : Limits or float, optional
        What the joint may be asked (a float: the speed alone, rad/s): a sine whose peak
        speed ``w A``, acceleration ``w^2 A`` or jerk ``w^3 A`` (``w = 2 pi f``, ``A`` the
        amplitude) is above it runs at the frequency that peaks at it
        (:attr:`frequency_asked_hz` keeps what was asked, :attr:`limited_by` names which).
    """

    kind = ReferenceKind.SINE

    def __init__(self, center_rad: float, amplitude_rad: float, frequency_hz: float,
                 limits: Limits | float | None = None) -> None:
        self.center, self.amplitude = center_rad, amplitude_rad
        self.frequency_asked_hz = frequency_hz
        lim, a = _limits(limits), amplitude_rad
        # The slowest period (s) that each limit allows: 2 pi / w at its peak.
        period, self.limited_by = _slowest(
            {"speed": 2.0 * math.pi * a / lim.speed_rad_s,
             "acceleration": 2.0 * math.pi * math.sqrt(a / lim.accel_rad_s2),
             "jerk": 2.0 * math.pi * (a / lim.jerk_rad_s3) ** (1.0 / 3.0)}, 1.0 / frequency_hz)
        self.frequency_hz = 1.0 / period if self.limited_by else frequency_hz
        self.omega = 2.0 * math.pi * self.frequency_hz

    def summary(self) -> dict:
        """What the reference is, asked against run (``slowed``: one line, or None)."""
        peak = self.omega * self.amplitude
        return {"kind": "sine", "center_rad": self.center, "amplitude_rad": self.amplitude,
                "frequency_asked_hz": self.frequency_asked_hz,
                "frequency_hz": self.frequency_hz, "speed_peak_rad_s": peak,
                "accel_peak_rad_s2": self.omega * peak, "limited_by": self.limited_by,
                "slowed": None if self.limited_by is None else
                f"sine slowed to {_SLOWED_TO[self.limited_by]}: {self.frequency_hz:.3g} Hz, "
                f"not {self.frequency_asked_hz:.3g} (peak {peak:.2f} rad/s)"}

    def params(self) -> tuple[float, ...]:
        """``(kind, center, amplitude, omega, 0, 0)``: :func:`reference_at`'s."""
        return (float(self.kind), self.center, self.amplitude, self.omega, 0.0, 0.0)

    def at(self, t_s: float) -> Reference:
        """The reference at time ``t_s`` (s); constant at ``center`` for ``t_s < 0``."""
        return Reference(*sine_wave(self.center, self.amplitude, self.omega, float(t_s)))


@njit(cache=True)
def sine_wave(center: float, amplitude: float, omega: float,
              t_s: float) -> tuple:  # pragma: no cover - compiled
    """:meth:`Sine.at` as ``(angle, velocity, acceleration, jerk)`` (rad, rad/s^n);
    ``omega`` in rad/s."""
    if t_s < 0.0:
        return center, 0.0, 0.0, 0.0
    s, c = math.sin(omega * t_s), math.cos(omega * t_s)
    a = amplitude
    return center + a * s, a * omega * c, -a * omega * omega * s, -a * omega ** 3.0 * c


_SINE = float(ReferenceKind.SINE)  # (a compile-time constant of reference_at)


@njit(cache=True)
def reference_at(kind: float, p1: float, p2: float, p3: float, p4: float, p5: float,
                 t_s: float) -> tuple:  # pragma: no cover - compiled
    """The analytic references' rule, compiled: ``params()`` of a :class:`PointToPoint`
    or a :class:`Sine` and the reference time (s) -> ``(angle, velocity, acceleration,
    jerk)``."""
    if kind == _SINE:
        return sine_wave(p1, p2, p3, t_s)
    return point_to_point(p1, p2, p3, p4, p5, t_s)


#: :func:`shape`'s filter: a critically damped fourth order ``(w / (s + w))^4`` at this
#: ``w`` (rad/s). A step settles to 1 % in about 1 s; behind a speed limit ``v`` the
#: shaped reference lags a ramp by ``4 / w`` = 0.4 s and its acceleration peaks at
#: ``27 e^-3 / 6 w v`` = 0.22 w v (2.4 rad/s^2 at 1.07 rad/s). Four times slower than the
#: position loop (``[diarc] k1`` 40 /s): the loop follows it with its tracking error,
#: not with a lag of its own.
SHAPING_RAD_S = 10.0


def shape(setpoint_rad: np.ndarray, period_s: float, speed_max_rad_s: float,
          bandwidth_rad_s: float = SHAPING_RAD_S) -> np.ndarray:
    """A setpoint sampled every ``period_s`` (s) as a C3 reference: ``(n, 4)`` of angle
    (rad) and its first three derivatives (rad/s^n), at rest at the first setpoint.

    The setpoint is first limited in speed to ``speed_max_rad_s`` (it moves toward its
    target at most ``speed_max_rad_s period_s`` a sample), then filtered by
    ``(w / (s + w))^4``, exactly discretised with the setpoint held over each period.
    The filter's impulse response is positive, so the reference's speed stays within the
    limit; its states are the angle and its derivatives up to jerk, all continuous.
    """
    from scipy.linalg import expm

    r = np.asarray(setpoint_rad, dtype=float)
    limited = _rate_limited(r, speed_max_rad_s * period_s)
    w = bandwidth_rad_s
    a = np.zeros((5, 5))  # states: angle, its three derivatives, the held setpoint
    a[0, 1] = a[1, 2] = a[2, 3] = 1.0
    a[3, :] = (-w ** 4, -4.0 * w ** 3, -6.0 * w ** 2, -4.0 * w, w ** 4)
    phi = expm(a * period_s)
    return _filtered(limited, phi[:4, :4].copy(), phi[:4, 4].copy())


@njit(cache=True)
def _rate_limited(r: np.ndarray, step: float) -> np.ndarray:  # pragma: no cover - compiled
    out = np.empty_like(r)
    y = r[0]
    for i in range(r.size):
        y += min(max(r[i] - y, -step), step)
        out[i] = y
    return out


@njit(cache=True)
def _filtered(r: np.ndarray, phi: np.ndarray,
              gamma: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    out = np.empty((r.size, 4))
    x = np.zeros(4)
    x[0] = r[0]
    for i in range(r.size):
        out[i] = x
        x = phi @ x + gamma * r[i]
    return out


class Recorded:
    """A reference recorded as setpoints ``(t, angle)``, shaped to what the joint can
    follow (:func:`shape`) on a grid of the loop's period.

    Before its first point and after its last the setpoint holds; the table runs on
    until the shaped reference has settled at the last (at rest). :meth:`at`
    interpolates the table linearly: at the loop's sample times it is the table.

    Parameters
    ----------
    t_s, angle_rad : array_like
        The setpoints: times (s, increasing, from 0) and angles (rad); between two
        points the setpoint is interpolated linearly (a step: two points at one time).
    period_s : float
        The loop's period (s): the table's step.
    speed_max_rad_s : float
        The fastest the joint may be asked to move (rad/s).
    source : str
        Where the setpoints came from (for reports).
    """

    kind = ReferenceKind.RECORDED

    def __init__(self, t_s, angle_rad, period_s: float, speed_max_rad_s: float,
                 source: str = "") -> None:
        t = np.asarray(t_s, dtype=float)
        q = np.asarray(angle_rad, dtype=float)
        self.period = period_s
        settle = 20.0 / SHAPING_RAD_S + float(np.ptp(q)) / speed_max_rad_s  # to 1e-5
        grid = np.arange(0.0, t[-1] + settle + period_s, period_s)
        asked = np.interp(grid, t, q)
        #: ``(n, 4)``: the shaped reference every period from 0 (rad, rad/s^n).
        self.table = shape(asked, period_s, speed_max_rad_s)
        dev = np.abs(self.table[:, 0] - asked)
        i = int(np.argmax(dev))
        jumps = np.abs(np.diff(q))
        with np.errstate(divide="ignore", invalid="ignore"):  # a step: two rows at one time
            speeds = np.where(jumps > 0, jumps / np.diff(t), 0.0)
        asked_speed = float(speeds.max(initial=0.0))
        self._summary = {
            "kind": "recorded", "source": source, "points": int(t.size),
            "duration_s": float(t[-1]),
            "speed_asked_rad_s": asked_speed,
            "speed_peak_rad_s": float(np.max(np.abs(self.table[:, 1]))),
            "speed_limit_rad_s": speed_max_rad_s,
            "accel_peak_rad_s2": float(np.max(np.abs(self.table[:, 2]))),
            "max_deviation_rad": float(dev[i]), "max_deviation_at_s": float(grid[i]),
            "slowed": None if asked_speed <= speed_max_rad_s else
            f"setpoints shaped to what the valve can drive: at most {speed_max_rad_s:.2f} "
            f"rad/s (asked up to {'a step' if math.isinf(asked_speed) else f'{asked_speed:.3g} rad/s'})"
            f", at most {dev[i]:.3g} rad behind the setpoint (at {grid[i]:.2f} s)"}

    def summary(self) -> dict:
        """What the reference is, asked against run (``slowed``: one line, or None)."""
        return dict(self._summary)

    def at(self, t_s: float) -> Reference:
        """The shaped reference at time ``t_s`` (s): at rest at the first setpoint
        before 0, at the last one after the table."""
        x = float(t_s) / self.period
        n = self.table.shape[0]
        if x <= 0.0:
            return Reference(float(self.table[0, 0]), 0.0, 0.0, 0.0)
        i = int(x)
        if i >= n - 1:
            return Reference(float(self.table[-1, 0]), 0.0, 0.0, 0.0)
        w = x - i
        row = (1.0 - w) * self.table[i] + w * self.table[i + 1]
        return Reference(float(row[0]), float(row[1]), float(row[2]), float(row[3]))


@dataclass(frozen=True)
class StreamSpec:
    """``--reference bus``: the setpoint comes over the bus, in the message the device
    profile maps as ``setpoint_angle`` or ``setpoint_velocity``.

    The node fills in what its codec knows (:func:`gateway.node.bus_setpoint`): whether
    the setpoint is an angle or a velocity demand, how long a silence makes it lost, and
    what carries it."""

    velocity: bool = False  # a velocity demand (rad/s: a joystick), else an angle (rad)
    timeout_s: float = 0.0  # silent this long: lost (0: not known yet)
    source: str = "the bus"  # MESSAGE.SIGNAL, for reports


class Streamed:
    """A reference from setpoints that come over the bus as the loop runs (an operator's
    joystick, a planner), shaped as :func:`shape` shapes a file's: limited in speed to
    ``speed_max_rad_s``, then through ``(w / (s + w))^4`` (:data:`SHAPING_RAD_S`).

    The filter runs as four first-order lags in a row, ``z1' = w (y - z1)``,
    ``z(i+1)' = w (z(i) - z(i+1))``, the reference ``q = z4`` (rad) and its derivatives
    from the differences of the ``z``; ``y`` (rad) is the speed-limited setpoint. Each
    lag is monotone, so a reference that is told to hold (``y = z1``: only the fourth
    derivative changes, the reference stays C3) comes to rest without turning back, at
    most ``3 v / w`` on from where it was at a steady speed ``v``.

    - An angle setpoint (rad) is the target ``y`` moves toward at ``speed_max_rad_s``;
      a velocity demand (rad/s, within ``+-speed_max_rad_s``) moves ``y`` itself. Both
      are kept within ``angle_min_rad .. angle_max_rad`` (an angle outside is clipped
      and counted).
    - The reference starts where the boom stands (:meth:`begin`) and holds there until
      a setpoint comes.
    - A setpoint source silent for ``timeout_s`` of sample time is lost (:meth:`check`):
      the reference holds (``y = z1``, a velocity demand of 0) until the next setpoint,
      from where it came to rest: it never jumps.

    Time: :meth:`at` advances the filter to reference time ``tau`` (s), one period at a
    time, and never goes back; :meth:`on_setpoint` and :meth:`check` take sample time
    (s), as the loss is measured in.
    """

    kind = ReferenceKind.STREAMED

    def __init__(self, spec: StreamSpec, period_s: float, speed_max_rad_s: float,
                 angle_min_rad: float, angle_max_rad: float) -> None:
        from scipy.linalg import expm

        if not spec.timeout_s > 0.0:
            raise ConfigError("a setpoint from the bus needs its timeout (the setpoint "
                              "message's cycle time)")
        self.spec = spec
        self.period = period_s
        self.speed_max = speed_max_rad_s
        self.lo, self.hi = angle_min_rad, angle_max_rad
        w = self.w = SHAPING_RAD_S
        a = np.zeros((5, 5))  # states z1 .. z4, the held setpoint y
        for i in range(4):
            a[i, i], a[i, i - 1 if i else 4] = -w, w
        phi = expm(a * period_s)
        self._phi, self._gamma = phi[:4, :4].copy(), phi[:4, 4].copy()
        self._z: np.ndarray | None = None  # the lags (rad), from begin()
        self._y = 0.0  # the speed-limited setpoint (rad)
        self._tau = 0.0  # the reference time the filter has reached (s)
        self._target: float | None = None  # the last setpoint (rad or rad/s), held
        self._heard_t: float | None = None  # sample time of the last setpoint (s)
        self._since_t: float | None = None  # sample time of the first check (s)
        #: Whether the setpoint source is lost now (silent for the timeout).
        self.lost = False
        self._losses: list[dict] = []
        self._lost_at_q = 0.0
        self.setpoints = 0
        self.clipped = 0
        self._asked_max = 0.0  # the fastest the setpoints asked to move (rad/s)
        self._last: tuple[float, float] | None = None

    def begin(self, angle_rad: float, tau_s: float) -> None:
        """The reference at rest at ``angle_rad`` (where the boom stands) at reference
        time ``tau_s``: called until the loop first takes control."""
        self._z = np.full(4, float(angle_rad))
        self._y = float(angle_rad)
        self._tau = tau_s

    def on_setpoint(self, t_s: float, value: float) -> None:
        """A setpoint heard at sample time ``t_s`` (s): an angle (rad) or a velocity
        demand (rad/s), as the spec says."""
        if self.spec.velocity:
            v = min(max(value, -self.speed_max), self.speed_max)
            self._asked_max = max(self._asked_max, abs(value))
            self.clipped += v != value
            self._target = v
        else:
            q = min(max(value, self.lo), self.hi)
            self.clipped += q != value
            if self._last is not None and t_s > self._last[0]:
                self._asked_max = max(self._asked_max,
                                      abs(q - self._last[1]) / (t_s - self._last[0]))
            self._last = (t_s, q)
            self._target = q
        self.setpoints += 1
        self._heard_t = t_s
        if self.lost:
            self.lost = False
            loss = self._losses[-1]
            loss["resumed_at_s"] = t_s
            loss["moved_rad"] = abs(self.at(self._tau).angle_rad - self._lost_at_q)

    def check(self, t_s: float) -> bool:
        """Whether the source is lost at sample time ``t_s`` (s), silent for the timeout
        since its last setpoint (or since the first check, none having come): the
        reference holds from now on. True only where it is lost now."""
        if self._since_t is None:
            self._since_t = t_s
        heard = self._since_t if self._heard_t is None else self._heard_t
        if self.lost or t_s - heard <= self.spec.timeout_s:
            return False
        self.lost = True
        self._lost_at_q = self.at(self._tau).angle_rad if self._z is not None else 0.0
        self._losses.append({"lost_at_s": t_s, "resumed_at_s": None, "moved_rad": None})
        if self._z is not None:
            self._y = float(self._z[0])
        if self.spec.velocity:
            self._target = 0.0
        else:
            self._target = None
        return True

    def at(self, tau_s: float) -> Reference:
        """The reference at reference time ``tau_s`` (s): the filter advanced to it (never
        back) on the setpoint as it stands."""
        z = self._z
        if z is None:
            q = self._y if self._target is None or self.spec.velocity else self._target
            return Reference(q, 0.0, 0.0, 0.0)
        step = self.speed_max * self.period
        while self._tau + 0.5 * self.period <= tau_s:
            if self.spec.velocity:
                if self._target is not None and not self.lost:
                    self._y = min(max(self._y + self._target * self.period, self.lo), self.hi)
            elif self._target is not None and not self.lost:
                self._y += min(max(self._target - self._y, -step), step)
            else:
                self._y = float(z[0])  # hold: the first lag where it stands
            z = self._z = self._phi @ z + self._gamma * self._y
            self._tau += self.period
        w = self.w
        z1, z2, z3, z4 = z
        return Reference(float(z4), w * (z3 - z4), w * w * (z2 - 2.0 * z3 + z4),
                         w ** 3 * (z1 - 3.0 * z2 + 3.0 * z3 - z4))

    def summary(self) -> dict:
        """What the reference is: the setpoints heard, clipped, their losses."""
        asked = self._asked_max
        return {"kind": "bus", "source": self.spec.source,
                "demand": "velocity" if self.spec.velocity else "angle",
                "setpoints": self.setpoints, "clipped": self.clipped,
                "timeout_s": self.spec.timeout_s, "losses": [dict(x) for x in self._losses],
                "last_setpoint": self._target if self._last is None else self._last[1],
                "speed_asked_rad_s": asked, "speed_limit_rad_s": self.speed_max,
                "slowed": None if asked <= self.speed_max else
                f"setpoints shaped to what the valve can drive: at most {self.speed_max:.2f} "
                f"rad/s (asked up to {asked:.3g} rad/s)"}


#: ``--reference``'s forms (the default: the config's ``[trajectory]`` cycle).
REFERENCE_FORMS = ("cycle", "sine:CENTER_RAD,AMPLITUDE_RAD,FREQUENCY_HZ", "FILE.csv", "bus")
#: A reference as ``--reference`` names it (:func:`parse_reference`): None (the config's
#: cycle), a sine's ``(center_rad, amplitude_rad, frequency_hz)``, a setpoint file or
#: setpoints from the bus.
ReferenceSpec = tuple[float, float, float] | Path | StreamSpec | None


def parse_reference(text: str | None) -> ReferenceSpec:
    """``--reference``: None or ``cycle`` (the config's cycle), ``sine:c,a,f`` (rad, rad,
    Hz: a tuple), ``bus`` (a :class:`StreamSpec`) or a CSV file's path; :class:`ConfigError` naming the form if none."""
    if text is None or text == "cycle":
        return None
    if text == "bus":
        return StreamSpec()
    if text.startswith("sine:"):
        parts = text[5:].split(",")
        try:
            c, a, f = (float(x) for x in parts)
        except ValueError:
            raise ConfigError(f"--reference {text}: a sine is sine:CENTER_RAD,AMPLITUDE_RAD,"
                              f"FREQUENCY_HZ, e.g. sine:0.8,0.3,0.2") from None
        if not (math.isfinite(c) and math.isfinite(a) and math.isfinite(f)) or a <= 0 or f <= 0:
            raise ConfigError(f"--reference {text}: the amplitude and the frequency must be "
                              f"finite and > 0")
        return (c, a, f)
    path = Path(text)
    if not path.is_file():
        raise ConfigError(f"--reference {text}: no such file (the forms: "
                          f"{', '.join(REFERENCE_FORMS)})")
    return path


def _numbers(row: list[str]) -> bool:
    """Whether any field of a CSV row is a number (a header row has none)."""
    for x in row:
        try:
            float(x)
            return True
        except ValueError:
            pass
    return False


def read_setpoints(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A CSV file of setpoints: rows ``t_s, angle_rad`` (a header row of names allowed,
    ``#`` comments skipped), times from 0 and never back; :class:`ConfigError` naming the
    file and the row where not."""
    t: list[float] = []
    q: list[float] = []
    try:
        with open(path, newline="") as fh:
            for n, row in enumerate(csv.reader(fh), start=1):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    a, b = (float(x) for x in row)
                except ValueError:
                    if not t and not _numbers(row):
                        continue  # a header (before any setpoint, after any comment)
                    raise ConfigError(f"{path}: row {n}: want two numbers, t_s and angle_rad, "
                                      f"got {','.join(row)!r}") from None
                if not (math.isfinite(a) and math.isfinite(b)):
                    raise ConfigError(f"{path}: row {n}: not a finite number")
                if (t and a < t[-1]) or (not t and a < 0.0):
                    raise ConfigError(f"{path}: row {n}: time {a:g} s runs back "
                                      f"(times start at 0 or later and never decrease)")
                t.append(a)
                q.append(b)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    if not t:
        raise ConfigError(f"{path}: no setpoints (rows t_s, angle_rad)")
    return np.array(t), np.array(q)


def setpoint_source(text: str) -> tuple[Callable[[float], float], float | None]:
    """``gateway setpoint``'s SETPOINT: a number (held), ``sine:c,a,f`` (rad or rad/s, Hz)
    or a CSV file of rows ``t_s, value`` (linear between rows, a step where two rows
    share a time, the last value held); the setpoint at a time since the start (s), and
    the file's length (s; None for the others). As asked, not shaped: the gateway that
    follows it shapes it. :class:`ConfigError` naming the form where none."""
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(value):
            raise ConfigError(f"setpoint {text}: not a finite number")
        return (lambda t_s: value), None
    if text == "bus" or text == "cycle":
        raise ConfigError(f"setpoint {text}: a number, sine:CENTER,AMPLITUDE,FREQUENCY_HZ or "
                          "a CSV file of rows t_s,value")
    spec = parse_reference(text)
    if isinstance(spec, tuple):
        c, a, f = spec
        return (lambda t_s: c + a * math.sin(2.0 * math.pi * f * t_s)), None
    t, q = read_setpoints(spec)
    return (lambda t_s: float(np.interp(t_s, t, q))), float(t[-1])


def make_reference(cfg: GatewayConfig, spec: ReferenceSpec,
                   limits: Limits | float) -> PointToPoint | Sine | Recorded | Streamed:
    """The reference the loop follows: ``spec`` from :func:`parse_reference` (None: the
    config's ``[trajectory]`` cycle), slowed to ``limits`` (a float: the speed alone,
    rad/s; setpoints, shaped as they come, take the speed). A sine or setpoints outside
    ``[safety] angle_min_rad .. angle_max_rad`` are refused."""
    lim = _limits(limits)
    speed_max_rad_s = lim.speed_rad_s
    if spec is None:
        return PointToPoint(cfg.trajectory, lim)
    lo, hi = cfg.safety.angle_min_rad, cfg.safety.angle_max_rad
    if isinstance(spec, StreamSpec):
        return Streamed(spec, cfg.loop.period_s, speed_max_rad_s, lo, hi)
    if isinstance(spec, tuple):
        c, a, f = spec
        if not lo <= c - a < c + a <= hi:
            raise ConfigError(f"--reference sine: {c - a:g} .. {c + a:g} rad leaves [safety] "
                              f"angle_min_rad .. angle_max_rad ({lo:g} .. {hi:g})")
        return Sine(c, a, f, lim)
    t, q = read_setpoints(spec)
    bad = np.flatnonzero((q < lo) | (q > hi))
    if bad.size:
        raise ConfigError(f"{spec}: setpoint {q[bad[0]]:g} rad at t = {t[bad[0]]:g} s leaves "
                          f"[safety] angle_min_rad .. angle_max_rad ({lo:g} .. {hi:g})")
    return Recorded(t, q, cfg.loop.period_s, speed_max_rad_s, str(spec))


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
