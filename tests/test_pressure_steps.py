"""A chamber pressure transmitter whose reading steps (an offset appearing, going): found
against the flow model, named, taken out; the loop stays in control and the estimator
does not learn the fault (gateway.supervision.PressureSteps). In simulated time."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from simrig import SimRig

from gateway.config import load_config
from gateway.cycle import ControlCycle
from gateway.measurement import Measurement
from gateway.supervision import PC_VAR, PressureSteps
from gateway.verdict import Cause, verdict
from plant_emulator.faults import Fault
from plant_emulator.sensors import make_plant


def _closed_loop(faults, seconds: float, seed: int = 0, check: bool = True):
    """The gateway's cycle against the realistic plant, in simulated time; the sensor
    faults applied by the plant (gateway simulate --faults); ``check`` False: the
    pressure step check off."""
    cfg = load_config("realistic")
    if not check:
        cfg = replace(cfg, supervision=replace(cfg.supervision, pressure_step_min_pa=0.0))
    from plant_emulator.faults import Scenario

    plant = make_plant("realistic", seed, "realistic", faults=Scenario(tuple(faults), seed))
    cycle = ControlCycle(cfg, "diarc")
    T = cfg.loop.period_s
    steps = []
    for k in range(int(round(seconds / T))):
        r = plant.read()
        out = cycle.step(Measurement(k * T, r.angle_rad, r.velocity_rad_s, r.pressure_a_pa,
                                     r.pressure_b_pa))
        if out.sensed.stepped:
            steps.append((k * T, out.sensed.stepped, cycle.pressure.offsets_pa))
        cycle.sent(out.command_v)
        cycle.applied(plant.advance(out.command_v, T))
    return cycle, plant, steps


@pytest.mark.parametrize("target, value", [("pressure_a", 5e5), ("pressure_b", -5e5),
                                           ("pressure_a", -2.5e5)])
def test_an_offset_is_found_at_once_taken_out_and_gone_with_it(target, value):
    """The offset's first sample is found, named and taken out to within 10 %; when
    the offset goes, the reading is back to no offset at all."""
    cycle, plant, steps = _closed_loop((Fault("offset", target, 3.0, 4.0, value=value),), 4.5)
    assert [(t, s) for t, s, _ in steps] == [(pytest.approx(3.0), target),
                                            (pytest.approx(4.0), target)]
    side = 0 if target == "pressure_a" else 1
    found = steps[0][2][side]
    assert found == pytest.approx(value, rel=0.1)
    assert steps[0][2][1 - side] == 0.0
    assert steps[1][2] == (0.0, 0.0)
    assert cycle.pressure.steps[target] == 2


def test_a_clean_run_finds_no_step():
    cycle, _, steps = _closed_loop((), 6.0)
    assert steps == [] and cycle.pressure.offsets_pa == (0.0, 0.0)
    assert cycle.pressure.pc[PC_VAR] > 0.0  # it judged the samples


def test_a_real_load_step_is_not_a_sensor_step():
    """A payload picked up and a torque push move both pressures as the flow model
    says: no step is found."""
    _, _, steps = _closed_loop((Fault("payload", "", 2.0, 4.0, value=1.58),
                                Fault("load_torque", "", 3.0, value=10.0)), 5.0)
    assert steps == []


def test_the_estimates_do_not_learn_the_offset():
    """A 0.5 MPa offset on A for 4 s of a 12 s run: I, f, Bf and 1/beta end within 10 %
    of the truth; without the check the offset drags them far off."""
    fault = (Fault("offset", "pressure_a", 4.0, 8.0, value=5e5),)
    hit, plant, _ = _closed_loop(fault, 12.0)
    blind, _, _ = _closed_loop(fault, 12.0, check=False)
    truth = np.array(list(plant.true_parameters().values()))
    err = [abs(c.controller.theta[j] / truth[j] - 1.0) for c in (hit, blind)
           for j in (0, 1, 2, 5)]  # I, f, Bf, 1/beta
    assert max(err[:4]) <= 0.10, err[:4]
    assert max(err[4:]) > 0.2, err[4:]


def test_the_check_off_takes_nothing_out():
    cfg = load_config("realistic")
    off = replace(cfg, supervision=replace(cfg.supervision, pressure_step_min_pa=0.0))
    steps = PressureSteps(off.supervision, off.loop.period_s, off.safety.command_limit_v)
    cycle = ControlCycle(off, "diarc")
    act = cycle.actuator.constants
    for k in range(300):
        which, p1, p2 = steps.check(act, 3e6 + (5e5 if k > 200 else 0.0), 2e6, 0.5, 1.0,
                                    1e-9, 7e6, 1)
        assert which is None and p1 == 3e6 + (5e5 if k > 200 else 0.0)


def test_a_lost_sample_or_a_rail_is_not_judged():
    """After samples lost on the bus (steps > 1), or with a reading at a rail, the
    difference is not judged: no step, and the offsets in force still taken out."""
    cfg = load_config("realistic")
    cycle = ControlCycle(cfg, "diarc")
    act, chk = cycle.actuator.constants, cycle.pressure
    for k in range(200):
        rng = np.random.default_rng(k)
        chk.check(act, 3e6 + rng.normal(0, 1e4), 2e6 + rng.normal(0, 1e4), 0.5, 0.0, 1e-9,
                  7e6, 1)
    assert chk.check(act, 3.5e6, 2e6, 0.5, 0.0, 1e-9, 7e6, 3)[0] is None  # 3 periods
    assert chk.check(act, 6.9e6, 2e6, 0.5, 0.0, 1e-9, 7e6, 1)[0] is None  # at supply
    assert chk.check(act, 3.0e6, 2e6, 0.5, 0.0, 1e-9, 7e6, 1)[0] is None  # from it
    assert chk.check(act, 3.0e6, 2e6, 0.5, 0.0, 1e-9, 6e6, 1)[0] is None  # supply changed
    assert chk.offsets_pa == (0.0, 0.0)
    chk.check(act, 3.0e6, 2e6, 0.5, 0.0, 1e-9, 6e6, 1)
    which, p1, p2 = chk.check(act, 3.4e6, 2e6, 0.5, 0.0, 1e-9, 6e6, 1)
    assert which == "pressure_a" and p1 == pytest.approx(3.0e6, abs=2e4) and p2 == 2e6
    assert chk.offsets_pa[0] == pytest.approx(4e5, abs=2e4)
    assert chk.check(act, 3.4e6, 2e6, 0.5, 0.0, 1e-9, 6e6, 2)[1] == pytest.approx(3.0e6, abs=2e4)
    assert math.isfinite(chk.pc[PC_VAR])


def test_over_the_bus_the_verdict_names_it_and_the_kernel_serves_it():
    """Two processes' frames in lockstep (the emulator's offset fault): the step's time
    in first_events_s, the report's counts and offsets, GatewayStatus' flag while the
    offset is taken out, the verdict; the compiled kernel runs the loop throughout
    (it refuses only the step samples)."""
    from hydraulic_hil_dbc.values import FaultFlag

    rig = SimRig(faults=(Fault("offset", "pressure_b", 2.0, 3.0, value=4e5),),
                 sensing="realistic", params="realistic", config="realistic")
    rig.run(3.5)
    rep = rig.report()
    loop = rep["loop"]
    assert loop["sensor_steps"] == {"pressure_a": 0, "pressure_b": 2}
    assert loop["pressure_offsets_pa"] == {"pressure_a": 0.0, "pressure_b": 0.0}
    assert 2.0 <= loop["first_events_s"]["sensor_step"] <= 2.01
    flagged = [p.k for p in rig.periods if p.status and p.status[1] & FaultFlag.PRESSURE_OFFSET]
    assert flagged and 2000 <= min(flagged) <= 2200 and max(flagged) <= 3200
    assert rig.node.kernel.cycles > 3000
    v = verdict(rep)
    assert v.cause is Cause.SENSOR_CORRECTED and "sensor_steps.pressure_b 2" in v.line
    assert loop["safe_state_entries"] == 0
    rig.close()


def test_a_stuck_encoder_teaches_the_estimator_nothing():
    """An encoder stuck mid-move for 0.3 s (flagged after 20 samples): the estimator holds
    from the first sample the angle did not change with the valve open, and the samples
    left out are a gap its filters restart after. 1/beta ends as a clean run's."""
    stuck = (Fault("stuck", "angle", 2.5, 2.8),)
    clean, plant, _ = _closed_loop((), 8.0)
    hit, _, _ = _closed_loop(stuck, 8.0)
    truth = plant.true_parameters()["inv_beta"]
    assert abs(hit.controller.theta[5] - clean.controller.theta[5]) <= 0.03 * truth
    assert hit.supervisor.safe_entries == 1


def test_learning_stops_with_the_first_unchanged_angle():
    cfg = load_config("realistic")
    cycle = ControlCycle(cfg, "diarc")
    est = cycle.controller.estimator
    for k in range(50):
        cycle.sent(2.0)  # the valve open
        cycle.step(Measurement(k * 1e-3, 0.5 + 1e-3 * k, None, 3e6 + 1e3 * k, 2e6 - 1e3 * k))
        assert est.learning
    cycle.sent(2.0)
    cycle.step(Measurement(0.05, 0.5 + 1e-3 * 49, None, 3.05e6, 1.95e6))  # the same angle
    assert not est.learning and cycle.checks.angle_unchanged == 1
    cycle.sent(2.0)
    cycle.step(Measurement(0.051, 0.5 + 1e-3 * 51, None, 3.051e6, 1.949e6))
    assert est.learning and cycle.checks.angle_unchanged == 0
