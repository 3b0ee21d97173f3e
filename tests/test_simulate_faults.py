"""The emulator's fault files in simulated time: ``gateway simulate --faults FILE``.

The plant (``plant_emulator.sensors.SensedPlant``, made by ``make_plant(faults=...)``)
applies a scenario's sensor, valve and supply faults at its sample time through the bus
emulator's ``FaultInjector``, so a fault over ``[start_s, end_s)`` hits exactly the
samples a lockstep bus run hits, with the same values; the faults about frames are
refused with one line naming the file and the fault. Nothing sleeps: each test runs a
few simulated seconds at most.
"""

import itertools
import json
import math

import can
import numpy as np
import pytest

from plant_emulator.codec import PlantCodec, load_dbc
from plant_emulator.faults import Fault, ParameterSchedule, Scenario
from plant_emulator.node import Emulator, EmulatorOptions
from plant_emulator.params import ConfigError, load_params
from plant_emulator.sensors import (BUS_ONLY_KINDS, NULL_AFTER_PERIODS, SENSING, SensedPlant,
                                    make_plant)

T = 1e-3  # the default DBC's sample period (s)
_channels = itertools.count()


def write(tmp_path, body: str, name: str = "faults.toml"):
    path = tmp_path / name
    path.write_text(body)
    return path


def command(k: int) -> float:
    """A valve command that moves the boom both ways (V)."""
    return 1.5 * math.sin(2 * math.pi * 0.7 * k * T)


def readings(plant, n: int, u=command) -> list:
    """The readings at samples 0..n-1, the command held over each period."""
    out = []
    for k in range(n):
        out.append(plant.read())
        plant.advance(u(k), T)
    return out


def column(rs: list, name: str) -> np.ndarray:
    return np.array([getattr(r, name) for r in rs])


# -- sensor faults ------------------------------------------------------------------

def test_an_offset_on_pressure_a_shows_in_exactly_its_samples(tmp_path):
    path = write(tmp_path, '[[fault]]\nkind = "offset"\ntarget = "pressure_a"\n'
                           'start_s = 1.0\nend_s = 1.5\nvalue = 2.5e5\n')
    faulty, plain = make_plant("ideal", faults=path), make_plant("ideal")
    a, b = readings(faulty, 1600), readings(plain, 1600)
    t = column(a, "t_s")
    hit = np.flatnonzero(column(a, "pressure_a_pa") != column(b, "pressure_a_pa"))
    assert hit[0] == 1000 and hit[-1] == 1499 and len(hit) == 500  # [1.0, 1.5) s
    assert t[1000] == pytest.approx(1.0) and t[1499] == pytest.approx(1.499)
    assert all(x.pressure_a_pa == y.pressure_a_pa + 2.5e5 for x, y in zip(a[1000:1500],
                                                                         b[1000:1500]))
    # Only the reading: the other signals, the plant and its truth are untouched.
    for name in ("angle_rad", "velocity_rad_s", "pressure_b_pa", "t_s"):
        assert np.array_equal(column(a, name), column(b, name)), name
    assert np.array_equal(faulty.plant.x, plain.plant.x)
    assert faulty.faults_injected == {"offset:pressure_a": 500}
    assert [(e.fault, e.what, e.sample) for e in faulty.fault_events] == [
        ("offset:pressure_a", "start", 1000), ("offset:pressure_a", "end", 1500)]


def test_a_stuck_angle_holds_the_value_it_had_when_it_started(tmp_path):
    path = write(tmp_path, '[[fault]]\nkind = "stuck"\ntarget = "angle"\n'
                           'start_s = 0.5\nend_s = 1.0\n')
    faulty, plain = make_plant("ideal", faults=path), make_plant("ideal")
    a, b = column(readings(faulty, 1200), "angle_rad"), column(readings(plain, 1200), "angle_rad")
    assert np.array_equal(a[:500], b[:500])
    assert np.all(a[500:1000] == b[500])  # the angle read at 0.5 s, held
    assert np.ptp(b[500:1000]) > 1e-3  # while the boom moved
    assert np.array_equal(a[1000:], b[1000:])  # reads again from its end
    assert faulty.faults_injected == {"stuck:angle": 500}


@pytest.mark.parametrize("target, value", [("angle", 20.0), ("pressure_b", -1.0e6)])
def test_out_of_range_reports_its_value(tmp_path, target, value):
    path = write(tmp_path, f'[[fault]]\nkind = "out_of_range"\ntarget = "{target}"\n'
                           f'start_s = 0.2\nend_s = 0.3\nvalue = {value!r}\n')
    name = "angle_rad" if target == "angle" else f"{target}_pa"
    got = column(readings(make_plant("dbc", faults=path), 400), name)
    assert np.all(got[200:300] == value)
    assert np.all(got[:200] != value) and np.all(got[300:] != value)


def test_a_velocity_fault_needs_a_sensed_velocity():
    fault = Fault("offset", "velocity", 0.0, value=0.5)
    sensed = readings(make_plant("ideal", faults=Scenario((fault,))), 5)
    plain = readings(make_plant("ideal"), 5)
    assert [r.velocity_rad_s for r in sensed] == [r.velocity_rad_s + 0.5 for r in plain]
    # The realistic encoder reports no velocity: nothing to fault, None stays None.
    assert all(r.velocity_rad_s is None
               for r in readings(make_plant("realistic", faults=Scenario((fault,))), 5))


def test_noise_draws_from_the_scenario_seed():
    def run(seed):
        scenario = Scenario((Fault("noise", "pressure_a", 0.0, value=1e4),), seed)
        return column(readings(make_plant("ideal", 0, faults=scenario), 50), "pressure_a_pa")

    plain = column(readings(make_plant("ideal"), 50), "pressure_a_pa")
    assert np.array_equal(run(1), run(1)) and not np.array_equal(run(1), run(2))
    assert 3e3 < np.std(run(1) - plain) < 3e4


# -- the valve and the supply -------------------------------------------------------

def test_a_stuck_spool_holds_the_valve_whatever_the_command():
    plant = make_plant("ideal", faults=Scenario((Fault("stuck_spool", "", 0.1, 0.2, value=2.0),)))
    held = []
    for k in range(300):
        assert plant.advance(-1.0, T) == -1.0  # the command it got: what a bus gateway knows
        held.append(plant.valve_v)
    assert held[:100] == [-1.0] * 100 and held[100:200] == [2.0] * 100
    assert held[200:] == [-1.0] * 100


def test_ignored_commands_hold_the_last_one_taken_then_the_valve_nulls_itself():
    plant = make_plant("ideal", faults=Scenario((Fault("ignore_commands", "", 0.1, 0.2),)))
    held = []
    for k in range(300):
        plant.advance(1.0 if k < 100 else 2.0, T)
        held.append(plant.valve_v)
    n = NULL_AFTER_PERIODS - 1  # as the emulator: null in the 10th period without a command
    assert held[:100] == [1.0] * 100
    assert held[100:100 + n] == [1.0] * n and held[100 + n:200] == [0.0] * (100 - n)
    assert held[200:] == [2.0] * 100  # taken again at the fault's end


def test_a_supply_drop_changes_the_plants_supply_for_its_window():
    nominal = load_params("default").supply.supply_pressure_pa
    plant = make_plant("ideal", faults=Scenario((Fault("supply_drop", "", 0.1, 0.2, value=3e6),)))
    supply = []
    for k in range(300):
        plant.read()
        supply.append(plant.plant.supply_pressure_pa)
        plant.advance(1.0, T)
    assert supply[:100] == [nominal] * 100 and supply[100:200] == [3e6] * 100
    assert supply[200:] == [nominal] * 100


def test_the_schedule_comes_with_the_faults(tmp_path):
    path = write(tmp_path, '[[fault]]\nkind = "payload"\nstart_s = 0.1\nvalue = 1.58\n'
                           '[[fault]]\nkind = "offset"\ntarget = "angle"\nvalue = 0.01\n')
    plant = make_plant("ideal", faults=path)
    assert [f.kind for f in plant.schedule.faults] == ["payload"]
    readings(plant, 101)
    assert plant.params.boom.tip_mass_kg == 1.58
    with pytest.raises(ConfigError, match="applies its fault scenario itself"):
        plant.follow(plant.schedule)  # not a plant for the bus emulator: it would twice
    with pytest.raises(ConfigError, match="not both"):
        make_plant("ideal", scenario=path, faults=path)
    with pytest.raises(ConfigError, match="not both"):
        SensedPlant(load_params("default"), SENSING["ideal"], schedule=ParameterSchedule(
            (Fault("payload", value=1.0),)), faults=Scenario((Fault("offset", "angle"),)))


# -- the same samples, the same values as the bus emulator ---------------------------

def test_the_same_readings_as_the_bus_emulator_sends():
    """The emulator stepped by hand (no gateway: the valve holds 0 V, or a stuck spool)
    and the simulated plant, on one scenario: every sample's values are the same."""
    faults = Scenario((Fault("offset", "pressure_a", 0.30, 0.45, value=1e5),
                       Fault("noise", "pressure_b", 0.25, 0.40, value=2e4),
                       Fault("stuck", "angle", 0.32, 0.50),
                       Fault("out_of_range", "velocity", 0.48, 0.49, value=9.0),
                       Fault("stuck_spool", "", 0.20, 0.35, value=1.5),
                       Fault("supply_drop", "", 0.30, 0.40, value=4e6)), seed=7)
    codec = PlantCodec(load_dbc())
    sent = []
    encode_encoder, encode_pressures = codec.encode_encoder, codec.encode_pressures
    codec.encode_encoder = lambda c, a, v: (sent.append([a, v]), encode_encoder(c, a, v))[1]
    codec.encode_pressures = lambda c, p1, p2, ps: (
        sent[-1].extend((p1, p2)), encode_pressures(c, p1, p2, ps))[1]
    bus = can.Bus(interface="virtual", channel=f"simulate-faults-{next(_channels)}")
    try:
        emulator = Emulator(bus, codec, make_plant("ideal"), EmulatorOptions(),
                            clock=lambda: 0.0, faults=faults, stamp_clock=lambda: 0.0)
        assert emulator.period_s == T
        for _ in range(600):
            emulator.send_samples()
            emulator.advance()
    finally:
        bus.shutdown()
    plant = make_plant("ideal", faults=faults)
    ours = [[r.angle_rad, r.velocity_rad_s, r.pressure_a_pa, r.pressure_b_pa]
            for r in readings(plant, 600, lambda k: 0.0)]
    assert ours == sent
    assert np.array_equal(plant.plant.x, emulator.plant.plant.x)  # moved by the stuck spool
    assert abs(plant.plant.x[0] - make_plant("ideal").plant.x[0]) > 1e-3
    assert [(e.fault, e.what, e.sample) for e in plant.fault_events] == [
        (e["fault"], e["what"], e["sample"]) for e in emulator.stats.fault_events]


# -- refused: the faults that need a bus ----------------------------------------------

@pytest.mark.parametrize("kind, target, extra", [
    ("drop", "Encoder", ""), ("silence", "sensors", ""), ("delay", "Pressures", "value = 1\n"),
    ("unknown_frame", "", "frame_id = 0x7F0\n"), ("address_claim", "GATEWAY", ""),
    ("offset", "supply", "value = 1.0\n")])
def test_a_fault_that_needs_a_bus_is_refused_naming_the_file_and_the_fault(
        tmp_path, kind, target, extra):
    body = '[[fault]]\nkind = "offset"\ntarget = "angle"\nvalue = 0.1\n'
    body += f'[[fault]]\nkind = "{kind}"\n' + (f'target = "{target}"\n' if target else "") + extra
    path = write(tmp_path, body)
    label = f"{kind}:{target}" if target else kind
    with pytest.raises(ConfigError) as err:
        make_plant("ideal", faults=path)
    message = str(err.value)
    assert message.startswith(f"{path}: fault[1] {label} ")
    assert "needs a bus" in message and "plant-emulator run --faults" in message
    assert "\n" not in message
    # The bus emulator's plant (scenario=) still takes it: the emulator applies the rest.
    make_plant("ideal", scenario=path)


def test_every_frame_kind_is_refused():
    for kind in BUS_ONLY_KINDS:
        fault = Fault(kind, "GATEWAY" if kind == "address_claim" else
                      "" if kind == "unknown_frame" else "Encoder", value=1.0)
        with pytest.raises(ConfigError, match=f"fault\\[0\\] {kind}.*needs a bus"):
            make_plant("ideal", faults=Scenario((fault,)))


# -- the command line ---------------------------------------------------------------

def test_gateway_simulate_takes_the_fault_file(tmp_path, capsys):
    from gateway.cli import main

    path = write(tmp_path, '[[fault]]\nkind = "offset"\ntarget = "pressure_a"\n'
                           'start_s = 1.0\nend_s = 1.5\nvalue = 1e5\n'
                           '[[fault]]\nkind = "stuck"\ntarget = "angle"\nstart_s = 1.8\n')
    out = tmp_path / "run.json"
    assert main(["simulate", "--faults", str(path), "--duration", "2",
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "faults injected (samples in force): offset:pressure_a 500, stuck:angle 200" \
        in printed
    doc = json.loads(out.read_text())
    assert doc["faults_injected"] == {"offset:pressure_a": 500, "stuck:angle": 200}
    # --scenario is the same option.
    alias = tmp_path / "alias.json"
    assert main(["simulate", "--scenario", str(path), "--duration", "2",
                 "--json", str(alias)]) == 0
    assert json.loads(alias.read_text())["faults_injected"] == doc["faults_injected"]
    # Without a fault file, no such entry.
    plain = tmp_path / "plain.json"
    assert main(["simulate", "--duration", "0.1", "--json", str(plain)]) == 0
    assert "faults_injected" not in json.loads(plain.read_text())


def test_gateway_simulate_refuses_a_frame_fault_in_one_line(tmp_path, capsys):
    from gateway.cli import main

    path = write(tmp_path, '[[fault]]\nkind = "drop"\ntarget = "Encoder"\nrate = 0.2\n')
    assert main(["simulate", "--faults", str(path), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: fault[0] drop:Encoder acts on frames: it needs "
                          f"a bus (plant-emulator run --faults {path}")
    assert err.count("\n") == 1
