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

Given a whole fault scenario (``faults``, what ``gateway simulate --faults`` hands the
plant factory) it also applies, through the bus emulator's
:class:`~plant_emulator.faults.FaultInjector` (one rule for both), what can happen
without frames, at its sample time ``t_k`` (so a fault over ``[start_s, end_s)`` hits
exactly the samples a lockstep bus run hits): the sensor faults (``stuck``, ``offset``,
``noise``, ``out_of_range``) to what :meth:`SensedPlant.read` returns, ``stuck_spool``
and ``ignore_commands`` to what the valve holds over ``[t_k, t_k + dt)`` (commands
ignored: the last one taken, and null after :data:`NULL_AFTER_PERIODS` periods, as the
emulator's valve does) and ``supply_drop`` to the plant's supply pressure. The faults
about frames (:data:`BUS_ONLY_KINDS`) and sensor faults on ``supply`` (a simulated
plant reports no supply pressure) are refused: they need a bus.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .dynamics import Plant, equilibrium
from .faults import (FRAME_KINDS, SENSOR_KINDS, FaultEvent, FaultInjector, ParameterSchedule,
                     Scenario, load_scenario, parse_fault)
from .params import ConfigError, PlantParams, load_params, params_from_dict

#: Fault kinds that act on frames: without a bus (``gateway simulate``) they cannot happen.
BUS_ONLY_KINDS = FRAME_KINDS + ("unknown_frame", "address_claim")
#: Periods of commands ignored after which the valve returns to null by itself: the bus
#: emulator's default (``plant-emulator run --null-after``).
NULL_AFTER_PERIODS = 10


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


def _no_frames(frame_id: int, data: bytes, counter: int) -> bytes:
    """The fault injector's frame signer, for a plant without frames: never called."""
    raise RuntimeError("a simulated plant has no frames to sign")


def simulated_faults(scenario: Scenario, source: str = "fault scenario") -> Scenario:
    """``scenario`` itself when every fault in it can happen without a bus.

    Parameters
    ----------
    scenario : Scenario
        The faults, as :func:`~plant_emulator.faults.load_scenario` read them.
    source : str
        What to name in an error message: the scenario's file.

    Returns
    -------
    Scenario
        ``scenario``, unchanged.

    Raises
    ------
    ConfigError
        One line naming the file and the fault, for a fault about frames
        (:data:`BUS_ONLY_KINDS`) or a sensor fault on ``supply``: they need a bus.
    """
    for i, f in enumerate(scenario.faults):
        if f.kind in BUS_ONLY_KINDS:
            why = "acts on frames"
        elif f.kind in SENSOR_KINDS and f.target == "supply":
            why = "acts on the supply transmitter, which a simulated plant has not"
        else:
            continue
        raise ConfigError(f"{source}: fault[{i}] {f.label} {why}: it needs a bus "
                          f"(plant-emulator run --faults {source}, with gateway run); "
                          f"without one only {', '.join(SENSOR_KINDS)}, stuck_spool, "
                          f"ignore_commands, supply_drop, payload and load_torque apply")
    return scenario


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
    faults : Scenario, optional
        A whole fault scenario to apply in simulated time (no bus): its sensor, valve and
        supply faults, and its ``payload`` and ``load_torque`` entries as the schedule
        (give ``schedule`` too only if it is the same). Noise faults draw from the
        scenario's ``seed``, as the emulator's do. Not for a plant the bus emulator
        wraps: the emulator applies its scenario itself.
    null_after_periods : int
        Periods of ignored commands after which the valve returns to null.

    Raises
    ------
    ConfigError
        For faults that need a bus (see :func:`simulated_faults`), or a ``schedule``
        other than the ``faults``' own.
    """

    def __init__(self, params: PlantParams, sensing: SensingModel, seed: int = 0,
                 schedule: ParameterSchedule | None = None, faults: Scenario | None = None,
                 null_after_periods: int = NULL_AFTER_PERIODS) -> None:
        if faults is not None:
            own = ParameterSchedule.from_scenario(simulated_faults(faults))
            if schedule is not None and schedule != own:
                raise ConfigError("give the plant a parameter schedule or a fault scenario "
                                  "(whose payload and load_torque entries are its schedule), "
                                  "not both")
            schedule = own
        #: The plant without scheduled changes; ``params`` is the plant in force now.
        self.base_params = params
        self.sensing = sensing
        self.schedule = schedule or ParameterSchedule()
        self._in_force: dict[str, float] = self.schedule.overrides_at(0.0)
        self.params = override_params(params, self._in_force, "parameter schedule at 0 s")
        self.plant = Plant.at_rest(self.params)
        self._rng = np.random.default_rng(seed)
        # The faults applied here (None: none, or the bus emulator's business).
        self._injector = None if faults is None else FaultInjector(faults, {}, _no_frames)
        self.null_after_periods = null_after_periods
        self._supply_nominal_pa = self.params.supply.supply_pressure_pa
        self._k = 0  # sample index: intervals advanced
        self._begun = -1  # the sample whose faults are switched
        self._accepted_v = 0.0  # the last command the valve took (V)
        self._ignored_periods = 0
        #: What the valve held over the last interval (V): the command taken, or a stuck
        #: spool's value, or an older command while commands are ignored.
        self.valve_v = 0.0
        #: The faults' starts and ends, at the sample they happened.
        self.fault_events: list[FaultEvent] = []
        self._samples_in_force: Counter = Counter()

    def follow(self, schedule: ParameterSchedule) -> None:
        """Follow ``schedule`` from now on (the bus emulator hands its scenario's on).

        A plant that has not moved yet is put at rest under the changes in force at
        ``t = 0``.

        Raises
        ------
        ConfigError
            When the plant already follows a different, non-empty schedule, or applies a
            fault scenario itself (made with ``faults``).
        """
        if self._injector is not None:
            raise ConfigError("this plant applies its fault scenario itself (made with "
                              "faults=); for the bus emulator make it with scenario=")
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

    def _begin_sample(self) -> FaultInjector | None:
        """Switch the faults for this sample once (as the emulator at its period's
        start), set the supply they say; return the injector (None without faults)."""
        inj = self._injector
        if inj is None or self._begun == self._k:
            return inj
        self._begun = self._k
        self.fault_events.extend(inj.begin_period(self._k, self.plant.t_s))
        self._samples_in_force.update(f.label for f in inj.in_force())
        ps_pa = inj.supply_pressure_pa(self._supply_nominal_pa)
        if ps_pa != self.plant.supply_pressure_pa:
            self.plant.supply_pressure_pa = ps_pa
        return inj

    @property
    def overrides_in_force(self) -> dict[str, float]:
        """The scheduled overrides in force now: dotted plant key -> value."""
        return dict(self._in_force)

    @property
    def faults_injected(self) -> dict[str, int]:
        """Per fault (``kind:target``), the samples it was in force for so far; empty
        without a fault scenario."""
        return dict(self._samples_in_force)

    def read(self) -> SensorReading:
        """The sensors' sample at the plant's time, with the sensor faults in force.

        Returns
        -------
        SensorReading
            Quantised and noisy as the sensing model says, then faulty as the bus
            emulator's frames would be (``velocity_rad_s`` None when not sensed: a
            velocity fault then changes nothing).
        """
        inj = self._begin_sample()
        s, x = self.sensing, self.plant.x
        p1, p2 = float(x[2]), float(x[3])
        if s.pressure_noise_rms_pa > 0.0:
            n1, n2 = self._rng.normal(0.0, s.pressure_noise_rms_pa, 2)
            p1, p2 = p1 + n1, p2 + n2
        angle = _quantise(float(x[0]), s.angle_quantum_rad)
        vel = _quantise(float(x[1]), s.velocity_quantum_rad_s) if s.reports_velocity else None
        pa, pb = _quantise(p1, s.pressure_quantum_pa), _quantise(p2, s.pressure_quantum_pa)
        if inj is not None:  # in the emulator's order (the noise faults' draws)
            vel = None if vel is None else inj.sensor("velocity", vel)
            angle = inj.sensor("angle", angle)
            pa, pb = inj.sensor("pressure_a", pa), inj.sensor("pressure_b", pb)
        return SensorReading(t_s=self.plant.t_s, angle_rad=angle, velocity_rad_s=vel,
                             pressure_a_pa=pa, pressure_b_pa=pb)

    def _valve_holds_v(self, u_v: float, inj: FaultInjector) -> float:
        """What the valve holds this interval (V) given the command it received."""
        if inj.commands_ignored():
            self._ignored_periods += 1
            if self._ignored_periods >= self.null_after_periods:
                self._accepted_v = 0.0
        else:
            self._ignored_periods = 0
            self._accepted_v = u_v
        stuck_v = inj.stuck_spool_v()
        return self._accepted_v if stuck_v is None else stuck_v

    def advance(self, u_v: float, dt_s: float) -> float:
        """Hold ``u_v`` (V) for ``dt_s`` (s); return the command the valve got (V), after
        the resolution of its input.

        The parameters over the interval are those scheduled for its start; on return
        the ones scheduled for its end are in force (``true_parameters()`` says so).
        A stuck spool or ignored commands (the faults in force at the interval's start)
        change what the valve holds (:attr:`valve_v`), not the command returned: a
        gateway on a bus is not told either.
        """
        u = _quantise(u_v, self.sensing.command_quantum_v)
        inj = self._begin_sample()
        self.valve_v = u if inj is None else self._valve_holds_v(u, inj)
        self._follow_schedule()
        self.plant.advance(self.valve_v, dt_s)
        self._follow_schedule()
        self._k += 1
        return u

    @property
    def true_angle_rad(self) -> float:
        return self.plant.angle_rad

    def true_parameters(self) -> dict[str, float]:
        """The paper's parameters of the plant in force now (see ``PlantParams``)."""
        return self.params.true_parameters()


def _scenario(value: str | Path | Scenario | Sequence[str]) -> tuple[Scenario, str]:
    """A scenario and the name an error gives it: its file, if it came from one; a list
    of faults in ``--fault``'s form (``payload@7-14,value=1.58``) is one too."""
    if isinstance(value, Scenario):
        return value, "fault scenario"
    if isinstance(value, (list, tuple)):
        return Scenario(tuple(parse_fault(text) for text in value)), "faults"
    return load_scenario(value), str(value)


def make_plant(sensing: str = "ideal", seed: int = 0, params: str | None = None,
               overrides: Mapping[str, float | bool] | None = None,
               scenario: str | Path | Scenario | Sequence[str] | None = None,
               faults: str | Path | Scenario | Sequence[str] | None = None) -> SensedPlant:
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
    scenario : str, Path, Scenario or list of str, optional
        Fault scenario TOML (or one already loaded, or faults in ``--fault``'s form:
        ``["payload@7-14,value=1.58"]``, as ``gateway sweep``'s ``scenario.faults``
        gives them) whose ``payload`` and ``load_torque`` entries the plant follows; its other faults are the bus
        emulator's and are ignored here (the plant a bus emulator wraps).
    faults : str, Path, Scenario or list of str, optional
        Fault scenario TOML (or one already loaded, or faults as ``scenario``) applied whole in simulated time
        (``gateway simulate --faults``): sensor, valve and supply faults and the
        scheduled changes; see :class:`SensedPlant`. Not with ``scenario``.

    Raises
    ------
    ConfigError
        For an unknown sensing model, plant key or bad scenario; for ``faults`` that
        need a bus (frame faults, ``unknown_frame``, ``address_claim``, sensor faults
        on ``supply``), one line naming the file and the fault.
    """
    if sensing not in SENSING:
        raise ConfigError(f"unknown sensing model {sensing!r} (choose from {', '.join(SENSING)})")
    if scenario is not None and faults is not None:
        raise ConfigError("give the plant scenario (its payload and load_torque, for the bus "
                          "emulator) or faults (the whole scenario, in simulated time), not both")
    base = override_params(load_params(params or "default"), overrides or {})
    schedule = None
    if scenario is not None:
        schedule = ParameterSchedule.from_scenario(_scenario(scenario)[0])
    simulated = None
    if faults is not None:
        simulated = simulated_faults(*_scenario(faults))
    return SensedPlant(base, SENSING[sensing], seed, schedule, faults=simulated)
