"""Device profiles: validation, decoding and encoding through a profile, and the closed
loop on a machine's own frames (dbc/example_machine.*) bridged to the emulator."""

from __future__ import annotations

import math
import tomllib

import can
import cantools
import numpy as np
import pytest
from simrig import SimRig

from gateway.codec import CounterError, GatewayCodec, load_dbc, protect
from gateway.config import ConfigError
from gateway.profile import DBC_DIR, DEFAULT_PROFILE, load_profile, profile_from_dict

MACHINE = DBC_DIR / "example_machine.profile.toml"
MACHINE_DB = cantools.database.load_file(str(DBC_DIR / "example_machine.dbc"))
PROJECT_DB = cantools.database.load_file(str(DBC_DIR / "hydraulic_hil.dbc"))


def machine_data() -> dict:
    return tomllib.loads(MACHINE.read_text())


def test_the_project_profile_is_the_default_and_decodes_as_before():
    p = load_profile()
    assert p.source == str(DEFAULT_PROFILE) and p.integrity("Encoder") == "e2e"
    codec = GatewayCodec(load_dbc())
    assert codec.profile.inputs == p.inputs and codec.profile.outputs == p.outputs
    data = bytearray(PROJECT_DB.get_message_by_name("Encoder").encode(
        {"Encoder_CRC": 0, "Encoder_Counter": 0, "VelocityValid": 1, "Angle": 0.5, "Velocity": -0.25}))
    frame = codec.decode(0x101, protect(0x101, data, 3))
    assert (frame.counter, frame.angle_rad, frame.velocity_rad_s) == (3, 0.5, -0.25)


def test_a_machine_profile_decodes_to_si_units_with_its_signs():
    p = load_profile(MACHINE)
    codec = GatewayCodec(p.db, p)
    enc = MACHINE_DB.get_message_by_name("BoomEncoder")
    prs = MACHINE_DB.get_message_by_name("CylinderPressures")
    act = MACHINE_DB.get_message_by_name("ValveActual")
    assert codec.decode(0x080, bytes([37])) is None  # SYNC 37: sample 37 mod 16
    frame = codec.decode(enc.frame_id, enc.encode({"Position": -45.0, "Speed": 90.0,
                                                   "Alive": 200}))
    assert frame.counter == 37 % 16 and frame.velocity_rad_s == pytest.approx(-math.pi / 2)
    assert frame.angle_rad == pytest.approx(math.pi / 4, abs=1e-12)  # counts the other way
    frame = codec.decode(prs.frame_id, prs.encode({"P1": 123.45, "P2": 7.5, "Supply": 210}))
    assert (frame.counter, frame.pressure_a_pa, frame.pressure_b_pa) == (5, 12.345e6, 0.75e6)
    assert frame.pressure_supply_pa == pytest.approx(21e6)
    status = codec.decode(act.frame_id, act.encode({"SpoolActual": -12.5, "DeviceState": 3}))
    assert status.spool_position_v == pytest.approx(-1.25) and status.state == 1  # following
    assert codec.decode(act.frame_id, act.encode({"SpoolActual": 0, "DeviceState": 4})).state == 2
    with pytest.raises(CounterError, match="repeats alive counter 200"):
        codec.decode(enc.frame_id, enc.encode({"Position": -45.0, "Speed": 0, "Alive": 200}))


def test_a_machine_profile_encodes_the_command_in_its_units():
    p = load_profile(MACHINE)
    codec = GatewayCodec(p.db, p)
    sp = MACHINE_DB.get_message_by_name("ValveSetpoint")
    sent = [sp.decode(codec.encode_command(0, 1, u, 0)) for u in (2.5, -3.14159, 12.0, math.nan)]
    assert [s["Setpoint"] for s in sent] == pytest.approx([25.0, -31.42, 100.0, 0.0])
    assert [s["Alive"] for s in sent] == [0, 1, 2, 3]  # its own 8-bit counter
    assert codec.command_as_sent(-3.14159) == pytest.approx(-3.142)
    assert codec.command_as_sent(12.0) == pytest.approx(10.0)  # 100 % = 10 V
    assert codec.cycle_s(sp.frame_id) == 1e-3  # the profile's, the DBC has none
    assert codec.status is None and codec.estimate is None  # not in this DBC: not sent


def _bad(edit, dbc=DBC_DIR / "example_machine.dbc"):
    data = machine_data()
    edit(data)
    return profile_from_dict(data, MACHINE, dbc)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["inputs"].pop("angle"), r"\[inputs\]: missing key 'angle'"),
    (lambda d: d["inputs"]["angle"].update(message="Nope"), "the DBC has no message 'Nope'"),
    (lambda d: d["inputs"]["angle"].update(signal="Nope"),
     "message BoomEncoder has no signal 'Nope'"),
    (lambda d: d["inputs"]["angle"].update(unit="bar"), "'bar' is not a unit of angle"),
    (lambda d: d["inputs"]["angle"].update(unit="rad"),
     "the DBC gives BoomEncoder.Position in 'deg', the profile says 'rad'"),
    (lambda d: d["inputs"]["angle"].update(sign=2), "sign: must be 1 or -1"),
    (lambda d: d["inputs"]["angle"].update(scale=0), "scale: must not be 0"),
    (lambda d: d["inputs"]["angle"].update(colour="red"), "unknown key 'colour'"),
    (lambda d: d["inputs"].update(torque={}), "unknown quantity"),
    (lambda d: d["inputs"]["pressure_b"].update(message="ValveActual", signal="DeviceState"),
     "must be in the message of pressure_a"),
    (lambda d: d["messages"]["BoomEncoder"].update(integrity="parity"),
     "integrity: must be one of e2e, counter, none"),
    (lambda d: d["messages"]["BoomEncoder"].update(integrity="e2e"),
     "E2E protection needs an 8-byte frame"),
    (lambda d: d["messages"]["BoomEncoder"].pop("counter_signal"), "needs counter_signal"),
    (lambda d: d["device"].pop("sync"), "needs \\[device\\] sync"),
    (lambda d: d["device"].update(sync="SYNC2"), "the DBC has no message 'SYNC2'"),
    (lambda d: d["outputs"]["valve_command"].update(message="ValveActual", signal="SpoolActual"),
     "the command must be a message of its own"),
    (lambda d: d["device"].update(command_full_scale_v=-1), "command_full_scale_v: must be"),
])
def test_every_profile_is_validated_when_loaded(edit, message):
    with pytest.raises(ConfigError, match=message) as err:
        _bad(edit)
    assert str(err.value).startswith(str(MACHINE))  # names the file


def test_a_bad_profile_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read profile"):
        load_profile(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("[device\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_profile(tmp_path / "bad.toml")


class MachineBridge:
    """The emulator's frames as the example machine's devices would send them, and the
    gateway's setpoints as the emulator's valve commands: what the machine's bus would
    carry if the emulator were its plant (cantools on both sides, nothing of the gateway's
    codec)."""

    def __init__(self) -> None:
        m = MACHINE_DB.get_message_by_name
        self.enc, self.prs, self.act, self.sp = (m("BoomEncoder"), m("CylinderPressures"),
                                                 m("ValveActual"), m("ValveSetpoint"))
        self.sync = m("SYNC")
        self.proj = {n: PROJECT_DB.get_message_by_name(n)
                     for n in ("Encoder", "Pressures", "ValveStatus", "ValveCommand")}
        self.sync_counter = 0
        self.alive = 0
        self.sample_counter = 0
        self.cmd_counter = 0

    @staticmethod
    def _msg(message, values) -> can.Message:
        return can.Message(arbitration_id=message.frame_id, is_extended_id=False,
                           data=message.encode(values))

    def to_gateway(self, msg: can.Message) -> list[can.Message]:
        p = self.proj
        if msg.arbitration_id == p["Encoder"].frame_id:
            v = p["Encoder"].decode(bytes(msg.data))
            self.sample_counter = v["Encoder_Counter"]
            self.sync_counter = self.sync_counter % 240 + 1
            self.alive = (self.alive + 1) % 256
            return [can.Message(arbitration_id=self.sync.frame_id, is_extended_id=False,
                                data=[self.sync_counter]),
                    self._msg(self.enc, {"Position": -math.degrees(v["Angle"]),
                                         "Speed": -math.degrees(v["Velocity"]),
                                         "Alive": self.alive})]
        if msg.arbitration_id == p["Pressures"].frame_id:
            v = p["Pressures"].decode(bytes(msg.data))
            return [self._msg(self.prs, {"P1": v["PressureA"] / 1e5, "P2": v["PressureB"] / 1e5,
                                         "Supply": v["PressureSupply"] / 1e5})]
        if msg.arbitration_id == p["ValveStatus"].frame_id:
            v = p["ValveStatus"].decode(bytes(msg.data), decode_choices=False)
            return [self._msg(self.act, {"SpoolActual": 10.0 * v["SpoolPosition"],
                                         "DeviceState": 3 if v["State"] == 1 else 0})]
        return []  # the emulator's truth and the rest: not on this machine's bus

    def to_plant(self, msg: can.Message) -> list[can.Message]:
        if msg.arbitration_id != self.sp.frame_id:
            return []
        v = self.sp.decode(bytes(msg.data))
        cmd = self.proj["ValveCommand"]
        data = bytearray(cmd.encode({"ValveCommand_CRC": 0, "ValveCommand_Counter": 0, "CommandMode": 1,
                                     "Command": v["Setpoint"] / 10.0,
                                     "SourceCounter": self.sample_counter}))
        self.cmd_counter = (self.cmd_counter + 1) & 0x0F
        return [can.Message(arbitration_id=cmd.frame_id, is_extended_id=False,
                            data=protect(cmd.frame_id, data, self.cmd_counter))]


def _max_error(rig: SimRig, after_s: float) -> float:
    t = np.array(rig.node._trace["t"])
    e = np.array(rig.node._trace["q"]) - np.array(rig.node._trace["ref"])
    return float(np.nanmax(np.abs(e[t >= after_s])))


def test_the_loop_on_a_machine_profile_tracks_as_on_the_projects():
    """Same plant, same controller: on the machine's frames (other IDs, units, signs,
    byte order, a SYNC instead of E2E counters) within 2 times the project's figure."""
    own = SimRig().run(6.0)
    own.close()
    machine = SimRig(profile=load_profile(MACHINE), bridge=MachineBridge()).run(6.0)
    machine.close()
    r = machine.report()
    assert r["error"] is None and r["profile"].startswith("example machine")
    assert r["loop"]["cycles"] == own.report()["loop"]["cycles"] == 6000
    assert r["loop"]["safe_state_entries"] == 0 and r["loop"]["valve_faults"] == 0
    e_own, e_machine = _max_error(own, 1.0), _max_error(machine, 1.0)
    print(f"max |e| after 1 s: project profile {e_own:.3e} rad, machine {e_machine:.3e} rad")
    assert e_machine <= 2.0 * e_own


def test_run_and_check_take_a_profile(tmp_path, capsys):
    from gateway.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(MACHINE.read_text().replace('unit = "deg"', 'unit = "bar"')
                   .replace('"example_machine.dbc"', f'"{DBC_DIR / "example_machine.dbc"}"'))
    assert main(["run", "-i", "virtual", "--profile", str(bad)]) == 2
    assert "'bar' is not a unit of angle" in capsys.readouterr().err
    # Nothing on the bus: the machine's messages are missing, by their names.
    out = tmp_path / "check.json"
    assert main(["check", "-i", "virtual", "-c", "profile-check", "--duration", "0.2",
                 "--profile", str(MACHINE), "--json", str(out)]) == 1
    import json

    doc = {m["name"]: m for m in json.loads(out.read_text())["messages"]}
    assert doc["BoomEncoder"]["problems"] == ["missing"] and doc["BoomEncoder"]["needed"]
    assert doc["ValveSetpoint"]["dbc_cycle_ms"] == 1.0  # the profile's cycle
    assert not doc["SYNC"]["needed"]


def test_check_counts_a_profiles_own_counter():
    from gateway.check import check_frames

    p = load_profile(MACHINE)
    codec = GatewayCodec(p.db, p)
    enc = MACHINE_DB.get_message_by_name("BoomEncoder")
    alive = [250, 251, 252, 253, 254, 255, 0, 1, 3, 4]  # wraps at 256, then skips 2
    frames = [can.Message(timestamp=i * 1e-3, arbitration_id=enc.frame_id,
                          is_extended_id=False,
                          data=enc.encode({"Position": 0, "Speed": 0, "Alive": a}))
              for i, a in enumerate(alive)]
    result = check_frames(frames, codec.db, {"BoomEncoder"}, 0.01,
                          integrity=codec.integrity())
    m = next(m for m in result.messages if m.name == "BoomEncoder")
    assert m.counter_errors == 1 and m.crc_errors == 0 and m.cycle_ms == pytest.approx(1.0)


@pytest.mark.slow
def test_analyze_reads_a_log_of_the_machines_frames_through_its_profile(tmp_path, capsys):
    """The same run of the loop on the project's frames and on the machine's (a SYNC
    instead of counters, degrees and bar, no SourceCounter, no estimates or truth on
    the bus): ``gateway analyze --profile`` on the machine's log estimates what the
    project's log gives, within the batch fit's accuracy on a clean log (2 %)."""
    import json

    from gateway.analysis import analyze_log
    from gateway.cli import main

    own_log, machine_log = tmp_path / "own.blf", tmp_path / "machine.blf"
    with can.Logger(str(own_log)) as log:
        SimRig(traffic_log=log).run(30.0).close()
    with can.Logger(str(machine_log)) as log:
        SimRig(profile=load_profile(MACHINE), bridge=MachineBridge(),
               traffic_log=log).run(30.0).close()
    (own,) = analyze_log(str(own_log)).analyses
    out = tmp_path / "machine.json"
    assert main(["analyze", str(machine_log), "--profile", str(MACHINE),
                 "--json", str(out)]) == 0
    assert "error" not in capsys.readouterr().err
    (run,) = json.loads(out.read_text())["logs"][0]["runs"]
    assert run["samples"] == own.summary()["samples"] == 30000
    assert run["counts"]["samples_lost"] == run["counts"]["incomplete_samples"] == 0
    truth = {p["name"]: p for p in own.summary()["parameters"]}
    for p in run["parameters"]:
        if p["name"] not in ("I", "f", "Bf", "G0", "inv_beta"):
            continue  # the lumped disturbances: near zero, no relative figure
        ref = truth[p["name"]]
        print(f"{p['name']}: machine {p['batch']:.5g}, project {ref['batch']:.5g}, "
              f"true {ref['true']:.5g}")
        assert p["batch"] == pytest.approx(ref["batch"], rel=0.02), p["name"]
        assert p["batch"] == pytest.approx(ref["true"], rel=0.02), p["name"]
    # Without the profile the machine's log is none of the project's frames: said so.
    assert main(["analyze", str(machine_log)]) == 2
    assert "none of the DBC's sensor frames" in capsys.readouterr().err
