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

A :class:`SensedPlant` may follow a :class:`~plant_emulator.faults.ParameterSchedule`
(the ``payload`` and ``load_torque`` entries of a fault scenario): the overrides in force
at the plant's sample time ``t_k`` hold over ``[t_k, t_k + dt)``, the state carries on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from .dynamics import Plant, equilibrium
from .faults import ParameterSchedule, Scenario, load_scenario
from .params import ConfigError, PlantParams, load_params, params_from_dict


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


def override_params(params: PlantParams, overrides: Mapping[str, float | bool],
                    source: str = "plant overrides") -> PlantParams:
    """``params`` with some values replaced, validated as a parameter file is.

    Parameters
    ----------
    params : PlantParams
        The plant to start from.
    overrides : mapping
        Dotted plant key (``"section.name"``, e.g. ``"boom.tip_mass_kg"``) -> value, in
        the key's unit; ``true``/``false`` for a switch such as ``"valve.spool_dynamics"``.
    source : str
        What to name in an error message.

    Returns
    -------
    PlantParams
        A new, validated plant; ``params`` itself when ``overrides`` is empty.

    Raises
    ------
    ConfigError
        One line naming an unknown key, or a value out of range or of the wrong type.
    """
    if not overrides:
        return params
    data = asdict(params)
    for key, value in overrides.items():
        section, dot, name = str(key).partition(".")
        if not dot or section not in data:
            raise ConfigError(f"{source}: unknown plant parameter {key!r} (expected "
                              f"section.name, sections: {', '.join(data)})")
        if name not in data[section]:
            raise ConfigError(f"{source}: unknown plant parameter {key!r} ([{section}] has "
                              f"{', '.join(data[section])})")
        data[section][name] = value
    return params_from_dict(data, source)


class SensedPlant:
    """The plant seen through its sensors: ``read()`` a sample, ``advance(u, dt)`` it.

    This is what the gateway's ``simulate`` command drives in place of a CAN bus, and
    what the bus emulator wraps.

    Parameters
    ----------
    params : PlantParams
        The plant when no scheduled change is in force (its file's values).
    sensing : SensingModel
        Quantisation and noise of the sensors.
    seed : int
        Seed of the sensor noise.
    schedule : ParameterSchedule, optional
        Scheduled parameter changes; the plant starts at rest with the ones in force at
        ``t = 0``.
    """

    def __init__(self, params: PlantParams, sensing: SensingModel, seed: int = 0,
                 schedule: ParameterSchedule | None = None) -> None:
        #: The plant without scheduled changes; ``params`` is the plant in force now.
        self.base_params = params
        self.sensing = sensing
        self.schedule = schedule or ParameterSchedule()
        self._in_force: dict[str, float] = self.schedule.overrides_at(0.0)
        self.params = override_params(params, self._in_force, "parameter schedule at 0 s")
        self.plant = Plant.at_rest(self.params)
        self._rng = np.random.default_rng(seed)

    def follow(self, schedule: ParameterSchedule) -> None:
        """Follow ``schedule`` from now on (the bus emulator hands its scenario's on).

        A plant that has not moved yet is put at rest under the changes in force at
        ``t = 0``.

        Raises
        ------
        ConfigError
            When the plant already follows a different, non-empty schedule.
        """
        if self.schedule and schedule != self.schedule:
            raise ConfigError("the plant already follows a different parameter schedule")
        self.schedule = schedule
        if self._follow_schedule() and self.plant.t_s == 0.0:
            self.plant.x = equilibrium(self.params)

    def _follow_schedule(self) -> bool:
        """Apply the overrides in force at the plant's time; return whether they changed."""
        if not self.schedule and not self._in_force:
            return False
        t_s = self.plant.t_s
        overrides = self.schedule.overrides_at(t_s)
        if overrides == self._in_force:
            return False
        self.params = override_params(self.base_params, overrides,
                                      f"parameter schedule at {t_s:.6g} s")
        self.plant.set_params(self.params)
        self._in_force = overrides
        return True

    @property
    def overrides_in_force(self) -> dict[str, float]:
        """The scheduled overrides in force now: dotted plant key -> value."""
        return dict(self._in_force)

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
        the resolution of its input.

        The parameters over the interval are those scheduled for its start; on return
        the ones scheduled for its end are in force (``true_parameters()`` says so).
        """
        u = _quantise(u_v, self.sensing.command_quantum_v)
        self._follow_schedule()
        self.plant.advance(u, dt_s)
        self._follow_schedule()
        return u

    @property
    def true_angle_rad(self) -> float:
        return self.plant.angle_rad

    def true_parameters(self) -> dict[str, float]:
        """The paper's parameters of the plant in force now (see ``PlantParams``)."""
        return self.params.true_parameters()


def make_plant(sensing: str = "ideal", seed: int = 0, params: str | None = None,
               overrides: Mapping[str, float | bool] | None = None,
               scenario: str | Path | Scenario | None = None) -> SensedPlant:
    """Factory used by ``gateway simulate --plant plant_emulator.sensors:make_plant``.

    Parameters
    ----------
    sensing : {"ideal", "realistic", "dbc"}
    seed : int
        Seed of the sensor noise.
    params : str, optional
        Parameter file or preset name; default preset when omitted.
    overrides : mapping, optional
        Dotted plant key -> value applied to the loaded parameters, e.g.
        ``{"boom.tip_mass_kg": 1.58, "valve.spool_dynamics": True}``; see
        :func:`override_params`. A scheduled change that ends goes back to these values.
    scenario : str, Path or Scenario, optional
        Fault scenario TOML (or one already loaded) whose ``payload`` and
        ``load_torque`` entries the plant follows; its other faults are the bus
        emulator's and are ignored here.

    Raises
    ------
    ConfigError
        For an unknown sensing model, plant key or bad scenario.
    """
    if sensing not in SENSING:
        raise ConfigError(f"unknown sensing model {sensing!r} (choose from {', '.join(SENSING)})")
    base = override_params(load_params(params or "default"), overrides or {})
    if scenario is None:
        schedule = None
    else:
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        schedule = ParameterSchedule.from_scenario(scenario)
    return SensedPlant(base, SENSING[sensing], seed, schedule)
