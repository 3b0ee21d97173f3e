"""Gateway configuration: the controller's nominal model of the machine, gains, bounds.

Loaded from TOML (``gateway/presets/default.toml`` is the shipped default). Every key of
every section must be present; unknown keys and out-of-range values raise
:class:`ConfigError` with a one-line message that names the section and key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from collections.abc import Mapping
from typing import Any

from hydraulic_hil_dbc import HilError, toml_tables
from hydraulic_hil_dbc.values import PARAMETER_NAMES

PRESET_DIR = Path(__file__).with_name("presets")
#: The controllers by name, each as ``module:class`` (the command line names them without
#: importing them; :func:`gateway.cycle.controller_class` imports one). A controller
#: takes ``(cfg, actuator)`` and has ``name``, ``theta``, ``spool``,
#: ``step(ref, x, periods) -> ControlOutput``, ``observe(x)``, ``applied(u)`` and
#: ``restart()``; DIARC also ``estimator`` and ``replay(x)`` (offline analysis), and
#: the compiled kernel serves it alone.
CONTROLLERS = {"diarc": "gateway.controller:Diarc", "darc": "gateway.controller:Darc",
               "pid": "gateway.pid:Pid"}
#: The plant ``gateway simulate`` closes the loop on, as ``module:callable``: the
#: emulator's, loaded by name (the gateway never imports the plant model).
DEFAULT_PLANT = "plant_emulator.sensors:make_plant"
#: A message is stale after this many of its cycle times without a frame (``gateway run
#: --timeout-cycles``; the pre-flight check's largest gap, the log replay's, the
#: monitor's too).
TIMEOUT_CYCLES = 10.0
#: ``gateway check``: a needed message's mean cycle within this fraction of the DBC's.
CYCLE_TOLERANCE = 0.10
#: ``gateway check``: a needed message's p99 jitter (of ``|period - cycle|``) at most
#: this fraction of its cycle: the gateway takes a sample whose two frames arrive more
#: than half a period apart as late, so a bus that jitters more loses samples although
#: its mean holds.
JITTER_LIMIT = 0.5

# The names of the parameter vector (hydraulic_hil_dbc.values.Parameter): the paper's
# (eq. 8) with the gravity torque amplitude ``G0`` (``G(q) = G0 cos q``, N m) after
# ``d1n``, since a payload changes it.
THETA_UNITS = ("kg m^2", "N m", "N m s/rad", "N m", "N m", "1/Pa", "m^3/s", "m^3/s")
#: ``theta[:N_MECH]`` enters the motion's regression (``I .. G0``), the rest the flow's.
N_MECH = 5
N_THETA = len(PARAMETER_NAMES)


class GatewayError(HilError):
    """Base class of every error the gateway raises on purpose (under the project's
    :class:`hydraulic_hil_dbc.HilError`)."""


class ConfigError(GatewayError, ValueError):
    """A configuration file or value is missing, unknown or out of range."""


_key = toml_tables.key


@dataclass(frozen=True)
class LoopConfig:
    period_s: float = _key()
    tuned_period_s: float = _key()  # the period [diarc] and [observer] are tuned at


#: How the loop's gains follow its period ``T`` when it is more than ``PERIOD_KNEE`` times
#: slower than the period they were tuned at, ``T0`` (:func:`tuning`): with
#: ``r = PERIOD_KNEE T0 / T``, each gain goes as ``r`` to its exponent here. The inner
#: loops keep about their rate per sample (the hold's delay ``T/2`` bounds them, more than
#: an 80 Hz spool's lag from 5 ms on): the velocity gain ``kF1`` as ``r``, the force gain
#: ``kQ1`` as ``r^0.7``; the fast compensation's integrators slow first (``r^3`` dc1,
#: ``r^2.43`` dc2); and the position gain ``k1`` rises as ``r^-0.25`` (40 -> 60 /s at
#: 10 ms), taking over the damping that the lower ``kF1`` gives up. Fitted with random
#: searches over the gains at 5 and 10 ms on the default plant, realistic sensing, six
#: and ten seeds (README: slower loops); up to ``PERIOD_KNEE T0`` the tuned gains did best
#: (2 ms: 5.5e-5 rad against 1.9-2.4e-4 scaled).
PERIOD_EXPONENTS = {"k1": -0.25, "kq1": 0.7, "kf1": 1.0, "gamma_dc1": 3.0, "gamma_dc2": 2.43}
#: The rule DARC runs under: its direct adaptation adds gain, and under
#: :data:`PERIOD_EXPONENTS` it diverges from 5 ms (1.7 rad); with ``k1`` kept and ``kQ1``
#: as ``r^0.9`` it holds 6.3e-4 rad at 10 ms (and limit-cycles at 5 ms either way).
DARC_PERIOD_EXPONENTS = {"k1": 0.0, "kq1": 0.9, "kf1": 1.0, "gamma_dc1": 3.0,
                         "gamma_dc2": 1.76}
PERIOD_KNEE = 2.0
#: The loop's gains follow not the period alone but the delay between a sample and the
#: force it makes (:func:`loop_delay_s`): the hold's ``T/2`` plus this share of the
#: modelled spool's lag as the command shapes it (:func:`valve_lag_s`). With an instant
#: valve the delay is ``T/2`` and the rule is the period's above (``r = PERIOD_KNEE T0 /
#: T``); a spool's lag takes the gains down earlier. Its share is below 1 since the lag
#: slows only the force loop, where the hold delays every loop (observer, velocity,
#: position, the integrators): fitted on the realistic plant (80 Hz spool, realistic
#: sensing, five seeds), where the tuned gains hold at 1 ms with the spool compensated
#: and 2 ms wants ``r`` 0.65, 5 ms 0.28-0.3 and 10 ms 0.17-0.2. What limit-cycled at
#: 2 ms with the 1 ms gains (2.7e-3 rad, 31 % at +-10 V) was the force loop: its gain
#: ``beta ((1/beta)_min kQ1 + (1/beta)_hat I_min kF1 / I_hat)``, about 490 /s, with the
#: dc2 integrator crosses over at 60-70 Hz, where the hold (1 ms) and the spool
#: compensated to 200 Hz (1.6 ms) together take more phase than the loop has.
VALVE_LAG_WEIGHT = 0.3
#: ``[valve] compensation_hz = "auto"``: the modelled spool made to answer at this
#: fraction of the loop rate (400 Hz at 1 ms, 200 Hz at 2 ms), where that is faster than
#: the spool itself, else no compensation (80 Hz from 5 ms on). Sampled, its poles sit
#: at ``exp(-2 pi 0.4) = 0.08``: nearly dead-beat. The faster the compensated spool the
#: less a wrong bandwidth matters (1 ms, valve told +30 % / -30 %: 1.7e-4 / 4.1e-5 rad
#: at 200 Hz, 6.8e-5 / 3.6e-5 at 400 Hz, told exactly 6.0e-5 / 5.2e-5); the price is
#: chatter (std of the command's step 0.51 -> 1.06 V).
COMPENSATION_RATE_FRACTION = 0.4
#: Past the knee the fast compensation's integrators take this share of each period's
#: step on the sample's own errors, before its command (:meth:`gateway.controller.Diarc.
#: step`): 1/2, the trapezoidal rule, where forward Euler (0, up to the knee) makes a
#: sample's z2, z3 act one period late. The law's own step is what the integrator adds
#: at once, ``w T gamma_dc2`` beside the force gain ``(1/beta)_min kQ1``: +26 % at 5 ms,
#: +15 % at 10 ms. At 5 ms forward Euler left the force loop ringing at 16-17 Hz (the
#: hydraulic mode) in the first dwell, dc2 from bound to bound: 4.15e-4 / 4.59e-4 rad
#: median / worst over ten seeds, 1.5e-4 / 2.3e-4 with 1/2. At 10 ms the loop has little
#: force gain to spare: 1/2 for dc1 with 0.75 for dc2, or 1 for both, left seeds unstable.
#: What helps at 5 ms is that direct part: taken back out of kQ1, 5 ms was 4.2e-4 again.
DC_STEP_WEIGHT = 0.5
#: The velocity observer's bandwidth at most this fraction of the loop rate (Hz).
OBSERVER_RATE_FRACTION = 0.1
#: The estimator's filter time constant at least this many loop periods.
FILTER_PERIODS = 5.0
#: The control law's friction smoothing velocity (rad/s) at least this times the period
#: (rad/s^2 x s): the smooth sign must not switch within a sample or two at the
#: trajectory's accelerations (0.66 rad/s^2), or the model's friction jumps from sample to
#: sample. Raises it from 5 ms on (5 ms: 5.5e-4 -> 3.2e-4 rad, four seeds). The
#: estimator keeps the configured (physical) one: its regressor must be the plant's.
FRICTION_SMOOTHING_RATE = 2.0


@dataclass(frozen=True)
class ActuatorConfig:
    """What the controller knows of the actuator (nominal, SI units)."""

    linkage_a_m: float = _key()
    linkage_b_m: float = _key()
    linkage_phi0_rad: float = _key("finite")
    area_a_m2: float = _key()
    area_b_m2: float = _key()
    dead_volume_a_m3: float = _key()
    dead_volume_b_m3: float = _key()
    supply_pressure_pa: float = _key()
    tank_pressure_pa: float = _key(">= 0")
    valve_flow_gain_m3_s_v_sqrtpa: float = _key()
    valve_transition_pressure_pa: float = _key()
    command_limit_v: float = _key()
    friction_smoothing_rad_s: float = _key()


@dataclass(frozen=True)
class ValveConfig:
    """The controller's model of the valve's spool, from the valve's data sheet.

    ``order`` 0 is an instant valve (the paper's); 1 a first-order lag with corner
    ``bandwidth_hz``; 2 a second-order spool with natural frequency ``bandwidth_hz`` and
    ``damping``. ``compensation_hz`` > 0 asks the command to make the modelled spool
    respond as a filter of the same order at that frequency (critically damped), 0 sends
    the law's command as it is; see :class:`gateway.actuator.SpoolModel`.
    """

    order: float = _key(">= 0")
    bandwidth_hz: float = _key(">= 0")
    damping: float = _key(">= 0")
    compensation_hz: float = _key(">= 0")


@dataclass(frozen=True)
class TrajectoryConfig:
    low_rad: float = _key("finite")
    high_rad: float = _key("finite")
    dwell_s: float = _key(">= 0")
    move_s: float = _key()


@dataclass(frozen=True)
class DiarcConfig:
    """Gains of the control law (paper section III-A and eq. 23)."""

    k1: float = _key()
    kf1: float = _key()
    kq1: float = _key()
    gamma_dc1: float = _key(">= 0")
    gamma_dc2: float = _key(">= 0")
    dc1_max_nm: float = _key(">= 0")
    dc2_max_m2_s: float = _key(">= 0")
    coupling_w1_w2_m: float = _key(">= 0")


@dataclass(frozen=True)
class DarcConfig:
    """Direct adaptation ``theta' = Proj(-G1 Psi1 z2 - G2 Psi2 z3)`` of the DARC baseline."""

    gamma_z2: tuple[float, ...] = _key(">= 0", N_MECH)  # on I, f, Bf, d1n, G0
    gamma_z3: tuple[float, ...] = _key(">= 0", N_THETA - N_MECH)  # on 1/beta, d21n, d22n


@dataclass(frozen=True)
class EstimatorConfig:
    """Filtered-regressor estimator (paper section III-B) and the parameter bounds."""

    filter_time_constant_s: float = _key()
    forgetting_1_s: float = _key()  # l (1/s): the flow block's forgetting; P's scale
    #: The force block's forgetting rates (1/s) of ``[I - (a/g) G0, f, Bf, d1n, G0]``,
    #: ``a`` = ``payload_arm_m`` (gateway.estimator: forgetting per parameter).
    force_forgetting_1_s: tuple[float, ...] = _key(">= 0", N_MECH)
    payload_arm_m: float = _key(">= 0")  # joint to where a payload hangs (m); 0: I, G0 apart
    change_window_s: float = _key()  # the change detector's short window (s)
    change_ratio: float = _key(">= 0")  # residual RMS / tau1 RMS above this: reset; 0: off
    gamma1: tuple[float, ...] = _key(">= 0", N_MECH)
    gamma2: tuple[float, ...] = _key(">= 0", N_THETA - N_MECH)
    theta_min: tuple[float, ...] = _key("finite", N_THETA)
    theta_max: tuple[float, ...] = _key("finite", N_THETA)
    theta_initial: tuple[float, ...] = _key("finite", N_THETA)


@dataclass(frozen=True)
class ObserverConfig:
    """Angle-to-velocity observer used when the encoder reports no velocity."""

    bandwidth_hz: float = _key()


@dataclass(frozen=True)
class SupervisionConfig:
    """Plausibility limits and fault reactions (see the README's fault table)."""

    angle_min_rad: float = _key("finite")  # the joint's range: outside is a sensor fault
    angle_max_rad: float = _key("finite")
    angle_rate_max_rad_s: float = _key()  # |dq/dt| between samples above this: a jump
    pressure_max_pa: float = _key()  # chamber and supply readings in [0, this]
    stuck_samples: float = _key()  # the angle unchanged this many samples ...
    stuck_command_v: float = _key()  # ... while |u| is at least this: stuck encoder
    stuck_travel_rad: float = _key()  # a pressure unchanged while the boom moved this
    pressure_step_min_pa: float = _key(">= 0")  # a reading stepping at least this much ...
    pressure_step_sigmas: float = _key()  # ... this many sigmas against the flow model:
    #                                        an offset, taken out (0 Pa: no such check)
    pressure_drift_min_pa: float = _key(">= 0")  # a reading drifting this far against the
    #                                               flow model: taken out (0 Pa: no check)
    supply_low_fraction: float = _key()  # below this x nominal: degraded (flag, model uses it)
    supply_min_fraction: float = _key()  # below this x nominal: safe state
    valve_response_s: float = _key()  # the spool lies among the commands of this long ...
    valve_tolerance_v: float = _key()  # ... give or take this much; else not following ...
    valve_fault_frames: float = _key()  # ... for this many ValveStatus frames in a row
    valve_fault_limit: float = _key()  # this many valve-fault safe states: stop, error
    pressure_hold_samples: float = _key(">= 0")  # a lost Pressures frame: use the last
    #                                               if at most this many samples old
    resume_ramp_s: float = _key()  # back in control: onto the reference over this long
    give_up_s: float = _key(">= 0")  # sensors silent this long (wall s): stop; 0: never


@dataclass(frozen=True)
class SafetyConfig:
    """Soft limits for a real machine: what the gateway will command at most."""

    command_limit_v: float = _key()  # |u| at most this (V)
    angle_min_rad: float = _key("finite")  # no command driving the boom below this ...
    angle_max_rad: float = _key("finite")  # ... or above this
    ramp_in_s: float = _key(">= 0")  # after arming the command rises from 0 over this


@dataclass(frozen=True)
class GatewayConfig:
    loop: LoopConfig
    actuator: ActuatorConfig
    valve: ValveConfig
    trajectory: TrajectoryConfig
    diarc: DiarcConfig
    darc: DarcConfig
    estimator: EstimatorConfig
    observer: ObserverConfig
    supervision: SupervisionConfig
    safety: SafetyConfig


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> GatewayConfig:
    """Build and validate a :class:`GatewayConfig` from a parsed TOML document.

    ``[valve] compensation_hz = "auto"`` is derived from the loop's period and the valve
    (:func:`auto_compensation_hz`)."""
    valve, loop = data.get("valve"), data.get("loop")
    if isinstance(valve, dict) and valve.get("compensation_hz") == "auto":
        try:
            hz = auto_compensation_hz(float(loop["period_s"]), float(valve["order"]),
                                      float(valve["bandwidth_hz"]))
        except (KeyError, TypeError, ValueError):
            hz = 0.0  # the section checks below name what is missing or wrong
        data = {**data, "valve": {**valve, "compensation_hz": hz}}
    classes = {f.name: globals()[f"{f.name.capitalize()}Config"] for f in fields(GatewayConfig)}
    cfg = GatewayConfig(**toml_tables.sections(GatewayConfig, data, source, ConfigError,
                                               classes))
    _check_consistency(cfg, source)
    return cfg


def _check_consistency(cfg: GatewayConfig, source: str) -> None:
    def fail(msg: str) -> None:
        raise ConfigError(f"{source}: {msg}")

    act, est = cfg.actuator, cfg.estimator
    if act.supply_pressure_pa <= act.tank_pressure_pa:
        fail("[actuator] supply_pressure_pa must exceed tank_pressure_pa")
    if not 0.0 < act.linkage_phi0_rad < math.pi:
        fail("[actuator] linkage_phi0_rad must lie in (0, pi)")
    if act.area_b_m2 >= act.area_a_m2:
        fail("[actuator] area_b_m2 (rod side) must be smaller than area_a_m2")
    for i, name in enumerate(PARAMETER_NAMES):
        lo, hi, x0 = est.theta_min[i], est.theta_max[i], est.theta_initial[i]
        if not lo < hi:
            fail(f"[estimator] theta_min[{i}] ({name}) must be below theta_max[{i}]")
        if not lo <= x0 <= hi:
            fail(f"[estimator] theta_initial[{i}] ({name}) must lie within its bounds")
    for i in (0, N_MECH):
        if est.theta_min[i] <= 0.0:
            fail(f"[estimator] theta_min[{i}] ({PARAMETER_NAMES[i]}) must be > 0")
    if est.filter_time_constant_s < 2 * cfg.loop.period_s:
        fail("[estimator] filter_time_constant_s must be at least two loop periods")
    if cfg.observer.bandwidth_hz * cfg.loop.tuned_period_s > 0.25:
        fail("[observer] bandwidth_hz must be below a quarter of the loop rate it is tuned at")
    if not 0.0005 - 1e-12 <= cfg.loop.period_s <= 0.01 + 1e-12:
        fail("[loop] period_s must lie in 0.5 .. 10 ms")
    v = cfg.valve
    if v.order not in (0.0, 1.0, 2.0):
        fail(f"[valve] order must be 0 (instant), 1 or 2, got {v.order:g}")
    if v.order and v.bandwidth_hz <= 0.0:
        fail("[valve] bandwidth_hz must be > 0 for a valve of order 1 or 2")
    if v.order == 2 and v.damping <= 0.0:
        fail("[valve] damping must be > 0 for a second-order valve")
    if v.order and v.compensation_hz and v.compensation_hz < v.bandwidth_hz:
        fail("[valve] compensation_hz must be 0 (none) or at least bandwidth_hz")
    if v.compensation_hz * cfg.loop.period_s > 0.5:
        fail("[valve] compensation_hz must be below half the loop rate")
    if cfg.trajectory.high_rad <= cfg.trajectory.low_rad:
        fail("[trajectory] high_rad must exceed low_rad")
    sup = cfg.supervision
    if not sup.angle_min_rad < cfg.trajectory.low_rad < cfg.trajectory.high_rad < \
            sup.angle_max_rad:
        fail("[supervision] the trajectory must lie inside angle_min_rad .. angle_max_rad")
    if not 0.0 < sup.supply_min_fraction < sup.supply_low_fraction <= 1.0:
        fail("[supervision] need 0 < supply_min_fraction < supply_low_fraction <= 1")
    if sup.pressure_max_pa < act.supply_pressure_pa:
        fail("[supervision] pressure_max_pa must be at least the supply pressure")
    saf = cfg.safety
    if saf.command_limit_v > act.command_limit_v:
        fail("[safety] command_limit_v must not exceed [actuator] command_limit_v")
    if not sup.angle_min_rad <= saf.angle_min_rad <= cfg.trajectory.low_rad < \
            cfg.trajectory.high_rad <= saf.angle_max_rad <= sup.angle_max_rad:
        fail("[safety] angle_min_rad .. angle_max_rad must hold the trajectory and lie "
             "inside [supervision]'s range")


@dataclass(frozen=True)
class Tuning:
    """The loop's gains as it runs at ``period_s`` (see :data:`PERIOD_EXPONENTS`)."""

    period_s: float
    k1: float  # 1/s
    kf1: float
    kq1: float
    gamma_dc1: float
    gamma_dc2: float
    observer_hz: float
    friction_smoothing_rad_s: float
    dc_step_weight: float  # DC_STEP_WEIGHT past the knee, else 0 (forward Euler)


def auto_compensation_hz(period_s: float, order: float, bandwidth_hz: float) -> float:
    """``[valve] compensation_hz = "auto"`` (Hz): :data:`COMPENSATION_RATE_FRACTION` of
    the loop rate where that is faster than the spool, else 0 (none)."""
    hz = COMPENSATION_RATE_FRACTION / period_s
    return hz if order and hz > bandwidth_hz else 0.0


def valve_lag_s(valve: ValveConfig) -> float:
    """The modelled spool's lag (s) as the command shapes it: the low-frequency delay
    of the response the spool answers with, ``2 zeta / wn`` (order 2), ``1 / wc``
    (order 1), the compensation's critically damped one where it compensates (``2 /
    wc``, ``1 / wc``); 0 for an instant valve."""
    n = int(valve.order)
    if n == 0:
        return 0.0
    hz = valve.compensation_hz or valve.bandwidth_hz
    zeta = 1.0 if valve.compensation_hz or n == 1 else valve.damping
    return (2.0 * zeta if n == 2 else 1.0) / (2.0 * math.pi * hz)


def loop_delay_s(cfg: GatewayConfig, period_s: float | None = None) -> float:
    """The delay (s) the gains are scaled by: ``T/2`` of the hold plus
    :data:`VALVE_LAG_WEIGHT` times :func:`valve_lag_s` of ``[valve]``."""
    t = cfg.loop.period_s if period_s is None else period_s
    return 0.5 * t + VALVE_LAG_WEIGHT * valve_lag_s(cfg.valve)


def tuning(cfg: GatewayConfig, period_s: float | None = None,
           exponents: Mapping[str, float] = PERIOD_EXPONENTS) -> Tuning:
    """The ``[diarc]`` gains, the observer's bandwidth and the friction smoothing for a
    loop at ``period_s`` (s; default ``[loop] period_s``), from those tuned at ``[loop]
    tuned_period_s``, the gains by the rule ``exponents`` (:data:`PERIOD_EXPONENTS`;
    DARC's is :data:`DARC_PERIOD_EXPONENTS`) at ``r = PERIOD_KNEE T0 / (2 delay)``, the
    delay :func:`loop_delay_s` (``T/2`` with an instant valve: ``r = PERIOD_KNEE T0 /
    T``)."""
    t = cfg.loop.period_s if period_s is None else period_s
    r = min(1.0, PERIOD_KNEE * cfg.loop.tuned_period_s / (2.0 * loop_delay_s(cfg, t)))
    g, e = cfg.diarc, exponents
    return Tuning(t, g.k1 * r ** e["k1"], g.kf1 * r ** e["kf1"], g.kq1 * r ** e["kq1"],
                  g.gamma_dc1 * r ** e["gamma_dc1"], g.gamma_dc2 * r ** e["gamma_dc2"], min(cfg.observer.bandwidth_hz, OBSERVER_RATE_FRACTION / t),
                  max(cfg.actuator.friction_smoothing_rad_s, FRICTION_SMOOTHING_RATE * t),
                  DC_STEP_WEIGHT if r < 1.0 else 0.0)


def config_for_machine(config: str | None, plant_params: str | None) -> str:
    """The gateway configuration to use: ``config`` when given; else, when the plant is
    a shipped plant preset named like a gateway preset (``realistic``), that preset: the
    controller configured for that machine (its valve's data sheet); else ``default``."""
    if config:
        return config
    if plant_params and not Path(plant_params).suffix and \
            (PRESET_DIR / f"{plant_params}.toml").exists():
        return plant_params
    return "default"


#: A configuration file's top-level key naming the configuration it changes: a preset's
#: name or a file (relative to this one's folder); its tables are that one's with this
#: file's keys put over them, key by key. Said, never implied: a file without it must
#: have every key.
EXTENDS_KEY = "extends"
#: The most configurations one may extend through (a loop of them is refused).
MAX_EXTENDS = 8


def config_path(path_or_preset: str | Path, base: Path | None = None) -> Path:
    """The file of a configuration: a TOML file (relative to ``base`` if given and it
    is there), or a shipped preset by name."""
    path = Path(path_or_preset)
    if base is not None and not path.is_absolute() and (base / path).is_file():
        return base / path
    if path.suffix or path.exists():
        return path
    preset = PRESET_DIR / f"{path_or_preset}.toml"
    if not preset.exists():
        presets = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))
        raise ConfigError(f"unknown configuration preset {str(path_or_preset)!r} "
                          f"(presets: {presets}; or a TOML file's path)")
    return preset


def config_source(path: Path) -> str:
    """How errors name a configuration's file: a preset by its file name."""
    return str(path.name if path.parent == PRESET_DIR else path)


def config_document(path_or_preset: str | Path = "default") -> tuple[dict, str]:
    """A configuration's tables, with what it extends (:data:`EXTENDS_KEY`) under them,
    and how errors name its file."""
    path = config_path(path_or_preset)
    source = config_source(path)
    seen: list[Path] = []
    layers: list[dict] = []
    while True:
        data = read_toml(path)
        seen.append(path.resolve())
        base = data.pop(EXTENDS_KEY, None)
        layers.append(data)
        if base is None:
            break
        if not isinstance(base, str) or not base:
            raise ConfigError(f"{config_source(path)}: {EXTENDS_KEY} must name a preset or "
                              f"a file, got {base!r}")
        path = config_path(base, path.parent)
        if path.resolve() in seen or len(seen) >= MAX_EXTENDS:
            raise ConfigError(f"{source}: {EXTENDS_KEY} goes round in a loop or deeper than "
                              f"{MAX_EXTENDS} files (at {config_source(path)})")
    merged: dict = {}
    for data in reversed(layers):
        for name, table in data.items():
            if isinstance(table, dict) and isinstance(merged.get(name), dict):
                merged[name] = {**merged[name], **table}
            else:
                merged[name] = table
    return merged, source


def load_config(path_or_preset: str | Path = "default") -> GatewayConfig:
    """Load a gateway configuration file, or a shipped preset by name (either may
    extend another: :data:`EXTENDS_KEY`)."""
    return config_from_dict(*config_document(path_or_preset))


def read_toml(path: Path, what: str = "") -> dict:
    """A TOML file's tables; a :class:`ConfigError` naming ``path`` (and ``what`` it
    is) when it cannot be read or parsed."""
    return toml_tables.read_toml(path, ConfigError, what)
