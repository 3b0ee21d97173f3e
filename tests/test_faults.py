"""Every fault class injected by the emulator, and the gateway's reaction to it, on the
in-process virtual bus in simulated time (see ``simrig``): detected within N cycles,
the reaction, and recovery once the fault clears. The README's fault table states
the same N."""

import math
import re

import pytest

from hydraulic_hil_dbc.values import FaultFlag, GatewayMode
from plant_emulator.codec import PlantCodec, load_dbc, protect
from plant_emulator.faults import Fault, FaultInjector, Scenario, load_scenario, parse_fault
from plant_emulator.params import ConfigError
from simrig import SimRig

T = 1e-3
T0, T1 = 3.0, 3.5  # the fault's window: mid-move, valve well open
RECOVER = 20  # recover_cycles of GatewayOptions
UNDISTURBED = {}


def baseline(duration_s=5.0):
    if duration_s not in UNDISTURBED:
        rig = SimRig().run(duration_s)
        UNDISTURBED[duration_s] = (rig.report(), [p.commands for p in rig.periods])
        rig.close()
    return UNDISTURBED[duration_s]


def run(*faults, duration_s=5.0, **kw):
    rig = SimRig(faults, **kw).run(duration_s)
    rig.close()
    return rig, rig.report()


def null_commands_only(rig, t0_s, t1_s):
    cmds = [c for p in rig.periods if t0_s <= p.k * T < t1_s for c in p.commands]
    return cmds and all(mode == 0 and volts == 0.0 for mode, volts, _ in cmds)


# -- faults that put the gateway in its safe state ------------------------------------

SAFE_CASES = {
    # name: (fault, detected within N cycles, the report's counter that shows it)
    "silence of the sensors": (Fault("silence", "sensors", T0, T1), 10, "stale_events"),
    "silence of the whole node": (Fault("silence", "all", T0, T1), 10, "stale_events"),
    "encoder delayed a period": (Fault("delay", "Encoder", T0, T1, value=1), 10,
                                 "sample_timeouts"),
    "frozen alive counter": (Fault("freeze_counter", "sensors", T0, T1), 10,
                             "counter_repeats"),
    "every encoder frame fails its CRC": (Fault("bad_crc", "Encoder", T0, T1), 10,
                                          "crc_errors"),
    "stuck encoder": (Fault("stuck", "angle", T0, T1), 20, "implausible_samples.stuck"),
    "stuck pressure transmitter": (Fault("stuck", "pressure_a", T0, T1), 80,
                                   "implausible_samples.stuck"),
    "encoder noise burst": (Fault("noise", "angle", T0, T1, value=0.01), 3,
                            "implausible_samples.jump"),
    "pressure out of range": (Fault("out_of_range", "pressure_a", T0, T1, value=2.0e7), 1,
                              "implausible_samples.range"),
    "supply pressure collapses": (Fault("supply_drop", "", T0, T1, value=3.0e6), 1,
                                  "supply_low_events"),
    "stuck spool": (Fault("stuck_spool", "", T0, T1, value=2.0), 30, "valve_faults"),
}


FLAGS = {
    "silence of the sensors": FaultFlag.ENCODER_STALE | FaultFlag.PRESSURES_STALE,
    "silence of the whole node": FaultFlag.ENCODER_STALE | FaultFlag.PRESSURES_STALE,
    "encoder delayed a period": FaultFlag.NO_COMPLETE_SAMPLE,
    "frozen alive counter": FaultFlag.ENCODER_STALE | FaultFlag.PRESSURES_STALE,
    "every encoder frame fails its CRC": FaultFlag.ENCODER_STALE,
    "stuck encoder": FaultFlag.SENSOR_IMPLAUSIBLE,
    "stuck pressure transmitter": FaultFlag.SENSOR_IMPLAUSIBLE,
    "encoder noise burst": FaultFlag.SENSOR_IMPLAUSIBLE,
    "pressure out of range": FaultFlag.SENSOR_IMPLAUSIBLE,
    "supply pressure collapses": FaultFlag.SUPPLY_LOW,
    "stuck spool": FaultFlag.VALVE_NOT_FOLLOWING,
}


def _count(report, key):
    v = report["loop"]
    for part in key.split("."):
        v = v[part]
    return v


@pytest.mark.parametrize("name", SAFE_CASES)
def test_fault_is_detected_makes_the_valve_safe_and_recovers(name):
    fault, n_cycles, counter = SAFE_CASES[name]
    rig, report = run(fault)
    safe_at = rig.first("safe", T0)
    assert safe_at is not None and safe_at - T0 <= n_cycles * T + 1e-9, safe_at
    assert rig.modes(T0 - 0.5, T0) == ["run"] * 500  # healthy before
    assert null_commands_only(rig, safe_at + T, T1)  # only null while the fault lasts
    assert _count(report, counter) > 0
    back = rig.first("run", T1)
    # Recovery: recover_cycles healthy samples once it clears (a spool needs its
    # ValveStatus frames to show it back at null: 3 of them, 10 ms apart).
    slack = 0.04 if fault.kind == "stuck_spool" else (RECOVER + 1) * T
    assert back is not None and back - T1 <= slack, back
    assert report["loop"]["final_mode"] == "run" and report["error"] is None
    # The gateway's status frame says so on the bus: mode safe with the fault's flag.
    during = [p.status for p in rig.periods if p.status and safe_at < p.k * T < T1]
    assert during and all(mode == GatewayMode.SAFE for mode, _ in during)
    assert any(flags & FLAGS[name] for _, flags in during)


def test_an_encoder_offset_is_caught_as_a_jump_when_it_appears_and_when_it_goes():
    rig, report = run(Fault("offset", "angle", T0, T1, value=0.05))
    assert rig.first("safe", T0) == pytest.approx(T0)  # the very sample it appears in
    assert report["loop"]["implausible_samples"]["jump"] == 2
    assert report["loop"]["safe_state_entries"] == 2
    # A constant offset is a plausible angle: after recover_cycles the loop runs on it.
    assert rig.first("run", T0) - T0 <= (RECOVER + 1) * T
    assert rig.first("safe", T1) == pytest.approx(T1)


# -- faults the loop rides through -------------------------------------------------

def test_duplicated_frames_change_nothing():
    ref_report, ref_commands = baseline()
    rig, report = run(Fault("duplicate", "sensors", T0, T1))
    assert report["loop"]["counter_repeats"] == 1000  # 500 each of Encoder and Pressures
    assert [p.commands for p in rig.periods] == ref_commands  # bit for bit the same


def test_reordered_frames_are_never_acted_on_late():
    rig, report = run(Fault("reorder", "sensors", T0, T1, rate=0.3))
    loop = report["loop"]
    assert loop["out_of_order"] > 50 and loop["safe_state_entries"] == 0
    assert rig.emulator.stats.late_commands == 0  # no command from an older sample
    assert report["tracking"]["max_abs_error_rad"] < 3 * baseline()[0]["tracking"][
        "max_abs_error_rad"]


@pytest.mark.parametrize("kind", ["corrupt", "bad_crc"])
def test_corrupt_frames_are_discarded_and_counted_exactly(kind):
    rig, report = run(Fault(kind, "Encoder", T0, T1, rate=0.3))
    injected = rig.emulator.faults.injected[f"{kind}:Encoder"]
    assert 100 < injected < 200
    loop = report["loop"]
    assert loop["crc_errors"] == injected and loop["samples_lost"] == injected
    assert loop["counter_jumps"] == 0  # a discarded frame is not a lost one
    assert loop["safe_state_entries"] == 0 and rig.emulator.stats.late_commands == 0


def test_a_silent_valve_status_degrades_without_stopping_control():
    rig, report = run(Fault("silence", "ValveStatus", T0, T1))
    assert report["frames"]["ValveStatus"]["stale_events"] == 1
    assert report["loop"]["safe_state_entries"] == 0
    assert report["tracking"]["max_abs_error_rad"] == baseline()[0]["tracking"][
        "max_abs_error_rad"]


def test_a_low_supply_degrades_the_valve_map_to_the_measured_pressure():
    rig, report = run(Fault("supply_drop", "", T0, T1, value=5.0e6))  # 71 % of nominal
    assert report["loop"]["supply_low_events"] == 1
    assert report["loop"]["safe_state_entries"] == 0
    ref = baseline()[0]["tracking"]["max_abs_error_rad"]
    assert report["tracking"]["max_abs_error_rad"] < 1.5 * ref


def test_a_skipping_counter_is_booked_as_lost_samples_not_a_fault():
    rig, report = run(Fault("skip_counter", "sensors", T0, T1, count=4))
    assert report["loop"]["counter_jumps"] == 8 and report["loop"]["samples_lost"] == 4
    assert report["loop"]["safe_state_entries"] == 0


def test_commands_ignored_briefly_are_retried_and_for_long_stop_with_an_error():
    rig, report = run(Fault("ignore_commands", "", T0, T0 + 0.1))
    assert rig.first("safe", T0) - T0 <= 0.04  # 10 periods to null, 3 status frames
    assert report["error"] is None and report["loop"]["final_mode"] == "run"
    rig, report = run(Fault("ignore_commands", "", T0, T1))
    assert report["loop"]["valve_faults"] == 3
    assert "did not follow" in report["error"] and report["loop"]["final_mode"] == "safe"


def test_sensors_silent_for_good_stop_the_gateway_with_an_error():
    rig, report = run(Fault("silence", "all", T0), duration_s=10.0)
    assert "no sensor sample" in report["error"]
    stopped_at = rig.periods[-1].k * T
    assert stopped_at - T0 == pytest.approx(5.0, abs=0.01)  # give_up_s
    assert null_commands_only(rig, T0 + 0.01, stopped_at)


# -- the figures ----------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 3])
def test_twenty_percent_of_sensor_frames_dropped(seed):
    """DIARC within 3x its undisturbed figure, no command from stale data."""
    ref_report, _ = baseline(20.0)  # dbc sensing has no noise: the same for every seed
    rig, report = run(Fault("drop", "sensors", 0.0, rate=0.2), duration_s=20.0, seed=seed)
    dropped = sum(rig.emulator.faults.injected.values())
    assert 0.18 < dropped / 40000 < 0.22
    loop = report["loop"]
    # An encoder frame lost: that sample is lost. A pressures frame lost: the last ones
    # (one sample old) stand in for them.
    assert 3600 < loop["samples_lost"] < 4400 and 2800 < loop["held_pressures"] < 3400
    assert loop["safe_state_entries"] == 0
    ratio = report["tracking"]["max_abs_error_rad"] / ref_report["tracking"]["max_abs_error_rad"]
    assert ratio < 3.0, ratio
    # Each command echoes the sample it came from: the plant saw none from an older one.
    assert rig.emulator.stats.late_commands == 0
    assert all(src == p.k & 15 for p in rig.periods for _, _, src in p.commands)


def test_counts_are_exact(tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text("""
seed = 3
[[fault]]
kind = "bad_crc"
target = "Encoder"
start_s = 1.0
rate = 0.5
count = 17
[[fault]]
kind = "skip_counter"
target = "sensors"
start_s = 2.0
end_s = 2.5
rate = 0.1
[[fault]]
kind = "unknown_frame"
start_s = 0.5
end_s = 1.5
rate = 0.25
frame_id = 0x555
""")
    rig, report = run(*load_scenario(path).faults, duration_s=3.0)
    inj = rig.emulator.faults.injected
    skipped = inj["skip_counter:Encoder"] + inj["skip_counter:Pressures"]
    assert inj["bad_crc:Encoder"] == 17 and skipped > 40 and 200 < inj["unknown_frame:0x555"]
    loop = report["loop"]
    assert loop["crc_errors"] == 17
    assert loop["counter_jumps"] == loop["counter_errors"] == skipped
    assert loop["unknown_frames"] == inj["unknown_frame:0x555"]


# -- the injector itself, byte for byte ----------------------------------------------

@pytest.fixture
def injector_for():
    codec = PlantCodec(load_dbc())
    ids = {m.name: m.frame_id for m in (codec.encoder, codec.pressures, codec.valve_status,
                                         codec.truth)}

    def make(*faults):
        return codec, FaultInjector(Scenario(faults, 1), ids, protect)

    return make


def frames_at(codec, injector, k):
    injector.begin_period(k, k * T)
    built = [(0x101, codec.encode_encoder(k, 0.5, 0.0)),
             (0x102, codec.encode_pressures(k, 2e6, 3e6, 7e6))]
    return built, injector.frames(built)


def test_bad_crc_changes_only_the_crc_byte_and_freeze_resigns(injector_for):
    codec, inj = injector_for(Fault("bad_crc", "Encoder", 0.0), Fault("freeze_counter",
                                                                       "Pressures", 0.0))
    built, out = frames_at(codec, inj, 0)
    assert out[0][1][1:] == built[0][1][1:] and out[0][1][0] != built[0][1][0]
    built, out = frames_at(codec, inj, 1)
    assert out[1][1][1] & 0x0F == 0  # frozen at the counter it had when it started
    assert out[1][1] == protect(0x102, built[1][1], 0)  # and still a valid frame


def test_delay_reorder_and_duplicate_move_whole_frames(injector_for):
    codec, inj = injector_for(Fault("delay", "Encoder", 0.0, 1.5 * T, value=2),
                              Fault("duplicate", "Pressures", 0.0, 0.5 * T))
    built0, out0 = frames_at(codec, inj, 0)
    assert [f for f, _ in out0] == [0x102, 0x102]
    built1, out1 = frames_at(codec, inj, 1)
    assert [f for f, _ in out1] == [0x102]
    built2, out2 = frames_at(codec, inj, 2)
    assert out2 == built2 + [built0[0]]  # sample 0's encoder two periods late
    codec, inj = injector_for(Fault("reorder", "sensors", 0.0, 0.5 * T))
    b0, o0 = frames_at(codec, inj, 0)
    b1, o1 = frames_at(codec, inj, 1)
    assert o0 == [] and o1 == b1 + b0


def test_scenario_errors_name_the_fault_and_key(tmp_path):
    bad = {
        'kind = "drop"\ntarget = "Nope"': "fault[0]: fault drop needs target",
        'kind = "offset"\ntarget = "angle"': "needs a value",
        'kind = "drop"\ntarget = "Encoder"\nrate = 1.5': "rate must be in (0, 1]",
        'kind = "drop"\ntarget = "Encoder"\nspeed = 1': "unknown key 'speed'",
        'kind = "delay"\ntarget = "Encoder"\nvalue = 0.5': "whole number of periods",
        'kind = "drop"\ntarget = "Encoder"\nstart_s = 2.0\nend_s = 1.0': "end_s must be after",
    }
    for body, message in bad.items():
        path = tmp_path / "s.toml"
        path.write_text("[[fault]]\n" + body + "\n")
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_scenario(path)


def test_one_off_faults_from_the_command_line():
    f = parse_fault("drop:sensors@2-4,rate=0.2,count=5")
    assert (f.kind, f.target, f.start_s, f.end_s, f.rate, f.count) == \
        ("drop", "sensors", 2.0, 4.0, 0.2, 5)
    f = parse_fault("unknown_frame@1,frame_id=0x555")
    assert f.frame_id == 0x555 and math.isinf(f.end_s)
    for text, message in (("drop:sensors@x", "times must be numbers"),
                          ("drop:sensors,rate", "expected key=value"),
                          ("melt", "unknown fault kind")):
        with pytest.raises(ConfigError, match=message):
            parse_fault(text)



@pytest.mark.parametrize("fault", [Fault("silence", "sensors", T0, T1),
                                   Fault("supply_drop", "", T0, T1, value=3.0e6)])
def test_after_a_safe_state_control_ramps_back_onto_the_reference(fault):
    """From rest, with the estimator's filters restarted after a long gap: the tracking
    error after recovery is no worse than without the fault."""
    rig, report = run(fault)
    assert report["loop"]["safe_state_entries"] == 1
    assert report["tracking"]["max_abs_error_rad"] < 1.5 * baseline()[0]["tracking"][
        "max_abs_error_rad"]


def test_address_claim_needs_a_node_as_target():
    from plant_emulator.faults import parse_fault

    assert parse_fault("address_claim:GATEWAY@2").target == "GATEWAY"
    with pytest.raises(ConfigError, match="address_claim needs target = a node"):
        parse_fault("address_claim@2")


def test_a_load_change_is_named_on_gateway_status_and_in_the_report():
    """A 10 N m load step at 3 s: the estimator's change is GatewayStatus' parameter-change
    bit (an event: in the status frames that follow it, not in every one after) and the
    report's ``changes_at_s``; none before it."""
    rig = SimRig(faults=(Fault("load_torque", "", 3.0, value=15.0),)).run(4.0)
    bit = FaultFlag.PARAMETER_CHANGE
    flagged = [p.k * rig.period_s for p in rig.periods if p.status and p.status[1] & bit]
    statuses = [p.k * rig.period_s for p in rig.periods if p.status]
    changes = rig.report()["parameters"]["changes_at_s"]
    assert changes and 3.0 <= changes[0] < 3.2 and len(changes) <= 2
    assert flagged and 3.0 <= flagged[0] < changes[0] + 0.2
    assert len(flagged) < len([t for t in statuses if t >= 3.0])  # reported once per change
