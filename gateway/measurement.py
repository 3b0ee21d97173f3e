"""From sensor samples to the state the controller uses.

A :class:`Measurement` is what one sample of the sensors says (angle, optional velocity,
pressures). :class:`StateObserver` turns it into a :class:`~gateway.controller.StateEstimate`:
it passes a sensed velocity through, and otherwise estimates velocity from the angle
with a model-aided alpha-beta observer, so the controller never needs the plant's true
state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .controller import StateEstimate


@dataclass(frozen=True)
class Measurement:
    """One sensor sample; ``velocity_rad_s`` is None when the encoder does not report it."""

    t_s: float
    angle_rad: float
    velocity_rad_s: float | None
    pressure_a_pa: float
    pressure_b_pa: float


class StateObserver:
    """Velocity from a quantised angle: predict with the model, correct with the encoder.

    Prediction over one period ``T`` uses the acceleration the controller's model gave
    for the previous sample, ``a``::

        q- = q + T v + T^2 a / 2,   v- = v + T a,   e = q_meas - q-
        q  = q- + alpha e,          v  = v- + (beta / T) e

    ``alpha = 1 - p^2``, ``beta = (1 - p)^2`` place both error poles at
    ``p = exp(-2 pi f_o T)`` for observer bandwidth ``f_o`` (Hz). A constant model error
    in ``a`` leaves no velocity bias in steady state.
    """

    def __init__(self, bandwidth_hz: float, period_s: float) -> None:
        p = math.exp(-2.0 * math.pi * bandwidth_hz * period_s)
        self.alpha = 1.0 - p * p
        self.beta = (1.0 - p) ** 2
        self.period_s = period_s
        self._q: float | None = None
        self._v = 0.0

    def update(self, m: Measurement, model_accel_rad_s2: float) -> StateEstimate:
        """Estimate the state at the sample ``m``, given the last model acceleration."""
        if m.velocity_rad_s is not None:
            v = m.velocity_rad_s
        elif self._q is None:
            self._q, v = m.angle_rad, 0.0
        else:
            t, a = self.period_s, model_accel_rad_s2
            q_pred = self._q + t * self._v + 0.5 * t * t * a
            v_pred = self._v + t * a
            e = m.angle_rad - q_pred
            self._q = q_pred + self.alpha * e
            v = v_pred + self.beta / t * e
        self._v = v
        return StateEstimate(m.angle_rad, v, m.pressure_a_pa, m.pressure_b_pa)
