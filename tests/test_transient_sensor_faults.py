"""A sensor fault that ends lets the loop back into control: an angle out of range for
0.2 s, on the in-process virtual bus in simulated time (``simrig``)."""

import pytest

from hydraulic_hil_dbc.values import FaultFlag, GatewayMode
from plant_emulator.faults import Fault
from gateway.config import load_config
from gateway.node import GatewayOptions
from gateway.supervision import SampleChecks
from simrig import SimRig

T = 1e-3
RECOVER = 20  # GatewayOptions.recover_cycles


@pytest.mark.parametrize("compiled", [True, False])
def test_an_angle_out_of_range_for_a_while_recovers_once_it_is_plausible_again(compiled):
    """0.2 s of an angle reading 3 rad (beyond angle_max_rad) from 1.5 s: safe at once,
    and back in control 20 healthy samples after it ended (the first sample after it is
    a jump). It was safe to the end of the run, flag 0x80 held and 1299 samples booked
    "stuck": the pressure check took the jump to 3 rad and back, the boom at rest, for
    travel with both pressures unchanged."""
    rig = SimRig((Fault("out_of_range", "angle", 1.5, 1.7, value=3.0),),
                 options=GatewayOptions(duration_s=1e9, compiled_cycle=compiled))
    assert (rig.node.kernel is not None) == compiled
    try:
        report = rig.run(3.0).report()
    finally:
        rig.close()
    loop = report["loop"]
    assert rig.modes(1.0, 1.5) == ["run"] * 500
    assert rig.first("safe", 1.5) == pytest.approx(1.5)
    back = rig.first("run", 1.7)
    assert back is not None and back - 1.7 <= (RECOVER + 1) * T + 1e-9, back
    assert rig.modes(back, 3.0) == ["run"] * round((3.0 - back) / T)  # and stays there
    assert loop["implausible_samples"] == {"range": 200, "jump": 1, "stuck": 0}
    assert loop["safe_state_entries"] == 1 and loop["final_mode"] == "run"
    assert report["error"] is None and loop["in_control_at_end"]
    after = [flags for p in rig.periods if p.status and p.k * T >= back + 0.02
             for mode, flags in [p.status]]
    assert after and not any(f & FaultFlag.SENSOR_IMPLAUSIBLE for f in after)
    during = [p.status for p in rig.periods if p.status and 1.5 < p.k * T < 1.7]
    assert during and all(m == GatewayMode.SAFE and f & FaultFlag.SENSOR_IMPLAUSIBLE
                          for m, f in during)


def test_a_stuck_pressure_is_still_caught_after_an_angle_jump_and_out_of_range():
    """The stuck-pressure rule counts the travel of angles read: not across one out of
    range, nor in a jump; travel after them still finds a pressure that does not move."""
    cfg = load_config("default")
    sup = cfg.supervision
    chk = SampleChecks(sup, cfg.actuator.supply_pressure_pa, cfg.actuator.tank_pressure_pa,
                       1e-3)
    p1, p2 = 4.0e6, 3.0e6
    q = 0.5
    assert chk.sample(q, p1, p2, 7e6, 1, 0.0) is None
    assert chk.sample(sup.angle_max_rad + 1.0, p1, p2, 7e6, 1, 0.0) == "range"
    assert chk.sample(q, p1, p2, 7e6, 1, 0.0) == "jump"  # back: no travel, no "stuck"
    assert chk.sample(q, p1, p2, 7e6, 1, 0.0) is None
    # the boom moves at 1 rad/s with both pressures frozen: stuck after stuck_travel_rad
    n = 0
    while chk.sample(q + 1e-3 * (n + 1), p1, p2, 7e6, 1, 0.0) is None:
        n += 1
        assert n < 1000
    assert n + 1 == pytest.approx(sup.stuck_travel_rad / 1e-3, abs=1)


def test_the_compiled_and_the_python_cycle_send_the_same_frames_through_it():
    """The stuck rule's change is the Python path's only (the kernel takes samples in
    range and not jumping): both paths send the same commands, byte for byte."""
    sent = {}
    for compiled in (True, False):
        rig = SimRig((Fault("out_of_range", "angle", 1.5, 1.7, value=3.0),),
                     options=GatewayOptions(duration_s=1e9, compiled_cycle=compiled))
        try:
            rig.run(2.2)
        finally:
            rig.close()
        sent[compiled] = [p.commands for p in rig.periods]
    assert sent[True] == sent[False]
