"""Closed loop without CAN: the controller at its loop rate against a simulated plant.

The plant is not imported: it is named by ``module:factory`` (default
``plant_emulator.sensors:make_plant``) and loaded at run time, so the gateway's code never
depends on the plant model. A factory takes ``(sensing, seed, params)`` and returns an
object with ``read()`` (a sample with ``angle_rad``, ``velocity_rad_s`` or None,
``pressure_a_pa``, ``pressure_b_pa``, ``t_s``), ``advance(u_v, dt_s)`` (returning the
command the valve got, after its resolution, or None),
``true_angle_rad`` and ``true_parameters()``: the same things the plant emulator will
say on the bus.

Each period ``T``: read the sensors at ``t_k``, hand the sample to the gateway's
:class:`~gateway.cycle.ControlCycle` (the bus node's: the same checks, supervisor,
reference, estimator update with the command held over the last period, law and
limits), hold its ``u_k`` over ``[t_k, t_k+T)``.
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from hydraulic_hil_dbc.values import PARAMETER_NAMES

from .config import CONTROLLERS, DEFAULT_PLANT, ConfigError, GatewayConfig
from .cycle import ControlCycle
from .trajectory import ReferenceSpec
from .measurement import Measurement

#: Where the start-up ends (s): the first move, with the estimates still far off and the
#: ramp-in of the command; reports give the largest error over the run and after this.
STARTUP_S = 2.0
#: The most samples one run keeps (about 0.1 kB each: 1 GB, 2.8 h at 1 kHz).
MAX_SAMPLES = 10_000_000


class SimulatedPlant(Protocol):
    true_angle_rad: float

    def read(self) -> Any: ...

    def advance(self, u_v: float, dt_s: float) -> float | None: ...

    def true_parameters(self) -> dict[str, float]: ...


def load_plant_factory(spec: str) -> Callable[..., SimulatedPlant]:
    """Resolve ``"module:attribute"`` to a plant factory."""
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"plant must be given as module:factory, got {spec!r}")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, TypeError) as exc:
        raise ConfigError(f"cannot load plant {spec!r}: {exc}") from exc
    if not callable(factory):
        raise ConfigError(f"plant {spec!r} is not a callable factory")
    return factory


def make_plant(factory: Callable[..., SimulatedPlant], sensing: str, seed: int,
               params: str | None, faults: str | None = None,
               overrides: dict[str, Any] | None = None) -> SimulatedPlant:
    """Call a plant factory; a factory with the wrong signature is a configuration error.

    ``faults`` and ``overrides`` are passed only when given, so that a factory taking
    just ``(sensing, seed, params)`` still serves the plain runs.

    Parameters
    ----------
    factory : callable
        The plant factory, as :func:`load_plant_factory` loaded it.
    sensing : str
        The sensing model, as the factory names it.
    seed : int
        Seed of the sensor noise.
    params : str or None
        Plant file or preset name.
    faults : str, optional
        A fault scenario TOML (``gateway simulate --faults``, the file ``plant-emulator
        run --faults`` takes), passed as ``faults=``: the plant applies what can happen
        without a bus (the project's plant: sensor, valve and supply faults and the
        scheduled plant changes) at its sample time, and refuses the rest.
    overrides : dict, optional
        Dotted plant keys to values, passed as ``overrides=``.

    Returns
    -------
    SimulatedPlant
        What the factory made.

    Raises
    ------
    ConfigError
        When the factory cannot be called so (naming the arguments), or refuses them.
    """
    extra: dict[str, Any] = {}
    if faults:
        extra["faults"] = faults
    if overrides:
        extra["overrides"] = overrides
    try:
        return factory(sensing=sensing, seed=seed, params=params, **extra)
    except TypeError as exc:
        raise ConfigError(f"plant factory cannot be called as "
                          f"factory({', '.join(['sensing', 'seed', 'params', *extra])}): "
                          f"{exc}") from exc


@dataclass(frozen=True)
class Trace:
    """Time series of one closed-loop run, one row per control period."""

    t_s: np.ndarray
    reference_rad: np.ndarray
    angle_rad: np.ndarray  # true angle of the plant
    command_v: np.ndarray
    theta: np.ndarray  # (n, 8) estimates


@dataclass(frozen=True)
class RunResult:
    controller: str
    sensing: str
    duration_s: float
    wall_time_s: float
    true_theta: dict[str, float] | None
    trace: Trace
    command_limit_v: float = 10.0  # |u| at which the command counts as at its limit
    changes_detected: int | None = None  # parameter changes the estimator saw (DIARC)
    changes_at_s: tuple[float, ...] = ()  # the samples' times (s) at which it saw them
    #: Pressure readings found stepping, by sensor (their offsets taken out), and the
    #: first such sample's time (s; None: none).
    sensor_steps: dict[str, int] | None = None
    first_sensor_step_s: float | None = None
    #: Readings found drifting (taken out as they drift on), and the first one's time.
    sensor_drifts: dict[str, int] | None = None
    first_sensor_drift_s: float | None = None
    #: The reference's moves, asked and run (:meth:`gateway.trajectory.PointToPoint.summary`).
    reference: dict[str, float] | None = None

    @property
    def error_rad(self) -> np.ndarray:
        return self.trace.angle_rad - self.trace.reference_rad

    def tracking(self) -> dict[str, float | None]:
        """Where the error is and what the valve was asked: the ``tracking`` figures of
        ``gateway simulate``'s JSON and of ``gateway run``'s report.

        ``max_abs_error_rad`` over the run and ``..._after_startup_rad`` from
        :data:`STARTUP_S` on, with the time of the largest (s); the share of samples
        with the command at its limit, over the run and after the start-up; and the std
        of the command's sample-to-sample change (V), a measure of chatter. Samples
        without an angle (not in control) are left out.
        """
        t, e, u = self.trace.t_s, self.error_rad, self.trace.command_v
        ok = np.isfinite(e)
        t, e, u = t[ok], np.abs(e[ok]), u[ok]
        if not len(e):
            return {"max_abs_error_rad": None, "rms_error_rad": None}
        late = t >= STARTUP_S
        at_limit = np.abs(u) >= self.command_limit_v * (1.0 - 1e-6)
        i = int(np.argmax(e))
        return {
            "max_abs_error_rad": float(e[i]),
            "time_of_max_error_s": float(t[i]),
            "max_abs_error_after_startup_rad": float(e[late].max()) if late.any() else None,
            "rms_error_rad": float(np.sqrt(np.mean(e * e))),
            "max_abs_command_v": float(np.max(np.abs(u))),
            "command_at_limit_share": float(at_limit.mean()),
            "command_at_limit_share_after_startup":
                float(at_limit[late].mean()) if late.any() else None,
            "command_step_std_v": float(np.std(np.diff(u))) if len(u) > 2 else None,
        }

    def estimate_at(self, t_s: float) -> list[float]:
        i = min(int(np.searchsorted(self.trace.t_s, t_s - 1e-9)), len(self.trace.t_s) - 1)
        return [float(v) for v in self.trace.theta[i]]

    def summary(self) -> dict[str, Any]:
        """The JSON document of ``gateway simulate``."""
        truth = None if self.true_theta is None else \
            [self.true_theta.get(n) for n in PARAMETER_NAMES]
        return {
            "controller": self.controller,
            "sensing": self.sensing,
            "duration_s": self.duration_s,
            "tracking": self.tracking(),
            "parameters": {
                "names": list(PARAMETER_NAMES),
                "true": truth,
                "estimate_at_15s": self.estimate_at(15.0) if self.duration_s >= 15.0 else None,
                "estimate_final": [float(v) for v in self.trace.theta[-1]],
                "changes_detected": self.changes_detected,
                "changes_at_s": list(self.changes_at_s),
            },
            "reference": self.reference,
            "sensor_steps": self.sensor_steps,
            "first_sensor_step_s": self.first_sensor_step_s,
            "sensor_drifts": self.sensor_drifts,
            "first_sensor_drift_s": self.first_sensor_drift_s,
            "wall_time_s": self.wall_time_s,
        }


def changes_detected(ctrl: Any) -> int | None:
    """How many parameter changes a controller's estimator saw (None without one)."""
    est = getattr(ctrl, "estimator", None)
    return None if est is None else est.changes


class ChangeLog:
    """When a controller's estimator saw parameter changes (a payload, a load): the
    closed loop and the bus node ask after each sample, the report lists the times."""

    def __init__(self, ctrl: Any) -> None:
        self._est = getattr(ctrl, "estimator", None)
        self._seen = 0
        self.times_s: list[float] = []

    def new(self, t_s: float) -> bool:
        """Whether the estimator saw a change at the sample of time ``t_s`` (s)."""
        if self._est is None or self._est.changes <= self._seen:
            return False
        self._seen = self._est.changes
        self.times_s.append(round(float(t_s), 6))
        return True


def simulate(cfg: GatewayConfig, controller: str, plant: SimulatedPlant, duration_s: float,
             sensing: str = "", progress: Callable[[float], None] | None = None,
             reference: ReferenceSpec = None,
             setpoints: Sequence[tuple[float, float]] = ()) -> RunResult:
    """Run the closed loop for ``duration_s`` seconds of simulated time, following
    ``reference`` (:func:`gateway.trajectory.parse_reference`'s; None: the config's
    ``[trajectory]`` cycle).

    ``setpoints``: for a :class:`~gateway.trajectory.StreamSpec` reference (its timeout
    given), the setpoints a bus would bring, ``(t_s, value)`` in time order (rad, or
    rad/s for a velocity demand), each heard at the first sample at or after its time;
    a gap longer than the timeout is a lost source."""
    if controller not in CONTROLLERS:
        raise ConfigError(f"unknown controller {controller!r} (choose from "
                          f"{', '.join(CONTROLLERS)})")
    period = cfg.loop.period_s
    if not (math.isfinite(duration_s) and duration_s >= period):
        raise ConfigError(f"duration must be finite and at least one period ({period} s), "
                          f"got {duration_s}")
    if duration_s / period > MAX_SAMPLES:
        raise ConfigError(f"duration must be at most {MAX_SAMPLES * period:g} s at a "
                          f"{period * 1e3:g} ms period (the run's trace is kept in memory: "
                          f"{MAX_SAMPLES:.0e} samples), got {duration_s:g}")
    cycle = ControlCycle(cfg, controller, reference=reference)  # each sample's rule
    if len(setpoints) and cycle.stream is None:
        raise ConfigError("setpoints need a reference from the bus (a StreamSpec)")
    heard = iter(setpoints)
    news = next(heard, None)
    ctrl = cycle.controller
    changes = ChangeLog(ctrl)
    n = int(round(duration_s / period))
    t = np.arange(n) * period
    ref = np.empty(n)
    angle = np.empty(n)
    command = np.empty(n)
    theta = np.empty((n, len(PARAMETER_NAMES)))
    step_every = max(1, n // 100)
    first_step: float | None = None
    first_drift: float | None = None
    start = time.perf_counter()
    for k in range(n):
        while news is not None and news[0] <= t[k] + 1e-9:
            cycle.setpoint(float(t[k]), float(news[1]))
            news = next(heard, None)
        r = plant.read()
        out = cycle.step(Measurement(t[k], r.angle_rad, r.velocity_rad_s, r.pressure_a_pa,
                                     r.pressure_b_pa))  # no supply transmitter: nominal
        if out.sensed.stepped is not None and first_step is None:
            first_step = float(t[k])
        if cycle.pressure.new_drift() is not None and first_drift is None:
            first_drift = float(t[k])
        ref[k] = out.reference.angle_rad
        angle[k] = plant.true_angle_rad
        theta[k] = ctrl.theta
        changes.new(t[k])
        u = out.command_v
        cycle.sent(u)
        applied = plant.advance(u, period)
        cycle.applied(u if applied is None else applied)  # learn from what the valve got
        command[k] = u if applied is None else applied
        if progress is not None and k % step_every == 0:
            progress(k / n)
    wall = time.perf_counter() - start
    try:
        truth = plant.true_parameters()
    except (AttributeError, NotImplementedError):
        truth = None
    return RunResult(controller, sensing, duration_s, wall, truth,
                     Trace(t, ref, angle, command, theta), cfg.safety.command_limit_v,
                     changes_detected(ctrl), tuple(changes.times_s), cycle.pressure.steps,
                     first_step, reference=cycle.trajectory.summary(),
                     sensor_drifts=cycle.pressure.drifts, first_sensor_drift_s=first_drift)
