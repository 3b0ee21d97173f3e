"""From sensor samples to the state the controller uses.

A :class:`Measurement` is what one sample of the sensors says (angle, optional velocity,
pressures, optional supply pressure). :class:`StateObserver` turns it into a :class:`~gateway.controller.StateEstimate`:
it passes a sensed velocity through, and otherwise estimates velocity from the angle
with a model-aided alpha-beta observer, so the controller never needs the plant's true
state.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np

from .controller import StateEstimate


class Measurement(NamedTuple):
    """One complete sensor sample, as the loop has it.

    ``t_s`` is the sample's time (s: its index times the period), ``velocity_rad_s`` None
    when the encoder does not report it, ``pressure_supply_pa`` None where no supply
    transmitter reports it (the nominal supply holds), ``steps`` the periods since the
    last sample (1; more after samples lost on the bus).

    A named tuple: immutable as a frozen dataclass is, and built in a third of the time
    (one per sample, on the loop's critical path).
    """

    t_s: float
    angle_rad: float
    velocity_rad_s: float | None
    pressure_a_pa: float
    pressure_b_pa: float
    pressure_supply_pa: float | None = None
    steps: int = 1


class StateObserver:
    """Velocity from a quantised angle: predict with the model, correct with the encoder.

    State ``[q, v, b]``: angle (rad), velocity (rad/s) and the bias of the model's
    acceleration (rad/s^2). Prediction over one period ``T`` uses the acceleration ``a``
    that the controller's model gave for the previous sample, its mean over the period
    under the model's damping, so that the model's stiff friction near rest cannot make
    the step unstable at slow loops (:func:`gateway.controller.predicted_accel`)::

        q- = q + T v + T^2 (a + b) / 2,   v- = v + T (a + b),   b- = b
        e  = q_meas - q-,                 x  = x- + K e

    ``K`` places all three poles of the prediction error at ``p = exp(-2 pi f_o T)``
    (Ackermann's formula) for observer bandwidth ``f_o`` (Hz). The bias state makes a
    constant model error cost no steady velocity error; without it the error would be
    ``T delta (alpha/beta - 1/2)``, about 7.5e-3 rad/s per rad/s^2 at 40 Hz.
    When the encoder reports velocity it is passed through and the observer tracks it.
    """

    def __init__(self, bandwidth_hz: float, period_s: float) -> None:
        t = period_s
        p = math.exp(-2.0 * math.pi * bandwidth_hz * t)
        f = np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
        h = np.array([[1.0, 0.0, 0.0]])
        # Error of the filtered estimate: e+ = (I - K H) F e. Ackermann on (F, H F).
        obs = np.vstack([h @ f, h @ f @ f, h @ f @ f @ f])
        char = np.linalg.matrix_power(f - p * np.eye(3), 3)
        self.gain = tuple(float(g) for g in char @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0])))
        self.period_s = t
        self._x: tuple[float, float, float] | None = None

    def reset(self) -> None:
        """Start again from the next sample (after a long gap in the samples)."""
        self._x = None

    def predict(self, model_accel_rad_s2: float) -> None:
        """Advance one period without a measurement (a sample lost on the bus)."""
        if self._x is not None:
            t = self.period_s
            q, v, b = self._x
            acc = model_accel_rad_s2 + b
            self._x = (q + t * v + 0.5 * t * t * acc, v + t * acc, b)

    def update(self, m: Measurement, model_accel_rad_s2: float) -> StateEstimate:
        """Estimate the state at the sample ``m``, given the last model acceleration."""
        if self._x is None or m.velocity_rad_s is not None:
            v = 0.0 if m.velocity_rad_s is None else m.velocity_rad_s
            self._x = (m.angle_rad, v, 0.0)
        else:
            t = self.period_s
            q, v, b = self._x
            acc = model_accel_rad_s2 + b
            q_pred = q + t * v + 0.5 * t * t * acc
            v_pred = v + t * acc
            e = m.angle_rad - q_pred
            k0, k1, k2 = self.gain
            self._x = (q_pred + k0 * e, v_pred + k1 * e, b + k2 * e)
        return StateEstimate(m.angle_rad, self._x[1], m.pressure_a_pa, m.pressure_b_pa)


def _interpolate(a: StateEstimate, b: StateEstimate, f: float) -> StateEstimate:
    """The state a fraction ``f`` of the way from ``a`` to ``b``."""
    return StateEstimate(a.angle_rad + f * (b.angle_rad - a.angle_rad),
                         a.velocity_rad_s + f * (b.velocity_rad_s - a.velocity_rad_s),
                         a.pressure_a_pa + f * (b.pressure_a_pa - a.pressure_a_pa),
                         a.pressure_b_pa + f * (b.pressure_b_pa - a.pressure_b_pa))


class Learner(Protocol):
    def observe(self, x: StateEstimate) -> None: ...

    def restart(self) -> None: ...


class SampleFeed:
    """The observer and the estimator's filters across samples lost on the bus.

    Shared by the online loop and the offline replay of a log, so that both treat a
    gap alike: up to ``max_gap`` periods since the last sample, the observer predicts
    over the lost ones and the estimator's filters are fed states interpolated between
    the last sample and this one; after a longer gap both start again.
    """

    def __init__(self, observer: StateObserver, learner: Learner, max_gap: int) -> None:
        self.observer = observer
        self.learner = learner
        self.max_gap = max_gap
        self._x: StateEstimate | None = None

    def state(self, m: Measurement, steps: int, model_accel_rad_s2: float) -> StateEstimate:
        """The state at sample ``m``, ``steps`` periods after the last one."""
        if steps > self.max_gap:
            self.observer.reset()
            self.learner.restart()
            x = self.observer.update(m, model_accel_rad_s2)
        else:
            for _ in range(steps - 1):
                self.observer.predict(model_accel_rad_s2)
            x = self.observer.update(m, model_accel_rad_s2)
            if self._x is not None:
                for j in range(1, steps):
                    self.learner.observe(_interpolate(self._x, x, j / steps))
        self._x = x
        return x

    def corrected(self, pressure_a_pa: float, pressure_b_pa: float) -> StateEstimate:
        """The last state with its chamber pressures (Pa) replaced: a reading's step
        taken out (:class:`gateway.supervision.PressureSteps`)."""
        self._x = self._x._replace(pressure_a_pa=pressure_a_pa, pressure_b_pa=pressure_b_pa)
        return self._x
