"""``gateway sweep``: robustness studies, many closed-loop simulations from one spec.

A spec (TOML) names a grid and/or random draws over plant keys (``plant.boom.tip_mass_kg``)
and gateway-configuration keys (``config.loop.period_s``), and the seeds, sensing models
and controllers to run each case with::

    [sweep]
    duration_s = 20.0                  # simulated seconds per point
    controllers = ["diarc", "darc"]
    sensing = ["realistic"]            # one or more of the plant's sensing models
    seeds = 10                         # n: seeds 0 .. n-1; or a list of seeds
    plant_params = "realistic"         # base plant: preset name or TOML file
    config = "default"                 # base gateway configuration: preset or TOML file
                                       # (omitted: the gateway preset named like
                                       # plant_params if there is one, else default)
    scenario = ""                      # optional fault scenario TOML for the plant
    plant = "plant_emulator.sensors:make_plant"   # the plant factory (this default)

    [grid]                             # the cartesian product of these lists
    "plant.boom.tip_mass_kg" = [0.5, 1.0, 1.58]
    "config.loop.period_s" = [0.001, 0.002, 0.005]
    "scenario.faults" = [["payload@7-14,value=1.58"], ["payload@7,value=1.0"]]
                                       # each value: one case's scheduled plant events,
                                       # in plant-emulator's --fault form (not with
                                       # [sweep] scenario)

    [random]                           # n draws, seeded by seed, for each grid case
    n = 50
    seed = 1
    "plant.valve.spool_natural_frequency_hz" = [40.0, 120.0]       # uniform in [lo, hi]
    "plant.cylinder.leakage_m3_s_pa" = { log_uniform = [1e-15, 1e-13] }

Relative paths resolve against the spec's folder. A case is one combination of the
swept values (grid case x random draw, and the sensing model); each case runs with
every seed and every controller, one closed-loop :func:`gateway.simulate.simulate` per
point. A point is deterministic (its seed is the sensor noise's; the random draws are
made once, before any point runs), so the rows are the same whether the points run in
this process, in ``jobs`` processes or on a Dask cluster (``scheduler``).

A point that cannot run (a swept value the configuration or the plant rejects) is a row
with its error; problems shared by every point (a bad spec, base configuration, plant
factory, preset or sensing model) raise :class:`~gateway.config.ConfigError` before any
point runs.

The gateway never imports the plant: the factory is loaded by name, and plant keys are
passed to it as ``overrides={"boom.tip_mass_kg": 1.58}`` (and the scenario as
``scenario=PATH``), only when there are any, so a factory without those arguments still
serves a sweep that needs neither.
"""

from __future__ import annotations

import copy
import inspect
import itertools
import math
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, get_type_hints

import numpy as np

from .config import CONTROLLERS, PRESET_DIR, ConfigError, GatewayConfig, GatewayError, config_for_machine, \
    config_document, config_from_dict, read_toml
from .parallel import parallel_map
from .simulate import DEFAULT_PLANT, load_plant_factory, simulate

#: The figures of a point, in the order of :class:`Row` and ``to_json``; looked up in a
#: run's summary under ``tracking`` (then at its top level). None where it has none.
FIGURES = ("max_abs_error_rad", "time_of_max_error_s", "rms_error_rad",
           "max_abs_error_after_startup_rad", "command_at_limit_share",
           "command_at_limit_share_after_startup", "command_step_std_v", "max_abs_command_v")
#: The figures aggregated per case (median and worst), and their table headings.
AGGREGATED = ("max_abs_error_rad", "max_abs_error_after_startup_rad",
              "command_at_limit_share", "command_step_std_v")
_HEADINGS = {"max_abs_error_rad": "max|e|", "max_abs_error_after_startup_rad": "late|e|",
             "command_at_limit_share": "at-limit", "command_step_std_v": "chatter"}
PREFIXES = ("plant.", "config.")
#: The grid key of the plant's scheduled events: each value one case's list of faults in
#: ``--fault``'s form (``["payload@7-14,value=1.58"]``), handed to the plant factory as
#: its ``scenario`` (in place of ``[sweep] scenario``'s file).
FAULTS_KEY = "scenario.faults"
SWEEP_KEYS = ("duration_s", "controllers", "sensing", "seeds", "plant_params", "config",
              "scenario", "plant")
#: Points that end with one of these are error rows; anything else is a bug and raises.
POINT_ERRORS = (GatewayError, ValueError, ArithmeticError)
RANDOM_DISTRIBUTIONS = ("uniform", "log_uniform")


# -- the spec -----------------------------------------------------------------------
@dataclass(frozen=True)
class Range:
    """A randomly drawn key: uniform (or log-uniform) in ``[low, high]``."""

    key: str
    low: float
    high: float
    log: bool = False

    def draw(self, u: np.ndarray) -> np.ndarray:
        """Map uniform numbers in [0, 1) onto the range."""
        if self.log:
            return np.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        return self.low + u * (self.high - self.low)


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep spec (see the module docstring for the TOML).

    Paths are absolute; ``plant_params`` and ``config`` are either that or a preset name.
    ``grid`` holds each grid key with its values, ``ranges`` the randomly drawn keys,
    ``random_n`` draws of them seeded by ``random_seed`` (0 draws: no ``[random]``).
    """

    source: str
    duration_s: float
    controllers: tuple[str, ...]
    sensing: tuple[str, ...]
    seeds: tuple[int, ...]
    plant: str = DEFAULT_PLANT
    plant_params: str | None = None
    config: str = "default"
    scenario: str | None = None
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    ranges: tuple[Range, ...] = ()
    random_n: int = 0
    random_seed: int = 0

    @property
    def keys(self) -> tuple[str, ...]:
        """The swept plant and configuration keys: the grid's, then the random ones."""
        return tuple(k for k, _ in self.grid) + tuple(r.key for r in self.ranges)

    def as_dict(self) -> dict[str, Any]:
        """The spec as plain data (for JSON)."""
        return {"source": self.source, "duration_s": self.duration_s,
                "controllers": list(self.controllers), "sensing": list(self.sensing),
                "seeds": list(self.seeds), "plant": self.plant,
                "plant_params": self.plant_params, "config": self.config,
                "scenario": self.scenario,
                "grid": {k: [_thaw(v) for v in vs] for k, vs in self.grid},
                "random": None if not self.ranges else {
                    "n": self.random_n, "seed": self.random_seed,
                    "ranges": {r.key: {"log_uniform" if r.log else "uniform": [r.low, r.high]}
                               for r in self.ranges}}}


def _freeze(value: Any) -> Any:
    """TOML value -> hashable (lists become tuples)."""
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value: Any) -> Any:
    """Hashable value -> TOML value (tuples become lists)."""
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _config_fields() -> dict[str, dict[str, Any]]:
    """Every gateway-configuration section and its keys' dataclass fields."""
    out = {}
    for section, cls in get_type_hints(GatewayConfig).items():
        out[section] = {f.name: f for f in fields(cls)}
    return out


def check_key(key: str, where: str, scalar: bool = False) -> None:
    """Validate a swept key's form (and, for ``config.`` keys, that the configuration has
    it; plant keys are the plant factory's to judge). ``scalar``: a randomly drawn key,
    which must be a single number.

    Raises
    ------
    ConfigError
        Naming ``where`` and the key.
    """
    if key == FAULTS_KEY:
        if scalar:
            raise ConfigError(f"{where}: {key!r} is a list of faults: it can be swept in "
                              f"[grid], not drawn in [random]")
        return
    parts = key.split(".")
    if parts[0] + "." not in PREFIXES or len(parts) != 3 or not all(p.strip() for p in parts):
        raise ConfigError(f"{where}: key {key!r} must be plant.SECTION.KEY, "
                          f"config.SECTION.KEY or {FAULTS_KEY}")
    if parts[0] == "config":
        known = _config_fields()
        if parts[1] not in known:
            raise ConfigError(f"{where}: {key!r}: the gateway configuration has no section "
                              f"[{parts[1]}] (sections: {', '.join(known)})")
        if parts[2] not in known[parts[1]]:
            raise ConfigError(f"{where}: {key!r}: the gateway configuration's "
                              f"[{parts[1]}] has no key {parts[2]!r}")
        if scalar and known[parts[1]][parts[2]].metadata.get("length"):
            raise ConfigError(f"{where}: {key!r} is a list: it can be swept in [grid] "
                              f"(whole lists), not drawn in [random]")


def _resolve_file(value: str, base: Path) -> str:
    return str((base / value).resolve())


def _preset_or_file(value: Any, where: str, base: Path, preset_dir: Path | None) -> str:
    """A preset name stays a name; anything with a suffix or a folder is a file,
    resolved against ``base``, which must exist."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where} must be a preset name or a file name, got {value!r}")
    p = Path(value)
    if not p.suffix and len(p.parts) == 1 and not (base / p).exists():
        if preset_dir is not None and not (preset_dir / f"{value}.toml").exists():
            names = ", ".join(sorted(q.stem for q in preset_dir.glob("*.toml")))
            raise ConfigError(f"{where}: unknown preset {value!r} (presets: {names})")
        return value
    path = _resolve_file(value, base)
    if not Path(path).is_file():
        raise ConfigError(f"{where}: no such file {path}")
    return path


def _str_list(value: Any, where: str) -> tuple[str, ...]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or \
            not all(isinstance(v, str) and v.strip() for v in items):
        raise ConfigError(f"{where} must be a name or a non-empty list of names, "
                          f"got {value!r}")
    if len(set(items)) != len(items):
        raise ConfigError(f"{where} names one twice: {value!r}")
    return tuple(v.strip() for v in items)


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise ConfigError(f"{where} must be at least 1 (seeds 0 .. n-1), got {value}")
        return tuple(range(value))
    if isinstance(value, list) and value and all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value):
        if len(set(value)) != len(value):
            raise ConfigError(f"{where} names a seed twice: {value!r}")
        return tuple(value)
    raise ConfigError(f"{where} must be a count n >= 1 or a non-empty list of seeds >= 0, "
                      f"got {value!r}")


def _duration(value: Any, where: str) -> float:
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where} must be a positive number of seconds, got {value!r}")
    return float(value)


def _grid(table: Any, where: str) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    out = []
    for key, values in table.items():
        check_key(key, where)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: {key!r} must be a non-empty list of values")
        frozen = []
        for v in values:
            if key == FAULTS_KEY and not (isinstance(v, str) or (
                    isinstance(v, list) and all(isinstance(f, str) for f in v))):
                raise ConfigError(f"{where}: {key!r}: each value is a case's faults, a list "
                                  f"of --fault texts (\"payload@7-14,value=1.58\"), got {v!r}")
            if key == FAULTS_KEY and isinstance(v, str):
                v = [v]
            if isinstance(v, dict):
                raise ConfigError(f"{where}: {key!r}: a value must be a number, a boolean "
                                  f"or a list, got a table")
            if _freeze(v) in frozen:
                raise ConfigError(f"{where}: {key!r} gives the value {v!r} twice")
            frozen.append(_freeze(v))
        out.append((key, tuple(frozen)))
    return tuple(out)


def _range(key: str, value: Any, where: str) -> Range:
    log = False
    bounds = value
    if isinstance(value, dict):
        if len(value) != 1 or next(iter(value)) not in RANDOM_DISTRIBUTIONS:
            raise ConfigError(f"{where}: {key!r} must be [lo, hi] or a table with one of "
                              f"{', '.join(RANDOM_DISTRIBUTIONS)} = [lo, hi]")
        log = "log_uniform" in value
        bounds = next(iter(value.values()))
    if not (isinstance(bounds, list) and len(bounds) == 2 and all(map(_is_number, bounds))
            and all(math.isfinite(b) for b in bounds)):
        raise ConfigError(f"{where}: {key!r} must be [lo, hi], two finite numbers, "
                          f"got {bounds!r}")
    lo, hi = (float(b) for b in bounds)
    if not lo < hi:
        raise ConfigError(f"{where}: {key!r}: lo must be below hi, got [{lo!r}, {hi!r}]")
    if log and lo <= 0:
        raise ConfigError(f"{where}: {key!r}: log_uniform needs 0 < lo, got {lo!r}")
    return Range(key, lo, hi, log)


def _random(table: Any, where: str) -> tuple[tuple[Range, ...], int, int]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    n = table.get("n")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"{where}: n (the number of draws) must be an integer >= 1, "
                          f"got {n!r}")
    seed = table.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{where}: seed must be an integer >= 0, got {seed!r}")
    ranges = []
    for key, value in table.items():
        if key in ("n", "seed"):
            continue
        check_key(key, where, scalar=True)
        ranges.append(_range(key, value, where))
    if not ranges:
        raise ConfigError(f"{where} draws no key (add \"plant.SECTION.KEY\" = [lo, hi])")
    return tuple(ranges), n, seed


def spec_from_dict(doc: Mapping[str, Any], source: str = "<sweep>",
                   base_dir: str | Path = ".") -> SweepSpec:
    """Build and validate a :class:`SweepSpec` from a parsed TOML document.

    Parameters
    ----------
    doc : mapping
        The TOML document: ``[sweep]``, optional ``[grid]`` and ``[random]``.
    source : str
        The spec's name in error messages.
    base_dir : str or Path
        The folder that relative paths resolve against (the spec file's).

    Raises
    ------
    ConfigError
        One line naming ``source`` and the table and key.
    """
    base = Path(base_dir)
    for name in doc:
        if name not in ("sweep", "grid", "random"):
            raise ConfigError(f"{source}: unknown table [{name}] (tables: [sweep], [grid], "
                              f"[random])")
    sw = doc.get("sweep")
    if not isinstance(sw, dict):
        raise ConfigError(f"{source}: missing table [sweep]")
    where = f"{source}: [sweep]"
    for name in sw:
        if name not in SWEEP_KEYS:
            raise ConfigError(f"{where}: unknown key {name!r} (keys: {', '.join(SWEEP_KEYS)})")
    for name in ("duration_s", "controllers"):
        if name not in sw:
            raise ConfigError(f"{where}: missing key {name!r}")
    controllers = _str_list(sw["controllers"], f"{where} controllers")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ConfigError(f"{where} controllers: unknown controller {c!r} (choose from "
                              f"{', '.join(CONTROLLERS)})")
    plant = sw.get("plant", DEFAULT_PLANT)
    if not isinstance(plant, str) or ":" not in plant:
        raise ConfigError(f"{where} plant must be given as module:factory, got {plant!r}")
    params = sw.get("plant_params")
    params = None if params is None else \
        _preset_or_file(params, f"{where} plant_params", base, None)
    # Without a config, as gateway simulate chooses: the controller for that machine.
    config = config_for_machine(sw.get("config"), params)
    scenario = sw.get("scenario", "")
    if not isinstance(scenario, str):
        raise ConfigError(f"{where} scenario must be a file name (or \"\"), got {scenario!r}")
    if scenario:
        scenario = _resolve_file(scenario, base)
        if not Path(scenario).is_file():
            raise ConfigError(f"{where} scenario: no such file {scenario}")
    grid = _grid(doc.get("grid", {}), f"{source}: [grid]")
    ranges, n, seed = _random(doc["random"], f"{source}: [random]") if "random" in doc \
        else ((), 0, 0)
    both = {k for k, _ in grid} & {r.key for r in ranges}
    if both:
        raise ConfigError(f"{source}: {sorted(both)[0]!r} is in both [grid] and [random]")
    if scenario and any(k == FAULTS_KEY for k, _ in grid):
        raise ConfigError(f"{source}: [sweep] scenario and [grid] {FAULTS_KEY!r} both give "
                          f"the plant's events: give one")
    return SweepSpec(
        source=source,
        duration_s=_duration(sw["duration_s"], f"{where} duration_s"),
        controllers=controllers,
        sensing=_str_list(sw.get("sensing", ["ideal"]), f"{where} sensing"),
        seeds=_seeds(sw.get("seeds", 1), f"{where} seeds"),
        plant=plant,
        plant_params=params,
        config=_preset_or_file(config, f"{where} config", base, PRESET_DIR),
        scenario=scenario or None,
        grid=grid, ranges=ranges, random_n=n, random_seed=seed)


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec file; relative paths in it resolve against its
    folder.

    Raises
    ------
    ConfigError
        One line naming the file and the key.
    """
    p = Path(path)
    return spec_from_dict(read_toml(p, "sweep spec"), str(path), p.resolve().parent)


def with_duration(spec: SweepSpec, duration_s: float) -> SweepSpec:
    """The spec with another duration (``--duration``)."""
    return replace(spec, duration_s=_duration(duration_s, "--duration"))


# -- expansion: cases and points ------------------------------------------------------
Values = tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Point:
    """One closed-loop run of a sweep."""

    index: int
    controller: str
    sensing: str
    seed: int
    values: Values  # (key, value) of every swept key, in the spec's order


def draws(spec: SweepSpec) -> list[Values]:
    """The random draws: ``spec.random_n`` of them (none without ``[random]``), the same
    for the same seed."""
    if not spec.ranges:
        return [()]
    u = np.random.default_rng(spec.random_seed).random((spec.random_n, len(spec.ranges)))
    cols = [r.draw(u[:, j]) for j, r in enumerate(spec.ranges)]
    return [tuple((r.key, float(cols[j][i])) for j, r in enumerate(spec.ranges))
            for i in range(spec.random_n)]


def cases(spec: SweepSpec) -> list[Values]:
    """Every combination of swept values: the grid's product, times the random draws."""
    keys = [k for k, _ in spec.grid]
    grid = [tuple(zip(keys, combo))
            for combo in itertools.product(*(vs for _, vs in spec.grid))]
    return [g + r for g in grid for r in draws(spec)]


def points(spec: SweepSpec) -> list[Point]:
    """Every point: per case, per sensing model, per seed, per controller (in that
    nesting, outermost first)."""
    out: list[Point] = []
    for values in cases(spec):
        for sensing in spec.sensing:
            for seed in spec.seeds:
                for controller in spec.controllers:
                    out.append(Point(len(out), controller, sensing, seed, values))
    return out


# -- one point ----------------------------------------------------------------------
@dataclass(frozen=True)
class Setup:
    """What every point shares (picklable: sent to processes and Dask workers)."""

    duration_s: float
    plant: str
    plant_params: str | None
    scenario: str | None
    config_doc: dict[str, Any]
    config_source: str


def _comparable(value: Any) -> Any:
    """``value`` with every NaN replaced by a marker, so that equal results compare
    equal (NaN != NaN)."""
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, tuple):
        return tuple(_comparable(v) for v in value)
    return value


@dataclass(frozen=True, eq=False)
class Row:
    """The outcome of one point: its figures (None where the run's summary has none;
    NaN or inf where the run diverged), the final parameter estimates, or the error
    that stopped it. Rows compare equal when everything but ``wall_s`` is, NaN
    included: rows from any scheduler compare equal."""

    index: int
    controller: str
    sensing: str
    seed: int
    values: Values
    max_abs_error_rad: float | None = None
    time_of_max_error_s: float | None = None
    rms_error_rad: float | None = None
    max_abs_error_after_startup_rad: float | None = None
    command_at_limit_share: float | None = None
    command_at_limit_share_after_startup: float | None = None
    command_step_std_v: float | None = None
    max_abs_command_v: float | None = None
    parameter_names: tuple[str, ...] = ()
    parameter_true: tuple[float | None, ...] | None = None
    parameter_final: tuple[float, ...] = ()
    error: str | None = None
    wall_s: float = field(default=0.0, compare=False)

    @property
    def case(self) -> tuple[str, Values]:
        """What the aggregate groups by, beside the controller: the swept values except
        the seed."""
        return self.sensing, self.values

    def _identity(self) -> tuple[Any, ...]:
        return tuple(_comparable(getattr(self, f.name)) for f in fields(self) if f.compare)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Row):
            return NotImplemented
        return self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())


def _figure(summary: Mapping[str, Any], name: str) -> float | None:
    for table in (summary.get("tracking") or {}, summary):
        if isinstance(table, Mapping) and table.get(name) is not None:
            return float(table[name])
    return None


def apply_config(doc: Mapping[str, Any], values: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    """A copy of the configuration document with the ``config.`` values set."""
    out = copy.deepcopy(dict(doc))
    for key, value in values:
        if key.startswith("config."):
            _, section, name = key.split(".")
            table = out.setdefault(section, {})
            if isinstance(table, dict):
                table[name] = _thaw(value)
    return out


def plant_kwargs(setup: Setup, sensing: str, seed: int, values: Values) -> dict[str, Any]:
    """The plant factory's arguments: ``overrides`` and ``scenario`` only when used."""
    kwargs: dict[str, Any] = {"sensing": sensing, "seed": seed, "params": setup.plant_params}
    overrides = {k[len("plant."):]: _thaw(v) for k, v in values if k.startswith("plant.")}
    if overrides:
        kwargs["overrides"] = overrides
    if setup.scenario is not None:
        kwargs["scenario"] = setup.scenario
    for k, v in values:
        if k == FAULTS_KEY:
            kwargs["scenario"] = _thaw(v)
    return kwargs


def _call_factory(factory: Callable[..., Any], kwargs: dict[str, Any]) -> Any:
    try:
        return factory(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"plant factory cannot be called as factory("
                          f"{', '.join(kwargs)}): {exc}") from exc


def run_point(point: Point, setup: Setup) -> Row:
    """Run one point; a point the configuration or the plant rejects (or that fails on
    the way) is returned as a row with its error, not raised. This is what processes
    and Dask workers run."""
    start = time.perf_counter()
    head = dict(index=point.index, controller=point.controller, sensing=point.sensing,
                seed=point.seed, values=point.values)
    try:
        cfg = config_from_dict(apply_config(setup.config_doc, point.values),
                               setup.config_source)
        factory = load_plant_factory(setup.plant)
        plant = _call_factory(factory, plant_kwargs(setup, point.sensing, point.seed,
                                                    point.values))
        result = simulate(cfg, point.controller, plant, setup.duration_s, point.sensing)
        s = result.summary()
    except POINT_ERRORS as exc:
        return Row(**head, error=str(exc) or type(exc).__name__,
                   wall_s=time.perf_counter() - start)
    par = s.get("parameters") or {}
    true = par.get("true")
    return Row(**head, **{name: _figure(s, name) for name in FIGURES},
               parameter_names=tuple(par.get("names") or ()),
               parameter_true=None if true is None else
               tuple(None if v is None else float(v) for v in true),
               parameter_final=tuple(float(v) for v in par.get("estimate_final") or ()),
               wall_s=time.perf_counter() - start)


# -- the aggregate ------------------------------------------------------------------
@dataclass(frozen=True)
class Aggregate:
    """One controller on one case: ``n`` points that ran (over the seeds), ``failed``
    that did not, and the median and worst (largest) of each :data:`AGGREGATED` figure
    over the ``n`` (None where no point has the figure; a non-finite figure, a
    diverged run, counts as +inf)."""

    controller: str
    sensing: str
    values: Values
    n: int
    failed: int
    median: dict[str, float | None]
    worst: dict[str, float | None]


def _stat(xs: list[float]) -> tuple[float | None, float | None]:
    if not xs:
        return None, None
    a = np.array([x if math.isfinite(x) else math.inf for x in xs])
    return float(np.median(a)), float(np.max(a))


def aggregate(rows: Sequence[Row]) -> tuple[Aggregate, ...]:
    """Median and worst per (controller, case), in the order the rows first name them."""
    groups: dict[tuple[str, str, Values], list[Row]] = {}
    for r in rows:
        groups.setdefault((r.controller, *r.case), []).append(r)
    out = []
    for (controller, sensing, values), rs in groups.items():
        ok = [r for r in rs if r.error is None]
        median, worst = {}, {}
        for name in AGGREGATED:
            median[name], worst[name] = _stat([getattr(r, name) for r in ok
                                               if getattr(r, name) is not None])
        out.append(Aggregate(controller, sensing, values, len(ok), len(rs) - len(ok),
                             median, worst))
    return tuple(out)


@dataclass(frozen=True)
class SweepResult:
    """A finished sweep: the spec, a row per point (in point order) and the aggregate."""

    spec: SweepSpec
    rows: tuple[Row, ...]
    aggregates: tuple[Aggregate, ...]
    wall_s: float = field(default=0.0, compare=False)

    @property
    def failed(self) -> tuple[Row, ...]:
        return tuple(r for r in self.rows if r.error is not None)


# -- running ------------------------------------------------------------------------
def factory_accepts(factory: Callable[..., Any], name: str) -> bool:
    """Whether a plant factory takes the keyword argument ``name`` (True where its
    signature cannot be read: the call will tell)."""
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # no signature to read: let the call decide
        return True
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def prepare(spec: SweepSpec) -> Setup:
    """Check what every point shares, here, before any point runs: the base
    configuration, the plant factory (and that it takes ``overrides`` / ``scenario``
    where the spec needs them), the plant preset and each sensing model.

    Raises
    ------
    ConfigError
        Naming the spec.
    """
    path = Path(spec.config)
    if not path.is_absolute():
        path = PRESET_DIR / f"{spec.config}.toml"
    try:
        doc, source = config_document(path)
        config_from_dict(doc, source)
        factory = load_plant_factory(spec.plant)
    except ConfigError as exc:
        raise ConfigError(f"{spec.source}: {exc}") from exc
    needs = []
    if any(key.startswith("plant.") for key in spec.keys):
        needs.append("overrides")
    if spec.scenario is not None or FAULTS_KEY in spec.keys:
        needs.append("scenario")
    for name in needs:
        if not factory_accepts(factory, name):
            raise ConfigError(f"{spec.source}: the plant factory {spec.plant} takes no "
                              f"{name!r} argument, which this sweep needs")
    setup = Setup(spec.duration_s, spec.plant, spec.plant_params, spec.scenario, doc, source)
    for sensing in spec.sensing:
        try:
            _call_factory(factory, plant_kwargs(setup, sensing, spec.seeds[0], ()))
        except (GatewayError, ValueError) as exc:
            raise ConfigError(f"{spec.source}: plant (sensing {sensing!r}): {exc}") from exc
    for key, values in spec.grid:
        for v in values if key == FAULTS_KEY else ():
            try:
                _call_factory(factory, plant_kwargs(setup, spec.sensing[0], spec.seeds[0],
                                                    ((key, v),)))
            except (GatewayError, ValueError) as exc:
                raise ConfigError(f"{spec.source}: [grid] {key!r}: {exc}") from exc
    return setup


def run_sweep(spec: SweepSpec | str | Path, jobs: int = 1, scheduler: str | None = None,
              progress: Callable[[float], None] | None = None) -> SweepResult:
    """Run every point of a sweep and aggregate.

    Parameters
    ----------
    spec : SweepSpec, str or Path
        The spec, or its file.
    jobs : int
        Points run in parallel in that many processes on this machine.
    scheduler : str, optional
        A Dask scheduler's address (``tcp://host:8786``): the points run on its
        workers, which must be able to import this package (and the plant factory) and
        read the spec's plant and scenario files.
    progress : callable, optional
        Called with the fraction of points done.

    Returns
    -------
    SweepResult
        The same rows, in point order, whichever way the points ran.

    Raises
    ------
    ConfigError
        A bad spec, or a problem every point would have (see :func:`prepare`).
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    start = time.perf_counter()
    setup = prepare(spec)
    rows = parallel_map(run_point, points(spec), jobs, scheduler, progress, setup=setup)
    return SweepResult(spec, tuple(rows), aggregate(rows), time.perf_counter() - start)


# -- output -------------------------------------------------------------------------
def format_value(value: Any) -> str:
    """A swept value as the table shows it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return str(value)


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.3e}"


def table(result: SweepResult) -> str:
    """Fixed-width text: a line per controller and case with the number of points that
    ran (and failed), and the median and worst of max|e|, of max|e| after start-up
    ("late"), of the share of commands at the limit and of the command's chatter
    (standard deviation of its steps, V). Then each distinct error, with its count."""
    keys = result.spec.keys
    head = ["controller", "sensing", *keys, "n", "failed"]
    for name in AGGREGATED:
        head += [f"{_HEADINGS[name]} med", f"{_HEADINGS[name]} worst"]
    body = []
    for a in result.aggregates:
        row = [a.controller, a.sensing, *(format_value(v) for _, v in a.values), str(a.n),
               str(a.failed)]
        for name in AGGREGATED:
            row += [_cell(a.median[name]), _cell(a.worst[name])]
        body.append(row)
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    text = 2 + len(keys)  # left-aligned columns; numbers to the right

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i < text else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    lines = [line(head), *(line(r) for r in body)]
    errors: dict[str, int] = {}
    for r in result.failed:
        errors[r.error or ""] = errors.get(r.error or "", 0) + 1
    if errors:
        lines.append(f"{len(result.failed)} of {len(result.rows)} points failed:")
        lines += [f"  {count:4d} x {message}" for message, count in errors.items()]
    return "\n".join(lines)


def _json_number(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else v


def to_json(result: SweepResult) -> dict[str, Any]:
    """The sweep as JSON data: the spec, a row per point, the aggregate. Non-finite
    numbers (a diverged run) are null."""
    rows = []
    for r in result.rows:
        rows.append({
            "index": r.index, "controller": r.controller, "sensing": r.sensing,
            "seed": r.seed, "values": {k: _thaw(v) for k, v in r.values},
            **{name: _json_number(getattr(r, name)) for name in FIGURES},
            "parameters": {"names": list(r.parameter_names),
                           "true": None if r.parameter_true is None else
                           [_json_number(v) for v in r.parameter_true],
                           "estimate_final": [_json_number(v) for v in r.parameter_final]},
            "error": r.error, "wall_time_s": r.wall_s})
    aggs = [{"controller": a.controller, "sensing": a.sensing,
             "values": {k: _thaw(v) for k, v in a.values}, "n": a.n, "failed": a.failed,
             "median": {k: _json_number(v) for k, v in a.median.items()},
             "worst": {k: _json_number(v) for k, v in a.worst.items()}}
            for a in result.aggregates]
    return {"spec": result.spec.as_dict(), "points": len(result.rows),
            "failed": len(result.failed), "wall_time_s": result.wall_s,
            "rows": rows, "aggregate": aggs}


PLOT_BINS = 10  # a key with more distinct values than this (random draws) is binned


def _dimensions(result: SweepResult) -> list[str]:
    dims = list(result.spec.keys)
    if len(result.spec.sensing) > 1:
        dims.append("sensing")
    return dims or ["seed"]


def _coordinate(row: Row, dim: str) -> Any:
    if dim == "sensing":
        return row.sensing
    if dim == "seed":
        return row.seed
    return dict(row.values)[dim]


_FIGURE_LABELS = {"max_abs_error_rad": "max |e| (rad)",
                  "max_abs_error_after_startup_rad": "max |e| after start-up (rad)",
                  "rms_error_rad": "rms e (rad)", "command_at_limit_share": "share at limit",
                  "command_step_std_v": "chatter (V)", "max_abs_command_v": "max |u| (V)"}


def plot(result: SweepResult, path: str | Path, figure: str = "max_abs_error_rad") -> None:
    """For each swept key (else the sensing models, else the seeds), ``figure`` (log
    axis) against the key's value over all the other swept values: per controller (a
    colour) each point (faint), the median (line) and the worst (markers) at each
    value, or in :data:`PLOT_BINS` bins of equal count where the values are random
    draws. Non-numeric values (booleans, lists, sensing) are categories. Failed points
    are crosses along the bottom; zero or non-finite figures are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if figure not in FIGURES:
        raise ValueError(f"unknown figure {figure!r} (choose from {', '.join(FIGURES)})")
    dims = _dimensions(result)
    ran = [r for r in result.rows if r.error is None]
    shown = [r for r in ran if getattr(r, figure) is not None
             and math.isfinite(getattr(r, figure)) and getattr(r, figure) > 0]
    ncols = min(3, len(dims))
    nrows = math.ceil(len(dims) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 3.8 * nrows),
                             squeeze=False, layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, dim in zip(axes.flat, dims):
        every = [_coordinate(r, dim) for r in result.rows]
        numeric = all(_is_number(c) for c in every)
        categories = list(dict.fromkeys(format_value(c) for c in every))

        def x_of(c: Any) -> float:
            return float(c) if numeric else float(categories.index(format_value(c)))

        for ci, controller in enumerate(result.spec.controllers):
            colour = colours[ci % len(colours)]
            mine = [r for r in shown if r.controller == controller]
            if not mine:
                continue
            xs = np.array([x_of(_coordinate(r, dim)) for r in mine])
            ys = np.array([getattr(r, figure) for r in mine])
            ax.scatter(xs, ys, s=6, color=colour, alpha=0.25, linewidths=0)
            centres, medians, worsts = _profile(xs, ys)
            ax.plot(centres, medians, "-o" if numeric else "o", color=colour,
                    ms=3 if numeric else 5, label=f"{controller} median")
            ax.plot(centres, worsts, "^", color=colour, ms=6, mfc="none",
                    label=f"{controller} worst")
        failed = [x_of(_coordinate(r, dim)) for r in result.failed]
        if failed:
            ax.plot(failed, [0.03] * len(failed), "x", color="k", ms=6,
                    transform=ax.get_xaxis_transform(), label="failed")
        if shown:
            ax.set_yscale("log")
        if numeric:
            values = [float(c) for c in every]
            if min(values) > 0 and max(values) >= 10 * min(values):
                ax.set_xscale("log")
        else:
            ax.set_xticks(range(len(categories)), categories, rotation=20, fontsize=8)
            ax.set_xlim(-0.5, len(categories) - 0.5)
        ax.set_xlabel(dim, fontsize=9)
        ax.set_ylabel(_FIGURE_LABELS.get(figure, figure), fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3, which="both")
    for ax in list(axes.flat)[len(dims):]:
        ax.set_visible(False)
    if shown or result.failed:
        axes.flat[0].legend(fontsize=7)
    n_failed = len(result.failed)
    fig.suptitle(f"{Path(result.spec.source).name}: {len(result.rows)} points, "
                 f"{result.spec.duration_s:g} s each"
                 + (f", {n_failed} failed" if n_failed else ""), fontsize=10)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _profile(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median and worst of ``ys`` at each distinct ``xs``, or per bin of equal count
    (centred on the bin's median x) where there are more than :data:`PLOT_BINS`."""
    order = np.argsort(xs, kind="stable")
    xs, ys = xs[order], ys[order]
    distinct = np.unique(xs)
    if len(distinct) <= PLOT_BINS:
        groups = [xs == x for x in distinct]
        centres = distinct
    else:
        parts = np.array_split(np.arange(len(xs)), PLOT_BINS)
        groups = [np.isin(np.arange(len(xs)), p) for p in parts]
        centres = np.array([np.median(xs[g]) for g in groups])
    return (centres, np.array([np.median(ys[g]) for g in groups]),
            np.array([np.max(ys[g]) for g in groups]))


# -- command line -------------------------------------------------------------------
