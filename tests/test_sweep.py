"""``gateway sweep``: spec parsing and its errors, expansion, the aggregate, identical
results from one process, a process pool and a Dask cluster, error rows, outputs."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from gateway.config import ConfigError, GatewayError
from gateway.sweep import (AGGREGATED, Point, Range, Row, SweepResult, aggregate, cases,
                           draws, load_spec, plant_kwargs, points, prepare, run_point,
                           run_sweep, spec_from_dict, table, to_json, with_duration)
from gateway.sweep import plot as plot_sweep

SWEEPS = Path(__file__).resolve().parents[1] / "gateway" / "sweeps"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BASE = """
[sweep]
duration_s = 2.0
controllers = ["diarc", "darc"]
sensing = ["realistic"]
seeds = 2
"""

SMALL = BASE + """
[grid]
"plant.boom.tip_mass_kg" = [0.5, 1.0]
"""


def plain_factory(sensing: str, seed: int, params: str | None):
    """A plant factory of the old signature: no overrides, no scenario."""
    from plant_emulator.sensors import make_plant

    return make_plant(sensing=sensing, seed=seed, params=params)


# -- parsing -------------------------------------------------------------------------
def test_full_spec_parses_and_resolves_paths_against_its_folder(tmp_path):
    sub = tmp_path / "specs"
    sub.mkdir()
    (sub / "plant.toml").write_text("")
    (sub / "faults.toml").write_text("")
    (sub / "gw.toml").write_text("")
    spec = load_spec(write(sub / "s.toml", """
[sweep]
duration_s = 5
controllers = "darc"
sensing = ["ideal", "dbc"]
seeds = [3, 7]
plant_params = "plant.toml"
config = "gw.toml"
scenario = "faults.toml"
plant = "plant_emulator.sensors:make_plant"
[grid]
"plant.valve.spool_dynamics" = [true, false]
"config.darc.gamma_z3" = [[0.0, 0.0, 0.0], [1e-14, 0.0, 0.0]]
[random]
n = 3
seed = 4
"config.loop.period_s" = [0.001, 0.002]
"plant.cylinder.leakage_m3_s_pa" = { log_uniform = [1e-15, 1e-13] }
"""))
    assert spec.source == str(sub / "s.toml")
    assert spec.duration_s == 5.0 and isinstance(spec.duration_s, float)
    assert spec.controllers == ("darc",) and spec.sensing == ("ideal", "dbc")
    assert spec.seeds == (3, 7)
    assert spec.plant_params == str(sub / "plant.toml")
    assert spec.config == str(sub / "gw.toml") and spec.scenario == str(sub / "faults.toml")
    assert spec.grid == (("plant.valve.spool_dynamics", (True, False)),
                         ("config.darc.gamma_z3", ((0.0, 0.0, 0.0), (1e-14, 0.0, 0.0))))
    assert spec.ranges == (Range("config.loop.period_s", 0.001, 0.002),
                           Range("plant.cylinder.leakage_m3_s_pa", 1e-15, 1e-13, log=True))
    assert (spec.random_n, spec.random_seed) == (3, 4)
    assert spec.keys == ("plant.valve.spool_dynamics", "config.darc.gamma_z3",
                         "config.loop.period_s", "plant.cylinder.leakage_m3_s_pa")
    doc = spec.as_dict()
    json.dumps(doc)
    assert doc["grid"]["config.darc.gamma_z3"][1] == [1e-14, 0.0, 0.0]


def test_defaults(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", '[sweep]\nduration_s = 1\ncontrollers = ["diarc"]\n'))
    assert spec.sensing == ("ideal",) and spec.seeds == (0,)
    assert spec.plant_params is None and spec.config == "default" and spec.scenario is None
    assert spec.plant == "plant_emulator.sensors:make_plant"
    assert spec.grid == () and spec.ranges == () and spec.keys == ()
    assert cases(spec) == [()] and len(points(spec)) == 1


def test_spec_from_a_dict():
    spec = spec_from_dict({"sweep": {"duration_s": 1, "controllers": ["diarc"]},
                           "grid": {"config.diarc.k1": [30.0, 40.0]}}, "inline")
    assert spec.source == "inline" and len(points(spec)) == 2
    with pytest.raises(ConfigError, match="^inline: \\[sweep\\]: missing key 'controllers'$"):
        spec_from_dict({"sweep": {"duration_s": 1}}, "inline")


def test_shipped_specs_parse():
    seeds = load_spec(SWEEPS / "seeds.toml")
    assert len(points(seeds)) == 60 and seeds.seeds == tuple(range(10))
    assert seeds.sensing == ("ideal", "realistic")
    assert seeds.controllers == ("diarc", "darc", "pid")
    realistic = load_spec(SWEEPS / "realistic.toml")
    assert realistic.plant_params == "realistic" and len(points(realistic)) == 54
    from gateway.config import PRESET_DIR  # the gateway preset for that machine, if any

    assert realistic.config == ("realistic" if (PRESET_DIR / "realistic.toml").exists()
                                else "default")
    assert seeds.config == "default"
    for spec in (seeds, realistic):
        prepare(spec)  # the base configuration, the plant factory and preset all load
    moves, changes = load_spec(SWEEPS / "moves.toml"), load_spec(SWEEPS / "payload_changes.toml")
    assert len(points(moves)) == 120 and len(points(changes)) == 60
    prepare(changes)  # every case's faults parse


@pytest.mark.parametrize("text, message", [
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\n[grd]\n", "unknown table [grd]"),
    ("[grid]\n'plant.boom.tip_mass_kg' = [1.0]\n", "missing table [sweep]"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nseed = 1\n", "[sweep]: unknown key 'seed'"),
    ("[sweep]\ncontrollers = ['diarc']\n", "[sweep]: missing key 'duration_s'"),
    ("[sweep]\nduration_s = 1\n", "[sweep]: missing key 'controllers'"),
    ("[sweep]\nduration_s = 0\ncontrollers = ['diarc']\n", "duration_s must be a positive"),
    ("[sweep]\nduration_s = 'long'\ncontrollers = ['diarc']\n", "duration_s must be a positive"),
    ("[sweep]\nduration_s = inf\ncontrollers = ['diarc']\n", "duration_s must be a positive"),
    ("[sweep]\nduration_s = true\ncontrollers = ['diarc']\n", "duration_s must be a positive"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['mpc']\n", "unknown controller 'mpc'"),
    ("[sweep]\nduration_s = 1\ncontrollers = []\n", "controllers must be a name or a non-empty"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['darc', 'darc']\n", "controllers names one twice"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nsensing = [1]\n",
     "sensing must be a name or a non-empty list"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nseeds = 0\n", "seeds must be at least 1"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nseeds = [-1]\n", "seeds must be a count"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nseeds = [1, 1]\n", "names a seed twice"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nseeds = 1.5\n", "seeds must be a count"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nplant = 'make_plant'\n",
     "plant must be given as module:factory"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nconfig = 'nosuch'\n",
     "config: unknown preset 'nosuch'"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nconfig = 'gw.toml'\n",
     "config: no such file"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nplant_params = 'p.toml'\n",
     "plant_params: no such file"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nplant_params = 3\n",
     "plant_params must be a preset name or a file name"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nscenario = 'f.toml'\n",
     "scenario: no such file"),
    ("[sweep]\nduration_s = 1\ncontrollers = ['diarc']\nscenario = 1\n",
     "scenario must be a file name"),
    (BASE + "grid = 1\n", "[sweep]: unknown key 'grid'"),
    (BASE + "[grid]\n'boom.tip_mass_kg' = [1.0]\n", "must be plant.SECTION.KEY, config.SECTION.KEY or scenario.faults"),
    (BASE + "[grid]\n'plant.boom' = [1.0]\n", "must be plant.SECTION.KEY"),
    (BASE + "[grid]\n'plant.boom.tip.mass' = [1.0]\n", "must be plant.SECTION.KEY"),
    (BASE + "[grid]\n'config.looop.period_s' = [1.0]\n", "has no section [looop]"),
    (BASE + "[grid]\n'config.loop.periods' = [1.0]\n", "[loop] has no key 'periods'"),
    (BASE + "[grid]\n'plant.boom.tip_mass_kg' = 1.0\n", "must be a non-empty list of values"),
    (BASE + "[grid]\n'plant.boom.tip_mass_kg' = []\n", "must be a non-empty list of values"),
    (BASE + "[grid]\n'plant.boom.tip_mass_kg' = [1.0, 2.0, 1.0]\n", "gives the value 1.0 twice"),
    (BASE + "[grid]\n'plant.boom.tip_mass_kg' = [{a = 1}]\n", "got a table"),
    (BASE + "[random]\nseed = 1\n'plant.boom.tip_mass_kg' = [0, 1]\n", "n (the number of draws)"),
    (BASE + "[random]\nn = 0\n'plant.boom.tip_mass_kg' = [0, 1]\n", "n (the number of draws)"),
    (BASE + "[random]\nn = true\n'plant.boom.tip_mass_kg' = [0, 1]\n", "n (the number of draws)"),
    (BASE + "[random]\nn = 2\nseed = -1\n'plant.boom.tip_mass_kg' = [0, 1]\n",
     "seed must be an integer >= 0"),
    (BASE + "[random]\nn = 2\n", "[random] draws no key"),
    (BASE + "[random]\nn = 2\n'plant.boom.tip_mass_kg' = [0, 1, 2]\n", "must be [lo, hi]"),
    (BASE + "[random]\nn = 2\n'plant.boom.tip_mass_kg' = ['a', 'b']\n", "must be [lo, hi]"),
    (BASE + "[random]\nn = 2\n'plant.boom.tip_mass_kg' = [1, 1]\n", "lo must be below hi"),
    (BASE + "[random]\nn = 2\n'plant.boom.tip_mass_kg' = {normal = [0, 1]}\n",
     "uniform, log_uniform"),
    (BASE + "[random]\nn = 2\n'plant.boom.tip_mass_kg' = {log_uniform = [0, 1]}\n",
     "log_uniform needs 0 < lo"),
    (BASE + "[random]\nn = 2\n'config.darc.gamma_z3' = [0, 1]\n", "is a list"),
    (BASE + "[grid]\n'plant.boom.tip_mass_kg' = [1.0]\n[random]\nn = 2\n"
            "'plant.boom.tip_mass_kg' = [0, 1]\n", "in both [grid] and [random]"),
    ("[sweep\n", "invalid TOML"),
])
def test_spec_errors_are_one_line_naming_the_file_and_key(tmp_path, text, message):
    path = write(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError) as info:
        load_spec(path)
    msg = str(info.value)
    assert message in msg and str(path) in msg and "\n" not in msg, msg


def test_missing_spec_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read sweep spec .*nope.toml"):
        load_spec(tmp_path / "nope.toml")


@pytest.mark.parametrize("extra, message", [
    ("plant_params = 'nosuch'\n", "unknown preset 'nosuch'"),
    ("sensing = ['sonar']\n", "plant (sensing 'sonar'): unknown sensing model 'sonar'"),
    ("plant = 'no_such_module:make'\n", "cannot load plant 'no_such_module:make'"),
    (f"plant = '{__name__}:plain_factory'\n[grid]\n'plant.boom.tip_mass_kg' = [1.0]\n",
     "takes no 'overrides' argument"),
])
def test_problems_of_every_point_raise_before_any_runs(tmp_path, extra, message):
    path = write(tmp_path / "s.toml", "[sweep]\nduration_s = 1\ncontrollers = ['diarc']\n"
                                      + extra)
    with pytest.raises(ConfigError) as info:
        run_sweep(path)
    assert message in str(info.value) and str(path) in str(info.value), str(info.value)


def test_bad_jobs_and_duration(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", BASE))
    with pytest.raises(ConfigError, match="--jobs must be at least 1"):
        run_sweep(spec, jobs=0)
    with pytest.raises(ConfigError, match="--duration must be a positive"):
        with_duration(spec, -1.0)
    assert with_duration(spec, 3).duration_s == 3.0


def test_a_factory_without_overrides_serves_a_sweep_that_needs_none(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", BASE.replace("seeds = 2", "seeds = 1")
                           + f"plant = '{__name__}:plain_factory'\n"
                           + "[grid]\n'config.diarc.k1' = [30.0, 40.0]\n"))
    result = run_sweep(spec)
    assert len(result.rows) == 4 and not result.failed


# -- expansion -----------------------------------------------------------------------
def test_grid_times_random_times_sensing_seeds_controllers(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", """
[sweep]
duration_s = 1
controllers = ["diarc", "darc"]
sensing = ["ideal", "realistic"]
seeds = 3
[grid]
"plant.boom.tip_mass_kg" = [0.5, 1.0, 1.58]
"config.loop.period_s" = [0.001, 0.002]
[random]
n = 4
seed = 1
"plant.valve.spool_natural_frequency_hz" = [40.0, 120.0]
"plant.cylinder.leakage_m3_s_pa" = { log_uniform = [1e-15, 1e-13] }
"""))
    cs = cases(spec)
    assert len(cs) == 3 * 2 * 4
    assert len(set(cs)) == len(cs)
    ps = points(spec)
    assert len(ps) == len(cs) * 2 * 3 * 2
    assert [p.index for p in ps] == list(range(len(ps)))
    # nesting: case, sensing, seed, controller
    assert [(p.sensing, p.seed, p.controller) for p in ps[:4]] == [
        ("ideal", 0, "diarc"), ("ideal", 0, "darc"), ("ideal", 1, "diarc"), ("ideal", 1, "darc")]
    assert all(p.values == cs[0] for p in ps[:12]) and ps[12].values == cs[1]
    assert [k for k, _ in cs[0]] == list(spec.keys)
    # the grid's product, each grid case with the same 4 draws
    grid_part = [c[:2] for c in cs]
    assert grid_part[0] == (("plant.boom.tip_mass_kg", 0.5), ("config.loop.period_s", 0.001))
    assert grid_part[4] == (("plant.boom.tip_mass_kg", 0.5), ("config.loop.period_s", 0.002))
    assert grid_part[-1] == (("plant.boom.tip_mass_kg", 1.58), ("config.loop.period_s", 0.002))
    assert [c[2:] for c in cs[:4]] == [c[2:] for c in cs[4:8]] == draws(spec)
    for d in draws(spec):
        (_, f), (_, leak) = d
        assert 40.0 <= f <= 120.0 and 1e-15 <= leak <= 1e-13
        assert isinstance(f, float)


def test_random_draws_are_deterministic(tmp_path):
    text = BASE + "[random]\nn = 20\nseed = {seed}\n'plant.boom.tip_mass_kg' = [0.2, 2.0]\n"
    a = load_spec(write(tmp_path / "a.toml", text.format(seed=1)))
    b = load_spec(write(tmp_path / "b.toml", text.format(seed=1)))
    c = load_spec(write(tmp_path / "c.toml", text.format(seed=2)))
    assert draws(a) == draws(b) and points(a) == points(b)
    assert draws(a) != draws(c)
    assert len(set(draws(a))) == 20
    # a log-uniform draw spreads over the decades
    d = load_spec(write(tmp_path / "d.toml", BASE + "[random]\nn = 400\nseed = 0\n"
                        "'plant.cylinder.leakage_m3_s_pa' = {log_uniform = [1e-16, 1e-12]}\n"))
    below = sum(v < 1e-14 for ((_, v),) in draws(d))
    assert 150 < below < 250


# -- the aggregate -------------------------------------------------------------------
def _row(i: int, controller: str, seed: int, mass: float, e: float | None,
         error: str | None = None, **figures: float) -> Row:
    return Row(i, controller, "realistic", seed, (("plant.boom.tip_mass_kg", mass),),
               max_abs_error_rad=e, error=error, **figures)


def test_aggregate_median_and_worst_on_known_rows():
    rows = [
        _row(0, "diarc", 0, 0.5, 1.0, command_at_limit_share=0.0),
        _row(1, "diarc", 1, 0.5, 3.0, command_at_limit_share=0.5),
        _row(2, "diarc", 2, 0.5, 2.0, command_at_limit_share=0.25),
        _row(3, "diarc", 3, 0.5, None, error="boom"),
        _row(4, "darc", 0, 0.5, 5.0),
        _row(5, "darc", 1, 0.5, 7.0),
        _row(6, "diarc", 0, 1.0, float("nan")),  # diverged: the worst
        _row(7, "diarc", 1, 1.0, 1.0),
        _row(8, "darc", 0, 1.0, None, error="bad"),
    ]
    aggs = aggregate(rows)
    assert [(a.controller, a.values[0][1], a.n, a.failed) for a in aggs] == [
        ("diarc", 0.5, 3, 1), ("darc", 0.5, 2, 0), ("diarc", 1.0, 2, 0), ("darc", 1.0, 0, 1)]
    a = aggs[0]
    assert a.median["max_abs_error_rad"] == 2.0 and a.worst["max_abs_error_rad"] == 3.0
    assert a.median["command_at_limit_share"] == 0.25
    assert a.worst["command_at_limit_share"] == 0.5
    assert a.median["command_step_std_v"] is None and a.worst["command_step_std_v"] is None
    assert aggs[1].median["max_abs_error_rad"] == 6.0 and aggs[1].worst["max_abs_error_rad"] == 7.0
    assert aggs[2].worst["max_abs_error_rad"] == math.inf
    assert set(aggs[3].median) == set(AGGREGATED) and aggs[3].median["max_abs_error_rad"] is None
    # rows compare equal without their wall time, NaN included
    twin = Row(6, "diarc", "realistic", 0, (("plant.boom.tip_mass_kg", 1.0),),
               max_abs_error_rad=float("nan"), parameter_final=(float("nan"), 1.0),
               wall_s=9.0)
    assert twin == Row(6, "diarc", "realistic", 0, (("plant.boom.tip_mass_kg", 1.0),),
                       max_abs_error_rad=float("nan"), parameter_final=(float("nan"), 1.0))
    assert twin != rows[6] and hash(twin) == hash(replace(twin, wall_s=0.0))
    # seeds are not part of the case; sensing is
    other = [Row(9, "diarc", "ideal", 0, (("plant.boom.tip_mass_kg", 0.5),),
                 max_abs_error_rad=1.0)]
    assert len(aggregate(rows + other)) == 5

    from gateway.sweep import SweepSpec

    spec = SweepSpec("known.toml", 1.0, ("diarc", "darc"), ("realistic",), (0, 1, 2, 3),
                     grid=(("plant.boom.tip_mass_kg", (0.5, 1.0)),))
    result = SweepResult(spec, tuple(rows), aggs)
    text = table(result)
    lines = text.splitlines()
    assert "plant.boom.tip_mass_kg" in lines[0] and "max|e| med" in lines[0]
    assert len({len(line) for line in lines[:5]}) <= 2  # fixed width (rstrip of the last)
    assert "2.000e+00" in lines[1] and "3.000e+00" in lines[1] and "inf" in lines[3]
    assert "2 of 9 points failed:" in text and "1 x boom" in text and "1 x bad" in text
    doc = to_json(result)
    json.dumps(doc, allow_nan=False)  # strict JSON: the diverged run is null
    assert doc["rows"][6]["max_abs_error_rad"] is None
    assert doc["aggregate"][2]["worst"]["max_abs_error_rad"] is None
    assert doc["aggregate"][0]["median"]["max_abs_error_rad"] == 2.0
    assert doc["failed"] == 2 and doc["points"] == 9


# -- running -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """8 points of 2 s: 2 payloads x 2 seeds x 2 controllers, realistic sensing."""
    return write(tmp_path_factory.mktemp("sweep") / "small.toml", SMALL)


@pytest.fixture(scope="module")
def serial(small) -> SweepResult:
    return run_sweep(small)


def test_one_point_runs_as_simulate_does(small, serial):
    from gateway.config import load_config
    from gateway.simulate import load_plant_factory, simulate

    row = serial.rows[5]  # tip mass 1.0, seed 0, darc
    assert (row.controller, row.seed, row.values) == \
        ("darc", 0, (("plant.boom.tip_mass_kg", 1.0),))
    plant = load_plant_factory("plant_emulator.sensors:make_plant")(
        sensing="realistic", seed=0, params=None, overrides={"boom.tip_mass_kg": 1.0})
    s = simulate(load_config("default"), "darc", plant, 2.0, "realistic").summary()
    assert row.error is None
    assert row.max_abs_error_rad == s["tracking"]["max_abs_error_rad"]
    assert row.rms_error_rad == s["tracking"]["rms_error_rad"]
    assert list(row.parameter_final) == s["parameters"]["estimate_final"]
    assert row.parameter_names == tuple(s["parameters"]["names"])
    assert row.parameter_true[0] == pytest.approx(0.8 ** 2 * (5.0 / 3 + 1.0))  # heavier boom
    assert serial.rows[1].parameter_true[0] == pytest.approx(0.8 ** 2 * (5.0 / 3 + 0.5))


def test_rows_are_seeded_and_cases_differ(serial):
    e = [r.max_abs_error_rad for r in serial.rows]
    assert all(v is not None and 0 < v < 0.05 for v in e)
    assert len(set(e)) == len(e)  # seeds, payloads and controllers all matter
    assert [a.n for a in serial.aggregates] == [2, 2, 2, 2]
    assert [(a.controller, a.values[0][1]) for a in serial.aggregates] == [
        ("diarc", 0.5), ("darc", 0.5), ("diarc", 1.0), ("darc", 1.0)]


def test_two_processes_give_identical_rows(small, serial):
    parallel = run_sweep(small, jobs=2)
    assert parallel.rows == serial.rows
    assert parallel.aggregates == serial.aggregates
    assert table(parallel) == table(serial)


def test_dask_cluster_gives_the_same_table(small, serial):
    distributed = pytest.importorskip("dask.distributed")
    fractions: list[float] = []
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        on_dask = run_sweep(small, scheduler=cluster.scheduler_address,
                            progress=fractions.append)
        assert len(cluster.workers) == 2
    assert table(on_dask) == table(serial)
    assert on_dask.rows == serial.rows
    assert fractions[-1] == 1.0 and len(fractions) == len(serial.rows)


def test_failing_points_become_error_rows(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", """
[sweep]
duration_s = 2.0
controllers = ["diarc"]
sensing = ["ideal"]
[grid]
"config.loop.period_s" = [0.001, 0.1]
"plant.boom.tip_mass_kg" = [0.5, 50.0]
"""))
    result = run_sweep(spec)
    assert len(result.rows) == 4
    ok, bad_mass, bad_period, both = result.rows
    assert ok.error is None and ok.max_abs_error_rad is not None
    assert "no static equilibrium" in bad_mass.error and bad_mass.max_abs_error_rad is None
    assert "filter_time_constant_s must be at least two loop periods" in bad_period.error
    assert both.error is not None
    assert [(a.n, a.failed) for a in result.aggregates] == [(1, 0), (0, 1), (0, 1), (0, 1)]
    assert "3 of 4 points failed" in table(result)
    # a bad value, too
    bad = run_point(Point(0, "diarc", "ideal", 0, (("config.diarc.k1", "stiff"),)),
                    prepare(spec))
    assert "k1 must be a number" in bad.error
    unknown = run_point(Point(0, "diarc", "ideal", 0, (("plant.boom.colour", 1.0),)),
                        prepare(spec))
    assert "unknown plant parameter 'boom.colour'" in unknown.error


def test_shipped_seed_sweep_short(tmp_path):
    """seeds.toml cut to 2 s: ideal sensing has no noise, so its seeds agree."""
    result = run_sweep(with_duration(load_spec(SWEEPS / "seeds.toml"), 2.0), jobs=2)
    assert len(result.rows) == 60 and not result.failed
    for controller in ("diarc", "darc", "pid"):
        ideal = {r.max_abs_error_rad for r in result.rows
                 if r.sensing == "ideal" and r.controller == controller}
        noisy = {r.max_abs_error_rad for r in result.rows
                 if r.sensing == "realistic" and r.controller == controller}
        assert len(ideal) == 1 and len(noisy) == 10
    assert [a.n for a in result.aggregates] == [10] * 6


# -- outputs and the command line ----------------------------------------------------
def _cli(argv: list[str]) -> int:
    from gateway.cli import build_parser
    from gateway.commands import cmd_sweep

    return cmd_sweep(build_parser("sweep").parse_args(argv))


def test_cli_writes_table_json_and_plot(small, serial, tmp_path, capsys):
    js, png = tmp_path / "out" / "s.json", tmp_path / "out" / "s.png"
    assert _cli(["sweep", str(small), "--json", str(js), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert out.strip() == table(serial)
    doc = json.loads(js.read_text())
    assert doc["points"] == 8 and doc["failed"] == 0 and len(doc["aggregate"]) == 4
    assert doc["rows"][5]["values"] == {"plant.boom.tip_mass_kg": 1.0}
    assert doc["rows"][5]["max_abs_error_rad"] == serial.rows[5].max_abs_error_rad
    assert doc["spec"]["grid"] == {"plant.boom.tip_mass_kg": [0.5, 1.0]}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_cli_duration_quiet_and_exit_codes(tmp_path, capsys):
    spec = write(tmp_path / "s.toml", """
[sweep]
duration_s = 20.0
controllers = ["diarc"]
[grid]
"config.loop.period_s" = [0.001, 0.1]
""")
    js = tmp_path / "s.json"
    assert _cli(["sweep", str(spec), "--duration", "1.5", "--quiet", "--json", str(js)]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and "error: 1 of 2 points failed" in captured.err
    doc = json.loads(js.read_text())
    assert doc["spec"]["duration_s"] == 1.5 and doc["rows"][1]["error"]
    everything_fails = write(tmp_path / "f.toml", """
[sweep]
duration_s = 1.0
controllers = ["diarc"]
[grid]
"config.loop.period_s" = [0.1, 0.2]
""")
    with pytest.raises(GatewayError, match="every point failed: .*filter_time_constant_s"):
        _cli(["sweep", str(everything_fails)])
    with pytest.raises(ConfigError, match="--duration must be a positive"):
        _cli(["sweep", str(spec), "--duration", "0"])


def test_plot_of_random_and_categorical_keys(tmp_path):
    spec = load_spec(write(tmp_path / "s.toml", """
[sweep]
duration_s = 2.0
controllers = ["diarc", "darc"]
sensing = ["realistic"]
[grid]
"plant.valve.spool_dynamics" = [false, true]
[random]
n = 11
seed = 3
"config.diarc.k1" = [30.0, 50.0]
"""))
    result = run_sweep(spec, jobs=2)
    assert len(result.rows) == 2 * 11 * 2 and not result.failed
    out = tmp_path / "p.svg"
    plot_sweep(result, out)
    assert out.read_text().lstrip().startswith("<?xml") and out.stat().st_size > 20_000
    with pytest.raises(ValueError, match="unknown figure"):
        plot_sweep(result, tmp_path / "q.png", figure="nonsense")


def test_scenario_relative_to_the_spec_reaches_the_plant(tmp_path):
    (tmp_path / "load.toml").write_text(
        '[[fault]]\nkind = "load_torque"\nstart_s = 0.5\nvalue = 15.0\n')
    text = ("[sweep]\nduration_s = 2.0\ncontrollers = ['diarc']\nsensing = ['ideal']\n"
            "scenario = '{}'\n")
    with_load = run_sweep(load_spec(write(tmp_path / "a.toml", text.format("load.toml"))))
    without = run_sweep(load_spec(write(tmp_path / "b.toml", text.format(""))))
    assert with_load.spec.scenario == str(tmp_path / "load.toml")
    assert not with_load.failed and not without.failed
    assert with_load.rows[0].max_abs_error_rad > 2 * without.rows[0].max_abs_error_rad
    refused = write(tmp_path / "c.toml", text.format("load.toml")
                    + f"plant = '{__name__}:plain_factory'\n")
    with pytest.raises(ConfigError, match="takes no 'scenario' argument"):
        run_sweep(refused)


def test_payload_changes_swept_as_fault_lists_reach_the_plant(tmp_path):
    """``"scenario.faults"`` in [grid]: each value one case's scheduled plant events in
    --fault's form; the plant factory gets them as its scenario, the rows differ by
    them, and a bad one is refused before any point runs."""
    text = ("[sweep]\nduration_s = 2.0\ncontrollers = ['diarc']\nsensing = ['ideal']\n"
            "[grid]\n\"scenario.faults\" = {}\n")
    spec = load_spec(write(tmp_path / "a.toml", text.format(
        '[[], "load_torque@0.5,value=15", ["payload@0.5-1.5,value=1.58"]]')))
    assert len(points(spec)) == 3
    setup = prepare(spec)
    kwargs = [plant_kwargs(setup, "ideal", 0, p.values) for p in points(spec)]
    assert [k["scenario"] for k in kwargs] == [[], ["load_torque@0.5,value=15"],
                                               ["payload@0.5-1.5,value=1.58"]]
    result = run_sweep(spec)
    assert not result.failed
    quiet, load, payload = (r.max_abs_error_rad for r in result.rows)
    assert load > 2 * quiet and payload > quiet
    assert "[payload@0.5-1.5,value=1.58]" in table(result)
    for value, message in (('["payload@x"]', "times must be numbers"),
                           ("[[1.5]]", "a list of --fault texts")):
        with pytest.raises(ConfigError, match=message):
            run_sweep(write(tmp_path / "b.toml", text.format(value)))
    (tmp_path / "load.toml").write_text("")
    with pytest.raises(ConfigError, match="give one"):
        load_spec(write(tmp_path / "c.toml", text.format('[["payload@1,value=1"]]')
                        .replace("[grid]", "scenario = 'load.toml'\n[grid]")))
    with pytest.raises(ConfigError, match="not drawn in \\[random\\]"):
        load_spec(write(tmp_path / "d.toml", text.split("[grid]")[0]
                        + '[random]\nn = 2\n"scenario.faults" = [0, 1]\n'))
