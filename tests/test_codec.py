"""The DBC contract and both codecs: byte-exact frames, E2E checks, fuzzing."""

import math

# python-can first: its .mf4 support imports asammdf, which imports canmatrix, and
# canmatrix imported first imports python-can half-way through itself, so that
# asammdf's import fails and python-can quietly goes without .mf4 for the whole session.
import can  # noqa: F401
import canmatrix.formats as canmatrix_formats
import cantools
import pytest
from crccheck.crc import Crc8Autosar
from hypothesis import given, settings, strategies as st
from lxml import etree

from hydraulic_hil_dbc.values import PARAMETER_NAMES
from gateway.codec import (DEFAULT_DBC, CrcError, EncoderFrame, FrameError, GatewayCodec,
                           LengthError, PressureFrame, TruthFrame, UnknownFrameError, load_dbc)
from gateway.config import ConfigError
from plant_emulator.codec import (CommandCrcError, CommandError, PlantCodec,
                                  load_dbc as load_plant_dbc)

GW = GatewayCodec(load_dbc())
PL = PlantCodec(load_plant_dbc())


def test_dbc_loads_strict_with_cycle_times_and_resolutions():
    db = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert cycles == {"ValveCommand": 1, "Encoder": 1, "Pressures": 1, "ValveStatus": 10,
                      "GatewayStatus": 10, "ParameterEstimate": 10, "PlantTruth": 100,
                      "Setpoint": 20,  # an operator's, for run --reference bus
                      "StopRequest": None}  # an event: sent when an operator asks
    assert db.get_message_by_name("StopRequest").send_type == "event"
    sig = {(m.name, s.name): s for m in db.messages for s in m.signals}
    assert sig["Encoder", "Angle"].scale <= 1e-6
    assert sig["Pressures", "PressureA"].scale <= 1000
    assert sig["ValveCommand", "Command"].scale <= 1e-3
    for m in db.messages:  # every frame carries an alive counter and a CRC
        crc, counter = sig[m.name, f"{m.name}_CRC"], sig[m.name, f"{m.name}_Counter"]
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4)
    names = [s.name for m in db.messages for s in m.signals]
    assert len(names) == len(set(names))  # unique across the DBC, as AUTOSAR needs


def _crc(frame_id, data):
    """Independent CRC: CRC8 AUTOSAR (0x2F) over bytes 1..7 and the data ID of the
    message's list at the frame's counter (E2EDataID, the folded ID, + 16 c)."""
    counter = data[1] & 0x0F
    data_id = ((frame_id & 0xFF) ^ ((frame_id >> 8) << 5)) + 16 * counter
    return Crc8Autosar.calc(bytes(data[1:]) + bytes([data_id & 0xFF]))


@pytest.mark.parametrize("frame_id, data", [
    (0x080, GW.encode_command(3, 1, -1.23456, 5)),
    (0x101, PL.encode_encoder(7, 1.57, -0.77)),
    (0x102, PL.encode_pressures(15, 2283437.0, 2522184.0, 7e6)),
    (0x301, GW.encode_estimate(2, 4, 1e-9)),
])
def test_frames_are_byte_exact(frame_id, data):
    expected = {
        0x080: "ea132dfb05000000",  # counter 3, mode 1, -1.235 V (0xFB2D), source 5
        0x101: "c817d0f4173040f4",  # counter 7, velocity valid, 1.570000, -0.770000
        0x102: "b00feb08da09581b",  # counter 15, 2283, 2522, 7000 kPa
        0x301: "300204005f708930",  # counter 2, index 4, float32(1e-9)
    }[frame_id]
    assert data.hex() == expected
    assert data[0] == _crc(frame_id, data)


def test_command_round_trip_and_saturation():
    cmd = PL.decode_command(GW.encode_command(9, 1, 4.2, 12))
    assert (cmd.counter, cmd.mode, cmd.command_v, cmd.source_counter) == (9, 1, 4.2, 12)
    assert PL.decode_command(GW.encode_command(0, 1, 55.0, 0)).command_v == 10.0
    assert PL.decode_command(GW.encode_command(0, 1, float("nan"), 0)).command_v == 0.0


def test_sensor_round_trip_quantises_to_the_dbc():
    enc = GW.decode(0x101, PL.encode_encoder(4, 0.1700004, None))
    assert enc == EncoderFrame(4, pytest.approx(0.17, abs=1e-12), None)
    prs = GW.decode(0x102, PL.encode_pressures(4, 2283437.0, -5.0, 7e6))
    assert prs == PressureFrame(4, 2283000, 0, 7000000)  # negative clipped to 0
    truth = GW.decode(0x302, PL.encode_truth(1, 4, 1e-9))
    assert isinstance(truth, TruthFrame) and truth.value == pytest.approx(1e-9, rel=1e-7)


def test_every_single_bit_flip_fails_the_crc():
    good = PL.encode_encoder(5, 0.5, 0.1)
    for byte in range(8):
        for bit in range(8):
            bad = bytearray(good)
            bad[byte] ^= 1 << bit
            with pytest.raises(CrcError):
                GW.decode(0x101, bytes(bad))
    with pytest.raises(CommandCrcError):
        bad = bytearray(GW.encode_command(1, 1, 1.0, 1))
        bad[2] ^= 0x10
        PL.decode_command(bytes(bad))


def test_frame_under_another_id_or_counter_fails():
    data = PL.encode_encoder(5, 0.5, 0.1)
    with pytest.raises(CrcError):
        GW.decode(0x102, data)  # an Encoder replayed as Pressures
    with pytest.raises(UnknownFrameError):
        GW.decode(0x555, data)
    with pytest.raises(LengthError):
        GW.decode(0x101, data[:7])


def test_dbc_without_a_needed_message_is_a_clear_error(tmp_path):
    text = DEFAULT_DBC.read_text()
    bad = tmp_path / "bad.dbc"
    bad.write_text(text.replace(" SG_ PressureSupply : 48|16@1+ (1000,0) [0|65535000] \"Pa\" GATEWAY\n", ""))
    with pytest.raises(ConfigError, match="message Pressures has no signal 'PressureSupply'"):
        load_dbc(bad)
    with pytest.raises(ConfigError, match="cannot read DBC"):
        load_dbc(tmp_path / "missing.dbc")


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_gateway_decode_never_crashes_on_random_bytes(frame_id, data):
    try:
        GW.decode(frame_id, data)
    except FrameError:
        pass


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=0, max_size=8))
def test_plant_decode_never_crashes_on_random_bytes(data):
    try:
        PL.decode_command(data)
    except CommandError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 15), st.floats(-8.3, 8.3), st.one_of(st.none(), st.floats(-8.3, 8.3)),
       st.floats(0, 6.5e7), st.floats(0, 6.5e7))
def test_random_sensor_values_round_trip_within_one_bit(counter, angle, vel, p1, p2):
    enc = GW.decode(0x101, PL.encode_encoder(counter, angle, vel))
    assert enc.counter == counter and abs(enc.angle_rad - angle) <= 0.5e-6 + 1e-12
    assert (enc.velocity_rad_s is None) == (vel is None)
    if vel is not None:
        assert abs(enc.velocity_rad_s - vel) <= 0.5e-6 + 1e-12
    prs = GW.decode(0x102, PL.encode_pressures(counter, p1, p2, 7e6))
    assert abs(prs.pressure_a_pa - p1) <= 500 and abs(prs.pressure_b_pa - p2) <= 500


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 15), st.floats(-10, 10), st.integers(0, 15))
def test_random_commands_round_trip_within_one_millivolt(counter, u, source):
    cmd = PL.decode_command(GW.encode_command(counter, 1, u, source))
    assert abs(cmd.command_v - u) <= 0.5e-3 + 1e-12 and cmd.source_counter == source
    assert math.isfinite(cmd.command_v)


def test_frame_layout_encodes_and_decodes_as_cantools_byte_for_byte():
    """The loop's per-frame path (FrameLayout) against cantools, every message of the
    DBC and a big-endian one, random values over each signal's whole raw range."""
    import random

    import cantools

    from gateway.codec import FrameLayout
    big = cantools.database.load_string(
        'VERSION ""\nBO_ 100 M: 8 X\n SG_ A : 7|12@0- (0.5,-3) [0|0] "" X\n'
        ' SG_ B : 11|20@0+ (1e-3,0) [0|0] "" X\n SG_ C : 39|32@0- (1,0) [0|0] "" X\n'
        ' SG_ D : 56|3@1+ (1,0) [0|0] "" X\nSIG_VALTYPE_ 100 C : 1;\n', strict=False)
    rng = random.Random(7)
    for msg in list(load_dbc().messages) + list(big.messages):
        layout = FrameLayout(msg)
        names = [s.name for s in msg.signals]
        decode = layout.decoder(*names)
        for _ in range(300):
            values = {}
            for sig in msg.signals:
                if sig.is_float:
                    values[sig.name] = rng.uniform(-1e3, 1e3)
                    continue
                lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
                raw = rng.randrange(lo, lo + (1 << sig.length))
                values[sig.name] = raw * sig.scale + sig.offset
            if msg.is_multiplexed():  # one multiplexed signal at a time, as on the bus
                index = rng.randrange(7)
                crc, counter, mux = (s.name for s in msg.signals[:3])  # CRC, counter, index
                chosen = msg.signals[3 + index].name
                values = {k: values[k] for k in (crc, counter, chosen)}
                values[mux] = index
            ref = msg.encode(values, scaling=True, strict=False)
            assert bytes(layout.encode(values)) == bytes(ref), (msg.name, values)
            expect = msg.decode(ref, decode_choices=False)
            got = dict(zip(names, decode(ref)))
            for k, v in expect.items():
                assert got[k] == v or abs(got[k] - v) <= 1e-9 * abs(v), (msg.name, k)


def test_compiled_frames_read_and_write_as_the_python_path():
    """read_frame / write_frame (one compiled call a frame) against FrameLayout, every
    integer signal of every DBC in dbc/ and a big-endian message: random payloads decode
    to the same values, the values encode back to the same bytes; with a data ID the
    CRC is checked and set as hydraulic_hil_dbc.e2e does."""
    import os
    import random

    import numpy as np

    from gateway.codec import READ_CRC, READ_LENGTH, READ_OK, FrameLayout
    from hydraulic_hil_dbc import DBC_DIR
    from hydraulic_hil_dbc import e2e
    big = cantools.database.load_string(
        'VERSION ""\nBO_ 100 M: 8 X\n SG_ A : 7|12@0- (0.5,-3) [0|0] "" X\n'
        ' SG_ B : 11|20@0+ (1e-3,0) [0|0] "" X\n SG_ C : 39|17@0- (1,0) [0|0] "" X\n'
        ' SG_ D : 56|3@1+ (1,0) [0|0] "" X\n', strict=False)
    rng = random.Random(11)
    messages = list(big.messages)
    for path in sorted(DBC_DIR.glob("*.dbc")):
        messages += cantools.database.load_file(str(path), strict=False).messages
    checked = 0
    for msg in messages:
        layout = FrameLayout(msg)
        names = tuple(s.name for s in msg.signals if not s.is_float and s.length <= 53)
        if not names or msg.length > 8:
            assert layout.packed(tuple(s.name for s in msg.signals)) is None
            continue
        packed, decode = layout.packed(names), layout.decoder(*names)
        for _ in range(200):
            data = bytes(rng.randrange(256) for _ in range(msg.length))
            status, values = packed.read(data)
            assert status == READ_OK and values == decode(data), msg.name
            want = bytes(layout.encode(dict(zip(names, values))))
            assert packed.write(np.array(values)) == want, msg.name
            checked += 1
        assert packed.read(bytes(msg.length + 1))[0] == READ_LENGTH
    assert checked > 7000
    # With the E2E check: Encoder's data ID, every counter, and every single-bit flip.
    enc = load_dbc().get_message_by_name("Encoder")
    names = tuple(s.name for s in enc.signals)
    data_id = GW.e2e.data_id(enc.frame_id)
    packed = FrameLayout(enc).packed(names, data_id)
    for counter in range(16):
        layout = FrameLayout(enc)  # random signals (the unused bits zero, as sent)
        payload = layout.encode(dict(zip(names, layout.decoder(*names)(os.urandom(8)))))
        want = e2e.protect(data_id, payload, counter)
        values = np.array(layout.decoder(*names)(want))
        assert packed.write(values, counter) == want
        assert packed.read(want)[0] == READ_OK
        for bit in range(64):
            bad = bytearray(want)
            bad[bit // 8] ^= 1 << (bit % 8)
            assert packed.read(bytes(bad))[0] == READ_CRC


def test_the_compiled_loop_sends_the_python_paths_bytes_on_a_recorded_run():
    """Two closed-loop runs of 3 s, the gateway's codec compiled in one and on the Python
    path in the other, with bad CRCs, corrupted and dropped frames and an out-of-range
    angle (a safe state and back): the same frames on the bus, byte for byte; and every
    recorded frame, and each with a bit flipped or a byte short, decodes alike."""
    from dataclasses import replace

    from simrig import SimRig

    from plant_emulator.faults import Fault

    faults = (Fault("bad_crc", "Encoder", 0.5, 0.7, rate=0.2),
              Fault("corrupt", "Pressures", 1.0, 1.2, rate=0.2),
              Fault("drop", "sensors", 1.4, 1.6, rate=0.3),
              Fault("out_of_range", "angle", 2.0, 2.05))
    logs = {}
    for compiled in (True, False):
        frames: list = []

        class Keep(can.Listener):
            def on_message_received(self, msg, frames=frames):
                frames.append((msg.arbitration_id, bytes(msg.data)))

        rig = SimRig(faults=faults, traffic_log=Keep(), compiled=compiled).run(3.0)
        report = rig.report()
        rig.close()
        logs[compiled] = frames
    python = GatewayCodec(load_dbc(), compiled=False)
    status_id = GW.status.frame_id

    def comparable(frames):  # a status frame's compute time is the wall clock's
        return [(fid, replace(python.decode_own(fid, d), compute_time_max_s=0.0)
                 if fid == status_id else d) for fid, d in frames]

    assert comparable(logs[True]) == comparable(logs[False])
    assert report["loop"]["safe_state_entries"] >= 1 and report["loop"]["crc_errors"] > 0
    sent = [d for fid, d in logs[True] if fid == GW.command.frame_id]
    assert len(sent) > 2800
    for fid, data in logs[True]:
        for d in (data, bytes([data[0] ^ 0x10]) + data[1:], data[:-1]):
            outcome = []
            for codec in (GW, python):
                try:
                    outcome.append(codec.decode(fid, d) if not codec.is_own(fid)
                                   else codec.decode_own(fid, d))
                except FrameError as exc:
                    outcome.append(type(exc))
            assert outcome[0] == outcome[1], (hex(fid), d.hex())
    for data in sent:  # each command re-encoded from what it carries, by both codecs
        c = python.decode_own(GW.command.frame_id, data)
        for codec in (GW, python):
            assert codec.encode_command(c.counter, c.mode, c.command_v,
                                        c.source_counter) == data


# -- E2E data IDs: one per message (dbc/e2e.py) ---------------------------------------
def _protected(db):
    from hydraulic_hil_dbc import e2e

    return [m for m in db.messages if e2e.is_protected(m)]


@pytest.mark.parametrize("dbc", ["hydraulic_hil.dbc", "hydraulic_hil_2khz.dbc"])
def test_no_frame_passes_under_another_messages_data_id(dbc):
    """Every message's frames, at each of the 16 counter values, replayed under every
    other message's ID: none passes (with the data ID taken from the ID's low byte,
    0x101, 0x201 and 0x301 shared one list, and 0x102, 0x202, 0x302 another)."""
    import numpy as np

    from hydraulic_hil_dbc import e2e

    db = load_dbc(DEFAULT_DBC.with_name(dbc))
    cfg = e2e.E2EConfig.from_dbc(db)
    ids = [m.frame_id for m in _protected(db)]
    assert len(ids) == 9 and len(set(cfg.data_ids.values())) == 9
    rng = np.random.default_rng(7)
    accepted = tried = 0
    for a in ids:
        frames = [cfg.protect(a, bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes()), c)
                  for c in range(16) for _ in range(8)]
        assert all(cfg.ok(a, f) for f in frames)
        for b in ids:
            if b != a:
                accepted += sum(cfg.ok(b, f) for f in frames)
                tried += len(frames)
    assert tried == 9 * 8 * 128 and accepted == 0


def test_an_encoder_frame_presented_as_valve_status_fails_its_crc():
    frame = PL.encode_encoder(5, 1.57, -0.77)
    assert isinstance(GW.decode(0x101, frame), EncoderFrame)
    with pytest.raises(CrcError):
        GW.decode(0x201, frame)  # it decoded as ValveStatus "following", -26.6 V


def test_every_frame_is_autosar_e2e_profile_2():
    """The frames both codecs build pass ``autosar-e2e``'s Profile 2 check (a C
    implementation nobody here wrote) under their message's DataIDList, and fail it
    under any other message's list and with any single bit flipped."""
    from e2e.p02 import e2e_p02_check

    from hydraulic_hil_dbc import e2e

    cfg = GW.e2e
    built = [(0x080, GW.encode_command(c, 1, 0.1 * c - 0.7, c)) for c in range(16)]
    built += [(0x101, PL.encode_encoder(c, 0.1 * c, -0.05 * c)) for c in range(16)]
    built += [(0x102, PL.encode_pressures(c, 1e6 + c, 2e6, 7e6)) for c in range(16)]
    built += [(0x301, GW.encode_estimate(c, c % 8, 1.0 + c)) for c in range(16)]
    lists = {m.frame_id: cfg.data_id_list(m.frame_id) for m in _protected(GW.db)}
    for fid, frame in built:
        assert e2e_p02_check(frame, lists[fid])
        assert lists[fid] == e2e.data_id_list(e2e.folded_data_id(fid))
        assert not any(e2e_p02_check(frame, lists[o]) for o in lists if o != fid)
        for bit in range(64):
            flipped = bytearray(frame)
            flipped[bit // 8] ^= 1 << (bit % 8)
            assert not e2e_p02_check(bytes(flipped), lists[fid])


def test_a_dbc_whose_messages_share_a_data_id_is_refused(tmp_path):
    text = DEFAULT_DBC.read_text()
    shared = text.replace('BA_ "E2EDataID" BO_ 258 34;', 'BA_ "E2EDataID" BO_ 258 33;')
    assert shared != text
    path = tmp_path / "shared.dbc"
    path.write_text(shared)
    from plant_emulator.params import ConfigError as PlantConfigError

    for load, error in ((load_dbc, ConfigError), (load_plant_dbc, PlantConfigError)):
        with pytest.raises(error, match="Encoder and Pressures share the E2E data ID 0x21"):
            load(path)
    # A data ID of its own, set by the attribute, is used on both sides.
    own = text.replace('BA_ "E2EDataID" BO_ 258 34;', 'BA_ "E2EDataID" BO_ 258 200;')
    path.write_text(own)
    gw, pl = GatewayCodec(load_dbc(path)), PlantCodec(load_plant_dbc(path))
    frame = pl.encode_pressures(3, 2e6, 1e6, 7e6)
    assert gw.e2e.data_id(0x102) == 200 and gw.decode(0x102, frame).pressure_a_pa == 2e6
    with pytest.raises(CrcError):
        GW.decode(0x102, frame)  # the project's DBC: another data ID


def test_cycle_times_are_whole_milliseconds_and_the_2khz_ones_microseconds():
    """GenMsgCycleTime is an INT in ms everywhere (canmatrix and cantools' C generator
    take it so); the 2 kHz contract's 0.5 ms is GenMsgCycleTimeUs."""
    import re

    from hydraulic_hil_dbc import cycle_time_s

    for name in ("hydraulic_hil.dbc", "hydraulic_hil_2khz.dbc"):
        text = DEFAULT_DBC.with_name(name).read_text()
        assert 'BA_DEF_ BO_  "GenMsgCycleTime" INT' in text
        assert all(v.isdigit() for v in
                   re.findall(r'BA_ "GenMsgCycleTime" BO_ \d+ ([^;]+);', text))
        db = cantools.database.load_file(str(DEFAULT_DBC.with_name(name)))
        from cantools.database.can.c_source import generate

        header = generate(db, "hil", "hil.h", "hil.c", "f.c")[0]
        macros = re.findall(r"_CYCLE_TIME_MS \((.+)\)", header)
        assert macros and all(re.fullmatch(r"\d+u", m) for m in macros), macros
    fast = load_dbc(DEFAULT_DBC.with_name("hydraulic_hil_2khz.dbc"))
    assert cycle_time_s(fast.get_message_by_name("Encoder")) == 5e-4
    assert cycle_time_s(fast.get_message_by_name("ValveStatus")) == 1e-2


def test_enumerated_signals_have_value_tables():
    db = load_dbc()
    for msg, sig in [("StopRequest", "Reason"), ("ValveCommand", "CommandMode"),
                     ("Encoder", "VelocityValid"), ("ValveStatus", "State"),
                     ("ValveStatus", "Lockstep"), ("GatewayStatus", "GatewayMode"),
                     ("GatewayStatus", "FaultFlags"), ("ParameterEstimate", "EstimateIndex"),
                     ("PlantTruth", "TruthIndex")]:
        assert db.get_message_by_name(msg).get_signal_by_name(sig).choices, (msg, sig)
    index = db.get_message_by_name("ParameterEstimate").get_signal_by_name("EstimateIndex").choices

    assert [str(index[i]) for i in range(8)] == list(PARAMETER_NAMES)


@pytest.mark.parametrize("name", ["hydraulic_hil.dbc", "hydraulic_hil_2khz.dbc",
                                  "cia408_valve.dbc"])
def test_the_contract_exports_to_an_arxml_that_cantools_and_canmatrix_read(name, tmp_path):
    """AUTOSAR tooling: canmatrix writes the DBC as an AUTOSAR 4 system description, and
    cantools reads every message and signal of it back where they are in the DBC (with
    repeated signal names it refused: "multiple elements with path .../E2E_CRC").
    canmatrix reads its ARXML back with the scaling and the value tables.

    Two gaps between the two tools, not the contract's: canmatrix writes no
    BASE-TYPE-ENCODING for integer base types, which cantools requires (added here: 2C
    for canmatrix's signed types, NONE for the others), and it puts the scaling on the
    I-SIGNAL, where cantools does not look (cantools checks the layout only). canmatrix
    also leaves out the cycle times and the multiplexing."""
    path, arxml = DEFAULT_DBC.parent / name, tmp_path / "contract.arxml"
    source = canmatrix_formats.loadp_flat(str(path))
    canmatrix_formats.dumpp({"": source}, str(arxml))
    back = canmatrix_formats.loadp_flat(str(arxml))
    for frame in source.frames:
        again = back.frame_by_id(frame.arbitration_id)
        assert again.size == frame.size, frame.name
        for sig in frame.signals:
            got = again.signal_by_name(sig.name)
            assert (got.start_bit, got.size, got.is_signed, got.offset, dict(got.values)) == \
                (sig.start_bit, sig.size, sig.is_signed, sig.offset, dict(sig.values)), sig.name
            # canmatrix writes 6 significant digits: CiA 408's 100/16384 % as 0.00610352
            assert math.isclose(got.factor, sig.factor, rel_tol=1e-6), sig.name
    tree = etree.parse(str(arxml))
    uri = tree.getroot().nsmap[None]
    for base in tree.iter(f"{{{uri}}}SW-BASE-TYPE"):
        if base.find(f"{{{uri}}}BASE-TYPE-ENCODING") is None:
            kind = base.find(f"{{{uri}}}SHORT-NAME").text
            etree.SubElement(base, f"{{{uri}}}BASE-TYPE-ENCODING").text = \
                "2C" if kind.startswith("s") else "NONE"
    tree.write(str(arxml))
    # strict=False: canmatrix writes a multiplexed message's signals as one flat I-PDU.
    read = cantools.database.load_file(str(arxml), strict=False)
    dbc = cantools.database.load_file(str(path))
    assert sorted(m.frame_id for m in read.messages) == sorted(m.frame_id for m in dbc.messages)
    for msg in dbc.messages:
        other = read.get_message_by_frame_id(msg.frame_id)
        assert other.length == msg.length, msg.name
        for sig in msg.signals:
            got = other.get_signal_by_name(sig.name)
            assert (got.start, got.length, got.byte_order, got.is_float) == \
                (sig.start, sig.length, sig.byte_order, sig.is_float), (msg.name, sig.name)
            assert sig.is_float or got.is_signed == sig.is_signed, (msg.name, sig.name)


@pytest.mark.parametrize("dbc", ["hydraulic_hil.dbc", "hydraulic_hil_2khz.dbc"])
def test_the_shared_enums_are_the_dbcs_value_tables(dbc):
    """hydraulic_hil_dbc.values mirrors the DBC's VAL_ tables, entry for member: one name
    per meaning on both sides, and the DBC still the contract."""
    import re

    import cantools

    from hydraulic_hil_dbc import DBC_DIR
    from hydraulic_hil_dbc.values import (CommandMode, FaultFlag, GatewayMode, Parameter,
                                          StopReason, ValveState)

    db = cantools.database.load_file(str(DBC_DIR / dbc))

    def table(message: str, signal: str) -> dict[int, str]:
        sig = db.get_message_by_name(message).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in sig.choices.items()}

    def snake(name: str) -> str:  # "EmergencyStop" -> "EMERGENCY_STOP"
        return re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()

    for enum, message, signal in ((CommandMode, "ValveCommand", "CommandMode"),
                                  (ValveState, "ValveStatus", "State"),
                                  (GatewayMode, "GatewayStatus", "GatewayMode"),
                                  (StopReason, "StopRequest", "Reason"),
                                  (FaultFlag, "GatewayStatus", "FaultFlags")):
        assert {int(m): m.name for m in enum} == \
            {k: snake(v) for k, v in table(message, signal).items()}, enum.__name__
    for message, signal in (("ParameterEstimate", "EstimateIndex"),
                            ("PlantTruth", "TruthIndex")):
        assert {int(m): m.name for m in Parameter} == table(message, signal)


def test_the_compiled_status_frame_is_the_python_paths():
    """GatewayStatus written in one compiled call: byte for byte what the Python path
    encodes, for random modes, flags, counts (held at their signals' maxima) and
    compute times (rounded to the signal's resolution, held at its top)."""
    import random

    python = GatewayCodec(load_dbc(), compiled=False)
    assert GW._status_packed is not None and python._status_packed is None
    rng = random.Random(5)
    for _ in range(3000):
        args = (rng.randrange(64), rng.randrange(3), rng.randrange(1 << 20),
                rng.randrange(400), rng.randrange(70000),
                rng.choice((0.0, -1e-6, 1.0, rng.uniform(0.0, 0.07), rng.expovariate(1e3))))
        assert GW.encode_status(*args) == python.encode_status(*args), args


def test_the_compiled_estimate_frame_is_the_python_paths():
    """ParameterEstimate written in one compiled call, its float32 as struct's bits:
    byte for byte the Python path's, for every index and values of every magnitude,
    sign, zero, a subnormal, infinity-free extremes and NaN."""
    import random

    python = GatewayCodec(load_dbc(), compiled=False)
    assert GW._estimate_packed is not None and python._estimate_packed is None
    rng = random.Random(9)
    values = [0.0, -0.0, 1e-40, -3.4e38, 3.4e38, float("nan"), 1.0 / 3.0]
    values += [rng.choice((-1, 1)) * 10 ** rng.uniform(-30, 30) for _ in range(2000)]
    for j, value in enumerate(values):
        args = (j % 16, j % len(PARAMETER_NAMES), value)
        assert GW.encode_estimate(*args) == python.encode_estimate(*args), args
    with pytest.raises(OverflowError):
        GW.encode_estimate(0, 0, 1e39)  # as the Python path: struct cannot pack it
    with pytest.raises(OverflowError):
        python.encode_estimate(0, 0, 1e39)
