"""A chamber pressure transmitter that drifts (a reading wandering slowly off, too slow
to step): found against the flow model through the metering edges' roots, named on the
right side, taken out as it drifts on, and the estimator held
(gateway.supervision.pressure_drift). In simulated time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from simrig import SimRig

from gateway.config import load_config
from gateway.simulate import simulate
from gateway.supervision import PC_DR_EST, PC_DR_MIN, PressureSteps, suspect_free
from gateway.verdict import Cause, verdict
from plant_emulator.faults import Fault, FaultInjector, Scenario
from plant_emulator.sensors import make_plant

RATE_PA_S = 2e4  # 0.1 MPa in 5 s
START_S = 3.0


def _run(target: str | None, seconds: float, check: bool = True, seed: int = 0):
    cfg = load_config("realistic")
    if not check:
        cfg = replace(cfg, supervision=replace(cfg.supervision, pressure_drift_min_pa=0.0))
    faults = () if target is None else (Fault("drift", target, START_S, value=RATE_PA_S),)
    plant = make_plant("realistic", seed, "realistic", faults=Scenario(faults, seed))
    return simulate(cfg, "diarc", plant, seconds, "realistic")


@pytest.mark.parametrize("target", ["pressure_a", "pressure_b"])
def test_a_drift_is_found_on_its_own_side_and_taken_out_as_it_goes_on(target):
    """20 kPa/s from 3 s: found once, on the drifting side, by the time it is 0.15 MPa;
    the loop tracks as a clean run does within 1.5x, where without the check the same
    drift has it an order of magnitude off (the estimates learn the drift)."""
    res = _run(target, 20.0)
    other = "pressure_b" if target == "pressure_a" else "pressure_a"
    assert res.sensor_drifts == {target: 1, other: 0}
    assert res.sensor_steps == {"pressure_a": 0, "pressure_b": 0}
    assert START_S < res.first_sensor_drift_s <= START_S + 7.5
    clean = _run(None, 20.0)
    assert clean.sensor_drifts == {"pressure_a": 0, "pressure_b": 0}
    e = res.tracking()["max_abs_error_rad"]
    assert e <= 1.5 * clean.tracking()["max_abs_error_rad"]
    assert res.tracking()["command_at_limit_share"] == 0.0
    unchecked = _run(target, 20.0, check=False)
    assert unchecked.tracking()["max_abs_error_rad"] >= 10.0 * e


@pytest.mark.parametrize("target, value", [("pressure_a", 2e5), ("pressure_b", 2e5),
                                           ("pressure_b", -1e5)])
def test_an_offset_there_from_the_start_is_found_once_the_spool_went_both_ways(target, value):
    """A transmitter off from the start: the readings' ratios to the modelled spool
    tell the side once the spool has gone both ways; the offset is then taken out to
    within 5 %, and on B (where the unchecked loop falls into a limit cycle) the loop
    tracks."""
    faults = (Fault("offset", target, 0.0, value=value),)
    cfg = load_config("realistic")
    res = simulate(cfg, "diarc", make_plant("realistic", 0, "realistic",
                                            faults=Scenario(faults, 0)), 10.0, "realistic")
    other = "pressure_b" if target == "pressure_a" else "pressure_a"
    assert res.sensor_drifts == {target: 1, other: 0}
    assert res.tracking()["max_abs_error_rad"] <= 3e-4
    assert res.tracking()["command_at_limit_share"] == 0.0


def test_the_offset_follows_the_drift_and_the_estimator_holds():
    """After the drift is found the offset taken out follows it (within 30 % at the last
    move, the means' lag), and the estimates hold: no estimate moves after it."""
    cfg = load_config("realistic")
    from gateway.cycle import ControlCycle
    from gateway.measurement import Measurement

    plant = make_plant("realistic", 0, "realistic", faults=Scenario(
        (Fault("drift", "pressure_a", START_S, value=RATE_PA_S),), 0))
    cycle = ControlCycle(cfg, "diarc")
    T = cfg.loop.period_s
    found = None
    thetas = []
    for k in range(int(round(10.0 / T))):
        r = plant.read()
        out = cycle.step(Measurement(k * T, r.angle_rad, r.velocity_rad_s, r.pressure_a_pa,
                                     r.pressure_b_pa))
        if found is None and cycle.pressure.new_drift() is not None:
            found = k * T
        if found is not None:
            thetas.append(cycle.controller.theta.copy())
        cycle.sent(out.command_v)
        cycle.applied(plant.advance(out.command_v, T))
    assert found is not None and cycle.pressure.drifting == "pressure_a"
    off_a, off_b = cycle.pressure.offsets_pa
    truth = RATE_PA_S * (10.0 - START_S)
    assert off_b == 0.0 and 0.7 * truth <= off_a <= 1.1 * truth
    th = np.array(thetas)
    assert np.all(th == th[0])
    assert not suspect_free(cycle.pressure.pc, 0)


def test_half_way_is_suspect_and_off_is_off():
    """The estimator holds from half the drift taken out; with the check off
    (pressure_drift_min_pa 0) nothing of it holds the estimator."""
    cfg = load_config("realistic")
    steps = PressureSteps(cfg.supervision, cfg.loop.period_s, cfg.safety.command_limit_v)
    assert suspect_free(steps.pc, 0)
    steps.pc[PC_DR_EST] = 0.5 * steps.pc[PC_DR_MIN]
    assert not suspect_free(steps.pc, 0)
    steps.pc[PC_DR_EST] = 0.49 * steps.pc[PC_DR_MIN]
    assert suspect_free(steps.pc, 0)
    off = PressureSteps(replace(cfg.supervision, pressure_drift_min_pa=0.0),
                        cfg.loop.period_s, cfg.safety.command_limit_v)
    assert suspect_free(off.pc, 0)


def test_the_emulator_drifts_a_reading_by_its_rate_from_its_start():
    """The emulator's drift fault: value (Pa/s) times the time since its start, from its
    start to its end; nothing before or after."""
    inj = FaultInjector(Scenario((Fault("drift", "pressure_a", 1.0, 3.0, value=1e4),)),
                        {}, lambda fid, data, c: data)
    seen = []
    for k, t in enumerate((0.5, 1.0, 2.0, 2.5, 3.0)):
        inj.begin_period(k, t)
        seen.append(inj.sensor("pressure_a", 2e6) - 2e6)
        assert inj.sensor("pressure_b", 1e6) == 1e6
    assert seen == [0.0, 0.0, 1e4, 1.5e4, 0.0]


def test_over_the_bus_the_kernel_finds_it_and_the_node_names_it():
    """Two processes' frames in lockstep, the emulator drifting B: the compiled kernel
    serves the loop and finds the drift; the node books its time, GatewayStatus' bit 13
    from then on, the report's counts, the verdict 'sensor corrected'."""
    from hydraulic_hil_dbc.values import FaultFlag

    rig = SimRig(faults=(Fault("drift", "pressure_b", START_S, value=RATE_PA_S),),
                 sensing="realistic", params="realistic", config="realistic")
    rig.run(10.0)
    rep = rig.report()
    loop = rep["loop"]
    assert loop["sensor_drifts"] == {"pressure_a": 0, "pressure_b": 1}
    at = loop["first_events_s"]["sensor_drift"]
    assert START_S < at <= START_S + 7.5
    assert loop["pressure_offsets_pa"]["pressure_b"] > 0.05e6
    flagged = [p.k for p in rig.periods if p.status and p.status[1] & FaultFlag.PRESSURE_OFFSET]
    assert flagged and at * 1e3 - 1 <= min(flagged) <= at * 1e3 + 200
    assert rig.node.kernel.cycles > 5000
    v = verdict(rep)
    assert v.cause is Cause.SENSOR_CORRECTED and "sensor_drifts.pressure_b 1" in v.line
    assert loop["safe_state_entries"] == 0
    rig.close()


def test_a_limit_cycle_under_a_wrong_compressibility_is_no_drift():
    """DARC on the realistic machine (seed 9) limit-cycles with 1/beta a third low: with
    the pressures swinging, that error carries the openings, and read as drifts (0.1-0.3
    MPa, three of them) it took the run from 0.034 to 0.19 rad. Only samples whose flows
    are the displacement's are judged now: the run is as without the check."""
    runs = []
    for check in (True, False):
        cfg = load_config("realistic")
        if not check:
            cfg = replace(cfg, supervision=replace(cfg.supervision, pressure_drift_min_pa=0.0))
        runs.append(simulate(cfg, "darc", make_plant("realistic", 9, "realistic"), 20.0,
                             "realistic"))
    on, off = (r.tracking()["max_abs_error_rad"] for r in runs)
    assert runs[1].tracking()["command_at_limit_share"] > 0.3  # the limit cycle, unchecked
    assert on <= 1.2 * off
