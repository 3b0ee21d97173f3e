"""Sensor models: what the encoder and pressure transmitters report of the true state.

``ideal``
    True angle, velocity and pressures at the sampling instants.
``realistic``
    20-bit absolute encoder (quantised angle, no velocity output) and 10 kPa rms white
    noise on each pressure. The controller must estimate velocity itself.
``dbc``
    noise-free, quantised exactly as the DBC's signals are (1e-6 rad, 1e-6 rad/s, 1 kPa,
    and 1 mV on the valve command): what crossing the CAN bus does to an ideal emulator,
    for comparing the two.

Noise is drawn from a seeded :class:`numpy.random.Generator`, so runs are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import Plant
from .params import ConfigError, PlantParams, load_params


@dataclass(frozen=True)
class SensingModel:
    """Quantisation and noise of the sensors; zero means none."""

    name: str
    angle_quantum_rad: float
    pressure_noise_rms_pa: float
    pressure_quantum_pa: float
    reports_velocity: bool
    velocity_quantum_rad_s: float = 0.0
    command_quantum_v: float = 0.0  # resolution of the valve command on its way in


SENSING = {
    "ideal": SensingModel("ideal", 0.0, 0.0, 0.0, True),
    "realistic": SensingModel("realistic", 2 * math.pi / 2**20, 1.0e4, 0.0, False),
    "dbc": SensingModel("dbc", 1e-6, 0.0, 1000.0, True, 1e-6, 1e-3),
}


@dataclass(frozen=True)
class SensorReading:
    """One sample of the plant's sensors; ``velocity_rad_s`` is None when not sensed."""

    t_s: float
    angle_rad: float
    velocity_rad_s: float | None
    pressure_a_pa: float
    pressure_b_pa: float


def _quantise(x: float, quantum: float) -> float:
    return x if quantum <= 0.0 else round(x / quantum) * quantum


class SensedPlant:
    """The plant seen through its sensors: ``read()`` a sample, ``advance(u, dt)`` it.

    This is what the gateway's ``simulate`` command drives in place of a CAN bus.
    """

    def __init__(self, params: PlantParams, sensing: SensingModel, seed: int = 0) -> None:
        self.params = params
        self.sensing = sensing
        self.plant = Plant.at_rest(params)
        self._rng = np.random.default_rng(seed)

    def read(self) -> SensorReading:
        s, x = self.sensing, self.plant.x
        p1, p2 = float(x[2]), float(x[3])
        if s.pressure_noise_rms_pa > 0.0:
            n1, n2 = self._rng.normal(0.0, s.pressure_noise_rms_pa, 2)
            p1, p2 = p1 + n1, p2 + n2
        return SensorReading(
            t_s=self.plant.t_s,
            angle_rad=_quantise(float(x[0]), s.angle_quantum_rad),
            velocity_rad_s=_quantise(float(x[1]), s.velocity_quantum_rad_s)
            if s.reports_velocity else None,
            pressure_a_pa=_quantise(p1, s.pressure_quantum_pa),
            pressure_b_pa=_quantise(p2, s.pressure_quantum_pa),
        )

    def advance(self, u_v: float, dt_s: float) -> float:
        """Hold ``u_v`` (V) for ``dt_s`` (s); return the command the valve got (V), after
        the resolution of its input."""
        u = _quantise(u_v, self.sensing.command_quantum_v)
        self.plant.advance(u, dt_s)
        return u

    @property
    def true_angle_rad(self) -> float:
        return self.plant.angle_rad

    def true_parameters(self) -> dict[str, float]:
        return self.params.true_parameters()


def make_plant(sensing: str = "ideal", seed: int = 0, params: str | None = None) -> SensedPlant:
    """Factory used by ``gateway simulate --plant plant_emulator.sensors:make_plant``.

    Parameters
    ----------
    sensing : {"ideal", "realistic", "dbc"}
    seed : int
        Seed of the sensor noise.
    params : str, optional
        Parameter file or preset name; default preset when omitted.
    """
    if sensing not in SENSING:
        raise ConfigError(f"unknown sensing model {sensing!r} (choose from {', '.join(SENSING)})")
    return SensedPlant(load_params(params or "default"), SENSING[sensing], seed)
