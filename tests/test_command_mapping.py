"""A user's own DBC (issue 27): the valve command mapped with its range and neutral, never
wrapped or sign-flipped (a property test against cantools' own encode), outputs the
signals cannot hold refused when loaded, a DBC with a broken message it does not use,
units it cannot read, and a machine on 29-bit IDs running the loop end to end."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import HealthCheck, event, given, settings, strategies as st
from simrig import SimRig
from test_profile import MachineBridge

from gateway.check import check_frames
from gateway.codec import GatewayCodec
from gateway.config import ConfigError
from gateway.profile import DBC_DIR, load_profile, profile_from_dict, raw_range
from hydraulic_hil_dbc.values import CommandMode

MACHINE = DBC_DIR / "example_machine.profile.toml"
MACHINE_DBC = (DBC_DIR / "example_machine.dbc").read_text()
SETPOINT = ' SG_ Setpoint : 0|16@1- (0.01,0) [-100|100] "%" VALVE\n SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n'
FAKE = Path("/machines/boom.profile.toml")  # the file errors name (nothing is read from it)


def machine_dbc(setpoint: str = SETPOINT, length: int = 3, extra: str = "",
                replace: tuple[str, str] = ("", "")) -> str:
    """The example machine's DBC with ValveSetpoint's signals (and length) replaced."""
    text = MACHINE_DBC.replace("BO_ 523 ValveSetpoint: 3 CONTROLLER\n" + SETPOINT,
                               f"BO_ 523 ValveSetpoint: {length} CONTROLLER\n{setpoint}")
    assert "ValveSetpoint" in text and (setpoint == SETPOINT or SETPOINT not in text)
    text = text.replace(*replace) if replace[0] else text
    return text.replace("\n\nCM_ ", f"\n{extra}\n\nCM_ ", 1)


def load(dbc_text: str, command: dict | None = None, full_scale_v: float = 10.0,
         outputs: dict | None = None):
    """The example machine's profile on ``dbc_text``, with ``command`` as its
    valve_command's keys (message and signal added)."""
    data = tomllib.loads(MACHINE.read_text())
    data["device"]["command_full_scale_v"] = full_scale_v
    if command is not None:
        data["outputs"]["valve_command"] = {"message": "ValveSetpoint", "signal": "Setpoint",
                                            **command}
    data["outputs"].update(outputs or {})
    db = cantools.database.load_string(dbc_text, strict=False)
    return profile_from_dict(data, FAKE, db=db)


def refusal(dbc_text: str, command: dict | None = None, **kw) -> str:
    with pytest.raises(ConfigError) as err:
        load(dbc_text, command, **kw)
    text = str(err.value)
    assert text.startswith(f"{FAKE}: ") and "\n" not in text  # one line, naming the file
    return text


def frames(profile, u: float) -> tuple[bytes, bytes]:
    """The valve command for ``u`` (V) from the compiled and the Python codec."""
    return tuple(GatewayCodec(profile.db, profile, compiled).encode_command(
        0, CommandMode.CONTROL, u, 0) for compiled in (True, False))


# -- the command's range -----------------------------------------------------------------

def test_a_0_to_100_percent_setpoint_needs_its_neutral_and_then_spans_the_command():
    dbc = machine_dbc(' SG_ Setpoint : 0|16@1+ (0.01,0) [0|100] "%" VALVE\n'
                      ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n')
    text = refusal(dbc, {"unit": "%"})
    assert "valve_command: ValveSetpoint.Setpoint carries 0..100 %" in text
    assert "+0..+10 V, not the full command -10..+10 V" in text and "neutral" in text
    p = load(dbc, {"unit": "%", "neutral": 50})
    codec = GatewayCodec(p.db, p)
    msg = p.db.get_message_by_name("ValveSetpoint")
    sent = [msg.decode(codec.encode_command(0, CommandMode.CONTROL, u, 0))["Setpoint"]
            for u in (0.0, 10.0, -10.0, 5.0, -2.5, 14.0, -1e300, math.nan)]
    assert sent == pytest.approx([50, 100, 0, 75, 37.5, 100, 0, 50])
    assert codec.command_as_sent(-2.5) == pytest.approx(-2.5)


def test_a_4_to_20_ma_current_with_12_ma_neutral():
    dbc = machine_dbc(' SG_ Setpoint : 0|16@1+ (0.001,0) [0|25] "mA" VALVE\n'
                      ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n')
    p = load(dbc, {"unit": "mA", "neutral": 12, "min": 4, "max": 20})
    msg = p.db.get_message_by_name("ValveSetpoint")
    codec = GatewayCodec(p.db, p)
    sent = [msg.decode(codec.encode_command(0, CommandMode.CONTROL, u, 0))["Setpoint"]
            for u in (0.0, 10.0, -10.0, 30.0, -30.0)]
    assert sent == pytest.approx([12, 20, 4, 20, 4])  # never past the profile's range
    text = refusal(dbc, {"unit": "mA", "neutral": 12, "min": 4, "max": 30})
    assert "max: 30 is beyond what ValveSetpoint.Setpoint holds (0..25)" in text
    text = refusal(dbc, {"unit": "mA", "neutral": 30})
    assert "neutral: 30 must lie inside the range 0..25 mA" in text
    text = refusal(dbc, {"unit": "V", "neutral": 12})
    assert "the DBC gives ValveSetpoint.Setpoint in 'mA', the profile says 'V'" in text
    text = refusal(dbc, {"unit": "mA", "neutral": 12, "scale": 2})
    assert "neutral maps the command by itself" in text
    text = refusal(dbc, {"unit": "%", "min": 4})
    assert "give neutral too" in text


def test_a_range_one_step_wider_than_its_bits_saturates_instead_of_wrapping():
    """DBC [-8|8] in 11 bits of 1/128 reaches +7.992: +8 goes out as that, not -8."""
    dbc = machine_dbc(' SG_ Setpoint : 0|11@1- (0.0078125,0) [-8|8] "V" VALVE\n'
                      ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n')
    text = refusal(dbc, {"unit": "V"})
    assert "carries -8..7.99219 V, DBC range -8..8, raw -1024..1023 of 11 bits" in text
    assert "not the full command -10..+10 V" in text
    p = load(dbc, {"unit": "V"}, full_scale_v=8.0)
    msg = p.db.get_message_by_name("ValveSetpoint")
    for u, x in ((8.0, 7.9921875), (9.0, 7.9921875), (-8.0, -8.0), (-9.0, -8.0),
                 (7.99, 7.9921875)):
        compiled, python = frames(p, u)
        assert compiled == python
        assert msg.decode(compiled)["Setpoint"] == x


def test_a_command_without_a_dbc_range_is_held_to_its_bits_and_the_full_scale():
    dbc = machine_dbc(' SG_ Setpoint : 0|12@1- (0.01,0) [0|0] "V" VALVE\n'
                      ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n')
    p = load(dbc, {"unit": "V"})  # 12 bits of 0.01 V: -20.48..20.47 V
    assert p.outputs["valve_command"].raw == (-2048, 2047)
    msg = p.db.get_message_by_name("ValveSetpoint")
    for u in (10.0, 28.0, 1e9):
        compiled, python = frames(p, u)
        assert compiled == python and msg.decode(compiled)["Setpoint"] == 10.0
    assert msg.decode(frames(p, -1e300)[0])["Setpoint"] == -10.0
    for u in (math.inf, -math.inf, math.nan):  # a command that is no number: neutral
        assert {msg.decode(f)["Setpoint"] for f in frames(p, u)} == {0.0}


def test_mode_values_and_the_source_counter_must_be_held_exactly():
    dbc = machine_dbc(' SG_ Setpoint : 0|16@1- (0.01,0) [-100|100] "%" VALVE\n'
                      ' SG_ Mode : 16|8@1+ (0.0078125,0) [0|1.9921875] "" VALVE\n'
                      ' SG_ Source : 24|2@1+ (1,0) [0|3] "" VALVE\n'
                      ' SG_ Alive : 32|8@1+ (1,0) [0|255] "" VALVE\n', length=5)
    mode = {"message": "ValveSetpoint", "signal": "Mode"}
    text = refusal(dbc, outputs={"mode": mode})
    assert "[outputs] mode: ValveSetpoint.Mode cannot carry value 2: it holds 0..1.99219 " \
           "in steps of 0.0078125" in text
    assert load(dbc, outputs={"mode": {**mode, "values": [0, 1, 0]}}).outputs["mode"].values \
        == (0, 1, 0)
    text = refusal(dbc, outputs={"source_counter": {"message": "ValveSetpoint",
                                                    "signal": "Source"}})
    assert "cannot carry a 4-bit sample counter (0..15)" in text


def test_raw_range_is_the_bits_within_the_dbc_range():
    db = cantools.database.load_string(machine_dbc(
        ' SG_ Setpoint : 0|16@1- (0.001,0) [-10|10] "V" VALVE\n'
        ' SG_ Alive : 16|8@1+ (1,0) [0|255] "" VALVE\n'), strict=False)
    sig = db.get_message_by_name("ValveSetpoint").get_signal_by_name("Setpoint")
    assert raw_range(sig) == (-10000, 10000)  # 10 / 0.001 is 9999.999...: on the step
    assert raw_range(sig, 0.0, 5.0005) == (0, 5000)
    alive = db.get_message_by_name("ValveSetpoint").get_signal_by_name("Alive")
    assert raw_range(alive) == (0, 255) and raw_range(alive, 300.0) == (300, 255)  # empty


# -- the property: never wrapped, never sign-flipped, as cantools encodes it ----------------

SCALES = [1.0, 0.5, 0.1, 0.01, 0.001, 1 / 128, 0.0015625, 2.0, 10.0, 0.2, 0.025]
OFFSETS = [0.0, -50.0, 50.0, 4.0, -100.0, 12.5, 1000.0, -0.5]


@st.composite
def layouts(draw):
    """A valve command signal of a random layout, range and mapping in 7 bytes (the
    alive counter in the 8th), and the profile keys that map it."""
    n = draw(st.integers(2, 40))
    signed = draw(st.booleans())
    if draw(st.booleans()):  # Intel
        start = draw(st.integers(0, 56 - n))
        layout = f"{start}|{n}@1{'-' if signed else '+'}"
    else:  # Motorola: the MSB's position in the big-endian bit stream
        pos = draw(st.integers(0, 56 - n))
        layout = f"{(pos // 8) * 8 + 7 - pos % 8}|{n}@0{'-' if signed else '+'}"
    scale = draw(st.sampled_from(SCALES)) * draw(st.sampled_from([1.0, 1.0, -1.0]))
    offset = draw(st.sampled_from(OFFSETS))
    lo_raw, hi_raw = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if signed else (0, (1 << n) - 1)
    ends = sorted((lo_raw * scale + offset, hi_raw * scale + offset))
    if draw(st.booleans()):
        a, b = sorted(draw(st.floats(ends[0] - 5, ends[1] + 5, allow_nan=False))
                      for _ in range(2))
        dbc_range = (round(a, 4), round(b, 4))
    else:
        dbc_range = (0, 0)  # none
    unit = draw(st.sampled_from(["V", "%", "mA"]))
    keys: dict = {"unit": unit, "sign": draw(st.sampled_from([1, -1]))}
    if unit == "mA" or draw(st.booleans()):
        lo, hi = ends if dbc_range == (0, 0) else dbc_range
        keys["neutral"] = round(draw(st.floats(lo - 1, hi + 1, allow_nan=False)), 3)
        if draw(st.booleans()):
            n = keys["neutral"]  # (rounded: it may lie just outside lo - 1 .. hi + 1)
            keys["min"] = round(draw(st.floats(min(lo - 1, n), n, allow_nan=False)), 3)
            keys["max"] = round(draw(st.floats(n, max(hi + 1, n), allow_nan=False)), 3)
    else:
        keys["scale"] = draw(st.sampled_from([1.0, 2.0, 0.1, -1.0, 10.0]))
        keys["offset"] = draw(st.sampled_from([0.0, -50.0, 5.0, -5.0]))
    line = (f' SG_ Setpoint : {layout} ({scale:.10g},{offset:.10g}) '
            f'[{dbc_range[0]:.10g}|{dbc_range[1]:.10g}] "{unit}" VALVE\n'
            ' SG_ Alive : 56|8@1+ (1,0) [0|255] "" VALVE\n')
    return line, keys, draw(st.sampled_from([10.0, 8.0, 24.0]))


COMMANDS = st.one_of(st.floats(-30.0, 30.0), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([0.0, 10.0, -10.0, 8.0, -8.0, 24.0, -24.0]))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.lists(COMMANDS, min_size=1, max_size=6))
def test_a_command_never_leaves_wrapped_or_sign_flipped(layout, commands):
    """Any layout, range and mapping: refused when loaded with one line naming the file,
    the key and (for what the signal cannot carry) the signal; else every command goes
    out within one resolution step of itself saturated to the full command, the bytes
    the same from the compiled and the Python codec, and those cantools' own encode
    gives for the value (strict: inside the DBC's range)."""
    line, keys, full_scale = layout
    dbc = machine_dbc(line, length=8)
    try:
        p = load(dbc, keys, full_scale_v=full_scale)
    except ConfigError as exc:
        text = str(exc)
        assert text.startswith(f"{FAKE}: [outputs] valve_command") and "\n" not in text
        if "carries" in text or "steps of" in text:
            assert "ValveSetpoint.Setpoint" in text and "command_full_scale_v" in text
        event("refused")
        return
    event("loaded")
    msg = p.db.get_message_by_name("ValveSetpoint")
    sig = msg.get_signal_by_name("Setpoint")
    cmd = p.outputs["valve_command"]
    step = abs(cmd.gain * sig.scale)
    codecs = [GatewayCodec(p.db, p, compiled) for compiled in (True, False)]
    for u in commands:
        compiled, python = (c.encode_command(0, CommandMode.CONTROL, u, 0) for c in codecs)
        assert compiled == python
        values = msg.decode(compiled, decode_choices=False)
        sent = cmd.to_si(values["Setpoint"])
        assert sent == pytest.approx(codecs[0].command_as_sent(u), abs=1e-9 * full_scale)
        target = min(max(u, -full_scale), full_scale) if math.isfinite(u) else 0.0  # inf: neutral
        assert abs(sent - target) <= step * (1 + 1e-6) + 1e-9 * full_scale, (u, sent)
        x = values["Setpoint"]
        if sig.minimum is not None:  # (cantools' decode may be one ulp past its range)
            x = min(max(x, sig.minimum), sig.maximum)
        assert msg.encode({"Setpoint": x, "Alive": values["Alive"]}, strict=True) == compiled


# -- a user's DBC: a broken message it does not use, units it cannot read ------------------

BROKEN = ('BO_ 1000 Lights: 2 VALVE\n SG_ Beam : 0|16@1+ (1,0) [0|0] "" CONTROLLER\n'
          ' SG_ Flash : 8|8@1+ (1,0) [0|0] "" CONTROLLER\n')


def test_a_broken_message_the_profile_does_not_use_is_a_warning(caplog, tmp_path):
    dbc = machine_dbc(extra=BROKEN)
    with pytest.raises(Exception):
        cantools.database.load_string(dbc, strict=True)  # what strict loading refused
    p = load(dbc)
    assert len(p.warnings) == 1 and "message Lights (not used by the profile)" in p.warnings[0]
    assert "overlapping" in p.warnings[0]
    # From files, as `gateway run --profile` loads them: the same, and logged.
    (tmp_path / "m.dbc").write_text(dbc)
    (tmp_path / "m.toml").write_text(MACHINE.read_text().replace(
        '"example_machine.dbc"', '"m.dbc"'))
    with caplog.at_level("WARNING"):
        assert load_profile(tmp_path / "m.toml").name.startswith("example machine")
    assert "Lights" in caplog.text
    # One with a signal no codec can carry (a factor of 0), not mapped: named, and the
    # codec is built all the same.
    p = load(machine_dbc(extra='BO_ 1001 Lamp: 2 VALVE\n SG_ Beam : 0|8@1+ (0,0) [0|0] "" X\n'))
    assert "message Lamp (not used by the profile): signal Beam: factor 0" in p.warnings[0]
    assert GatewayCodec(p.db, p).command_as_sent(5.0) == pytest.approx(5.0)
    # A broken message the profile maps is refused, naming it.
    bad = machine_dbc(replace=(' SG_ DeviceState : 16|8@1+', ' SG_ DeviceState : 8|8@1+'))
    text = refusal(bad)
    assert "message ValveActual:" in text and "overlapping" in text


def test_a_dbc_unit_the_project_cannot_read_is_named_and_the_profiles_used():
    dbc = machine_dbc(replace=('"bar" CONTROLLER\n SG_ P2', '"Unit_Bar" CONTROLLER\n SG_ P2'))
    p = load(dbc)
    assert p.warnings == ("[inputs] pressure_a: the DBC gives CylinderPressures.P1 in "
                          "'Unit_Bar', a unit the project cannot read: taken as the "
                          "profile's 'bar'",)
    prs = p.db.get_message_by_name("CylinderPressures")
    frame = GatewayCodec(p.db, p).decode(prs.frame_id, prs.encode({"P1": 12.5, "P2": 1,
                                                                   "Supply": 200}))
    assert frame.pressure_a_pa == pytest.approx(12.5e5)
    # A unit it knows that disagrees stays an error.
    dbc = machine_dbc(replace=('"bar" CONTROLLER\n SG_ P2', '"psi" CONTROLLER\n SG_ P2'))
    assert "in 'psi', the profile says 'bar'" in refusal(dbc)


# -- a machine on 29-bit IDs ------------------------------------------------------------

EXT = 0x18FF0000  # each of the example machine's messages at 0x18FF0000 + its 11-bit ID


def extended_files(tmp_path: Path) -> Path:
    """The example machine with every message on a 29-bit ID; its profile's path."""
    text = re.sub(r"\bBO_ (\d+) ", lambda m: f"BO_ {(EXT | int(m[1])) | 0x80000000} ",
                  MACHINE_DBC)
    text = re.sub(r"\b(BO_|SG_) (\d+) ", lambda m: f"{m[1]} {(EXT | int(m[2])) | 0x80000000} "
                  if int(m[2]) < 0x800 else m[0], text)
    (tmp_path / "ext.dbc").write_text(text)
    profile = tmp_path / "ext.profile.toml"
    profile.write_text(MACHINE.read_text().replace('"example_machine.dbc"', '"ext.dbc"'))
    return profile


class ExtendedBridge(MachineBridge):
    """The example machine's devices on 29-bit IDs."""

    def to_gateway(self, msg: can.Message) -> list[can.Message]:
        out = super().to_gateway(msg)
        for m in out:
            m.arbitration_id, m.is_extended_id = EXT | m.arbitration_id, True
        return out

    def to_plant(self, msg: can.Message) -> list[can.Message]:
        if not msg.is_extended_id or msg.arbitration_id & ~0x7FF != EXT:
            return []
        msg.arbitration_id &= 0x7FF
        return super().to_plant(msg)


def test_a_machine_on_29_bit_ids_runs_the_loop_checks_and_is_analysed(tmp_path):
    path = extended_files(tmp_path)
    p = load_profile(path)
    codec = GatewayCodec(p.db, p)
    enc = p.db.get_message_by_name("BoomEncoder")
    assert enc.is_extended_frame and enc.frame_id == EXT | 394
    assert codec.canonical_id(EXT | 394, True) == EXT | 394
    assert codec.canonical_id(EXT | 394, False) is None  # not its frame format
    assert codec.is_extended(codec.command.frame_id)
    log = tmp_path / "ext.blf"
    with can.Logger(str(log)) as traffic:
        rig = SimRig(profile=p, bridge=ExtendedBridge(), traffic_log=traffic).run(3.0)
        # An 11-bit frame of an extended message's number is not that message.
        before = rig.node.counts["unknown_frames"]
        rig.node.receive(can.Message(arbitration_id=394, is_extended_id=False,
                                     data=bytes(7), timestamp=rig.clock.t), rig.clock.t)
        assert rig.node.counts["unknown_frames"] == before + 1
        rig.close()
    r = rig.report()
    assert r["error"] is None and r["loop"]["cycles"] == 3000
    assert r["loop"]["safe_state_entries"] == 0 and r["loop"]["valve_faults"] == 0
    sent = [m for m in can.LogReader(str(log)) if m.arbitration_id == EXT | 523]
    assert len(sent) >= 2900 and all(m.is_extended_id for m in sent)
    # gateway check hears the extended frames as their messages.
    heard = [m for m in can.LogReader(str(log)) if m.arbitration_id == EXT | 394]
    result = check_frames(heard, p.db, {"BoomEncoder"}, 3.0, integrity=codec.integrity())
    m = next(m for m in result.messages if m.name == "BoomEncoder")
    assert m.frames == len(heard) >= 2900 and m.counter_errors == 0
    # gateway analyze reads the log's 29-bit frames through the profile.
    from gateway.cli import main

    out = tmp_path / "ext.json"
    assert main(["analyze", str(log), "--profile", str(path), "--json", str(out)]) == 0
    (run,) = json.loads(out.read_text())["logs"][0]["runs"]
    assert run["samples"] >= 2990 and run["counts"]["incomplete_samples"] == 0
