"""The emulator speaks any device profile (issue 27): a machine's own frames, units,
signs, integrity and SYNC (``plant-emulator run --profile``, ``gateway demo --profile``),
the valve command read through the profile's mapping, so that a user rehearses their
own DBC end to end before the real bus."""

from __future__ import annotations

import json
import math

import can
import numpy as np
import pytest
from simrig import SimRig
from test_command_mapping import extended_files, load, machine_dbc

from gateway.profile import DBC_DIR, load_profile
from hydraulic_hil_dbc.values import CommandMode, ValveState
from plant_emulator.codec import ProfileCodec, plant_codec
from plant_emulator.sensors import make_plant

MACHINE = DBC_DIR / "example_machine.profile.toml"
PERCENT_VALVE = (' SG_ Setpoint : 0|16@1+ (0.01,0) [0|100] "%" VALVE\n'
                 ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n'
                 ' SG_ Source : 24|4@1+ (1,0) [0|15] "" VALVE\n')


def _max_error(rig: SimRig, after_s: float) -> float:
    t = np.array(rig.node._trace["t"])
    e = np.array(rig.node._trace["q"]) - np.array(rig.node._trace["ref"])
    return float(np.nanmax(np.abs(e[t >= after_s])))


def _clean(report: dict, cycles: int) -> None:
    loop = report["loop"]
    assert report["error"] is None and loop["cycles"] == cycles
    assert loop["safe_state_entries"] == 0 and loop["valve_faults"] == 0
    assert loop["crc_errors"] == 0 and loop["incomplete_samples"] == 0


def test_the_emulator_speaks_the_example_machines_frames():
    """The emulator's own ProfileCodec (no bridge): the loop on the machine's frames
    (a SYNC, degrees counted the other way, big-endian bar, 0.01 % setpoints) tracks
    within 2x the project's, and the frames decode with cantools as the DBC says."""
    own = SimRig().run(6.0)
    own.close()
    p = load_profile(MACHINE)
    seen: list[can.Message] = []  # what the gateway received and sent, as its log has it
    rig = SimRig(profile=p, traffic_log=can.BufferedReader()).run(6.0)
    while (m := rig.node.traffic_log.get_message(0)) is not None:
        seen.append(m)
    rig.close()
    _clean(rig.report(), 6000)
    e_own, e_machine = _max_error(own, 1.0), _max_error(rig, 1.0)
    print(f"max |e| after 1 s: project {e_own:.3e} rad, emulator on the machine's "
          f"frames {e_machine:.3e} rad")
    assert e_machine <= 2.0 * e_own
    assert rig.emulator.stats.commands >= 5990 and not rig.emulator.stats.bad_frames
    # What the emulator sent in its first period: SYNC first, then the devices' frames.
    db = p.db
    first = [db.get_message_by_frame_id(m.arbitration_id).name for m in seen[:5]]
    assert first[0] == "SYNC" and set(first[:4]) == {"SYNC", "BoomEncoder",
                                                     "CylinderPressures", "ValveActual"}
    syncs = [m.data[0] for m in seen if m.arbitration_id == 0x080]
    assert syncs[:3] == [1, 2, 3] and syncs[240] == 1  # the CiA 301 counter, 1..240
    enc = db.get_message_by_name("BoomEncoder").decode(
        bytes(next(m for m in seen if m.arbitration_id == 394).data))
    assert enc["Alive"] == 0  # its own 8-bit alive counter, from 0
    assert -enc["Position"] == pytest.approx(math.degrees(0.17), abs=0.05)  # the start angle


def test_a_0_to_100_percent_valve_is_driven_and_read_through_its_neutral(tmp_path):
    """The gateway sends 0..100 % about 50 %, the emulated valve reads it back to volts
    through the same mapping, and the sample each command answers by the SYNC that
    numbered it: the loop tracks as on the project's frames, no command late."""
    p = load(machine_dbc(PERCENT_VALVE, length=4), {"unit": "%", "neutral": 50},
             outputs={"source_counter": {"message": "ValveSetpoint", "signal": "Source"}})
    codec = ProfileCodec(p)
    msg = p.db.get_message_by_name("ValveSetpoint")
    for percent, volts in ((50, 0.0), (100, 10.0), (0, -10.0), (75, 5.0)):
        frame = codec.decode_command(msg.encode({"Setpoint": percent, "Alive": 3,
                                                 "Source": 9}))
        assert (frame.command_v, frame.mode, frame.source_counter) == \
            (pytest.approx(volts), CommandMode.CONTROL, 9)
    rig = SimRig(profile=p).run(4.0)
    rig.close()
    _clean(rig.report(), 4000)
    assert _max_error(rig, 1.0) <= 5e-5
    assert rig.emulator.stats.commands >= 3990 and rig.emulator.stats.late_commands == 0


def test_a_machine_on_29_bit_ids_is_emulated_end_to_end(tmp_path):
    p = load_profile(extended_files(tmp_path))
    codec = ProfileCodec(p)
    assert codec.is_extended(codec.encoder.frame_id) and codec.extended
    rig = SimRig(profile=p).run(3.0)
    rig.close()
    _clean(rig.report(), 3000)
    assert rig.node.counts["unknown_frames"] == 0 and rig.emulator.stats.commands >= 2990


def test_what_a_transmitter_cannot_carry_is_held_not_wrapped():
    p = load_profile(MACHINE)
    codec = ProfileCodec(p)
    prs = p.db.get_message_by_name("CylinderPressures")
    v = prs.decode(codec.encode_pressures(0, 1e9, -5e5, math.nan))
    assert (v["P1"], v["P2"], v["Supply"]) == (655.35, 0.0, 0.0)  # 0.01 bar in 16 bits
    act = p.db.get_message_by_name("ValveActual")
    for state, raw in ((ValveState.FOLLOWING, 3), (ValveState.NULL, 0), (ValveState.FAULT, 1)):
        v = act.decode(codec.encode_valve_status(0, state, False, 20.0, 0, 0))
        assert v["DeviceState"] == raw and v["SpoolActual"] == 100.0  # held at 100 %


def test_plant_codec_takes_a_profile_or_the_emulators_own_devices():
    assert isinstance(plant_codec(None, str(MACHINE)), ProfileCodec)
    for own in ("j1939_machine", "cia408_valve"):  # their devices are the emulator's own
        assert not isinstance(plant_codec(None, str(DBC_DIR / f"{own}.profile.toml")),
                              ProfileCodec)


@pytest.mark.slow
def test_gateway_demo_on_a_machines_profile_in_lockstep_tracks_and_is_analysed(tmp_path, capsys):
    """``gateway demo --profile dbc/example_machine.profile.toml --mode lockstep``: the
    emulator impersonates the machine (the gateway told it runs in lockstep: the
    machine's frames carry no such flag), the loop tracks within 5e-5 rad, and
    ``gateway analyze --profile`` on its log gives I, f and Bf within 2 % of the
    plant's truth."""
    from gateway.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--profile", str(MACHINE), "--mode", "lockstep", "--duration", "12",
                 "--channel", "no-such-can0", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["plant_clock"] == "lockstep" and report["verdict"]["cause"] == "healthy"
    assert report["tracking"]["max_abs_error_rad"] <= 5e-5
    assert main(["analyze", str(out / "traffic.blf"), "--profile", str(MACHINE),
                 "--json", str(tmp_path / "a.json")]) == 0
    runs = json.loads((tmp_path / "a.json").read_text())["logs"][0]["runs"]
    run = max(runs, key=lambda r: r["samples"])
    truth = make_plant("dbc", 0).true_parameters()
    for par in run["parameters"]:
        if par["name"] in ("I", "f", "Bf"):
            print(f"{par['name']}: {par['batch']:.5g} (true {truth[par['name']]:.5g})")
            assert par["batch"] == pytest.approx(truth[par["name"]], rel=0.02), par["name"]
