"""Plant parameters: the physical boom, cylinder, valve and oil, loaded from TOML.

Every quantity is SI and carries its unit in its name. A parameter file must give
every key of every section (no silent defaults); unknown keys and out-of-range values
are errors that name the key. The shipped presets live in ``plant_emulator/presets``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from hydraulic_hil_dbc import HilError, toml_tables

PRESET_DIR = Path(__file__).with_name("presets")
GRAVITY_M_S2 = 9.80665


class PlantEmulatorError(HilError):
    """Base class of every error the plant emulator raises on purpose (under the
    project's :class:`hydraulic_hil_dbc.HilError`)."""


class ConfigError(PlantEmulatorError, ValueError):
    """A parameter file or value is missing, unknown or out of range."""


_field = toml_tables.key


@dataclass(frozen=True)
class Boom:
    """Uniform boom with a point mass at its tip, pivoting in a vertical plane."""

    length_m: float = _field()
    mass_kg: float = _field()
    tip_mass_kg: float = _field(">= 0")


@dataclass(frozen=True)
class Linkage:
    """Triangle pivot - cylinder base - rod eye: ``Lc(q)^2 = a^2 + b^2 - 2ab cos(q + phi0)``."""

    a_m: float = _field()
    b_m: float = _field()
    phi0_rad: float = _field("finite")
    stroke_m: float = _field()


@dataclass(frozen=True)
class Cylinder:
    """Single-rod cylinder; chamber A is the piston side, B the rod side."""

    bore_m: float = _field()
    rod_m: float = _field()
    dead_volume_a_m3: float = _field()
    dead_volume_b_m3: float = _field()
    leakage_m3_s_pa: float = _field(">= 0")


@dataclass(frozen=True)
class Supply:
    """Constant-pressure supply and tank."""

    supply_pressure_pa: float = _field()
    tank_pressure_pa: float = _field(">= 0")
    bulk_modulus_pa: float = _field()


@dataclass(frozen=True)
class Valve:
    """Critically centred 4/3 proportional valve, symmetric orifices."""

    flow_gain_m3_s_v_sqrtpa: float = _field()
    command_limit_v: float = _field()
    transition_pressure_pa: float = _field()
    spool_dynamics: bool = _field("bool")
    spool_natural_frequency_hz: float = _field()
    spool_damping: float = _field()


@dataclass(frozen=True)
class Friction:
    """Viscous plus smooth Coulomb friction at the joint: ``Bf q' + f tanh(q'/eps)``."""

    viscous_nm_s_rad: float = _field(">= 0")
    coulomb_nm: float = _field(">= 0")
    smoothing_rad_s: float = _field()


@dataclass(frozen=True)
class Disturbance:
    """Constant disturbances of paper eqs. (1) and (3): ``d1``, ``d21``, ``d22``."""

    torque_nm: float = _field("finite")
    flow_a_m3_s: float = _field("finite")
    flow_b_m3_s: float = _field("finite")


@dataclass(frozen=True)
class Initial:
    """Initial joint angle; the plant starts at rest in static equilibrium there."""

    angle_rad: float = _field("finite")


@dataclass(frozen=True)
class Integrator:
    """Fixed-step RK4; the valve command is held over each call to ``advance``."""

    substep_s: float = _field()


@dataclass(frozen=True)
class PlantParams:
    """All plant parameters. Derived quantities are properties, in SI units."""

    boom: Boom
    linkage: Linkage
    cylinder: Cylinder
    supply: Supply
    valve: Valve
    friction: Friction
    disturbance: Disturbance
    initial: Initial
    integrator: Integrator

    # -- derived quantities -------------------------------------------------------
    @property
    def inertia_kg_m2(self) -> float:
        """Moment of inertia about the pivot, ``m L^2 / 3 + m_tip L^2``."""
        b = self.boom
        return b.mass_kg * b.length_m**2 / 3.0 + b.tip_mass_kg * b.length_m**2

    @property
    def gravity_torque_nm(self) -> float:
        """Amplitude ``G0`` of the gravity torque ``G(q) = G0 cos(q)``."""
        b = self.boom
        return GRAVITY_M_S2 * (b.mass_kg * b.length_m / 2.0 + b.tip_mass_kg * b.length_m)

    @property
    def area_a_m2(self) -> float:
        return math.pi / 4.0 * self.cylinder.bore_m**2

    @property
    def area_b_m2(self) -> float:
        c = self.cylinder
        return math.pi / 4.0 * (c.bore_m**2 - c.rod_m**2)

    @property
    def angle_limits_rad(self) -> tuple[float, float]:
        """End stops: fully retracted at ``q = 0``, fully extended at ``stroke_m``."""
        lk = self.linkage
        lc0 = math.sqrt(lk.a_m**2 + lk.b_m**2 - 2 * lk.a_m * lk.b_m * math.cos(lk.phi0_rad))
        lc_max = lc0 + lk.stroke_m
        cos_arg = (lk.a_m**2 + lk.b_m**2 - lc_max**2) / (2 * lk.a_m * lk.b_m)
        return 0.0, math.acos(max(-1.0, min(1.0, cos_arg))) - lk.phi0_rad  # validated on load

    def true_parameters(self) -> dict[str, float]:
        """The gateway's parameter vector ``[I, f, Bf, d1n, G0, 1/beta, d21n, d22n]`` of this
        plant: the paper's, with the gravity torque amplitude ``G0`` (N m)."""
        return {
            "I": self.inertia_kg_m2,
            "f": self.friction.coulomb_nm,
            "Bf": self.friction.viscous_nm_s_rad,
            "d1n": self.disturbance.torque_nm,
            "G0": self.gravity_torque_nm,
            "inv_beta": 1.0 / self.supply.bulk_modulus_pa,
            "d21n": self.disturbance.flow_a_m3_s,
            "d22n": self.disturbance.flow_b_m3_s,
        }


def params_from_dict(data: dict[str, Any], source: str = "<params>") -> PlantParams:
    """Build and validate :class:`PlantParams` from a parsed TOML document."""
    classes = {f.name: globals()[f.name.capitalize()] for f in fields(PlantParams)}
    p = PlantParams(**toml_tables.sections(PlantParams, data, source, ConfigError, classes))
    _check_consistency(p, source)
    return p


def _check_consistency(p: PlantParams, source: str) -> None:
    def fail(msg: str) -> None:
        raise ConfigError(f"{source}: {msg}")

    if p.supply.supply_pressure_pa <= p.supply.tank_pressure_pa:
        fail("[supply] supply_pressure_pa must exceed tank_pressure_pa")
    if p.cylinder.rod_m >= p.cylinder.bore_m:
        fail("[cylinder] rod_m must be smaller than bore_m")
    lk = p.linkage
    if not 0.0 < lk.phi0_rad < math.pi:
        fail("[linkage] phi0_rad must lie in (0, pi): the rod is fully retracted at q = 0")
    lc0 = math.sqrt(lk.a_m**2 + lk.b_m**2 - 2 * lk.a_m * lk.b_m * math.cos(lk.phi0_rad))
    if lc0 + lk.stroke_m >= lk.a_m + lk.b_m:
        fail("[linkage] stroke_m exceeds what the linkage triangle allows "
             f"(at most {lk.a_m + lk.b_m - lc0:.4g} m)")
    lo, hi = p.angle_limits_rad
    if hi + lk.phi0_rad > math.pi - 0.05:
        fail("[linkage] stroke_m brings the linkage within 0.05 rad of its dead point")
    if not lo <= p.initial.angle_rad <= hi:
        fail(f"[initial] angle_rad must lie between the end stops {lo:.3f} and {hi:.3f} rad")
    stroke_b = p.area_b_m2 * lk.stroke_m
    if p.cylinder.dead_volume_b_m3 <= stroke_b:
        fail("[cylinder] dead_volume_b_m3 is too small: chamber B would vanish at full stroke")
    if p.integrator.substep_s > 1e-3:
        fail("[integrator] substep_s must be <= 1e-3 s for this stiff plant")


def load_params(path_or_preset: str | Path = "default") -> PlantParams:
    """Load a parameter file, or a shipped preset by name (``default``, ``realistic``).

    Raises
    ------
    ConfigError
        One line naming the file and the offending section and key.
    """
    path = Path(path_or_preset)
    if not path.suffix and not path.exists():
        path = PRESET_DIR / f"{path_or_preset}.toml"
        if not path.exists():
            names = ", ".join(sorted(q.stem for q in PRESET_DIR.glob("*.toml")))
            raise ConfigError(f"unknown preset {str(path_or_preset)!r} (presets: {names})")
    data = toml_tables.read_toml(path, ConfigError)
    return params_from_dict(data, str(path.name if path.parent == PRESET_DIR else path))
