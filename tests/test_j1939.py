"""The pure J1939 layer (``hydraulic_hil_dbc.j1939``) and the J1939 machine's DBC: IDs
against cantools' helpers and by hand, the NAME, the J1939-81 address claim, the ISO
11783-7 valve messages and DM1 byte for byte, and the DBC's frames against the codec."""

from __future__ import annotations

import ast
import math

import bitstruct
import cantools
import numpy as np
import pytest
from cantools import j1939 as cj
from hypothesis import given, settings
from hypothesis import strategies as st

from hydraulic_hil_dbc import DBC_DIR, cycle_time_s, j1939 as j
from hydraulic_hil_dbc.wire import PlannedMessage, planned_load

DBC = DBC_DIR / "j1939_machine.dbc"
GATEWAY, VALVE, ANGLE, PRESSURE = 0x80, 0x30, 0x40, 0x41


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC, strict=True)


# --- IDs -------------------------------------------------------------------------------

@pytest.mark.parametrize("pgn, sa, da, prio, fid", [
    (j.avc_pgn(0), GATEWAY, 255, 3, 0x0CFE3080),      # AVC valve 0 from the gateway
    (j.avc_pgn(15), GATEWAY, 255, 3, 0x0CFE3F80),
    (j.avef_pgn(3), VALVE, 255, 3, 0x0CFE1330),
    (j.PGN_DM1, VALVE, 255, 6, 0x18FECA30),
    (j.PGN_ADDRESS_CLAIMED, GATEWAY, 255, 6, 0x18EEFF80),
    (j.PGN_ADDRESS_CLAIMED, j.NULL_ADDRESS, 255, 6, 0x18EEFFFE),  # Cannot Claim
    (j.PGN_REQUEST, GATEWAY, VALVE, 6, 0x18EA3080),    # PDU1: PS is the destination
    (0xFF40, ANGLE, 255, 3, 0x0CFF4040),               # proprietary B
    (0x1EF00, 0x12, 0x34, 7, 0x1DEF3412),              # data page 1, PDU1
])
def test_ids_by_hand(pgn, sa, da, prio, fid):
    assert j.frame_id(pgn, sa, da, prio) == fid
    assert j.parse_id(fid) == (prio, pgn, sa, da)
    assert j.message_key(fid) == (pgn, sa)


@settings(max_examples=500, deadline=None)
@given(fid=st.integers(0, (1 << 29) - 1))
def test_parse_id_agrees_with_cantools_and_round_trips(fid):
    i = j.parse_id(fid)
    u = cj.frame_id_unpack(fid)
    assert i.pgn == cj.pgn_from_frame_id(fid)
    assert (i.priority, i.source_address) == (u.priority, u.source_address)
    assert i.destination_address == (u.pdu_specific if u.pdu_format < 240 else 255)
    assert j.is_pdu1(i.pgn) == cj.is_pdu_format_1(u.pdu_format)
    assert j.frame_id(i.pgn, i.source_address, i.destination_address, i.priority) == fid
    assert cj.frame_id_pack(*u) == fid


def test_id_errors():
    with pytest.raises(ValueError, match="PS byte"):
        j.frame_id(0xEA30, GATEWAY)          # PDU1 PGN with a destination inside it
    with pytest.raises(ValueError, match="everyone"):
        j.frame_id(j.PGN_DM1, VALVE, GATEWAY)  # PDU2 has no destination
    with pytest.raises(ValueError):
        j.frame_id(j.PGN_DM1, VALVE, priority=8)
    with pytest.raises(ValueError):
        j.frame_id(j.PGN_DM1, 256)
    with pytest.raises(ValueError):
        j.parse_id(1 << 29)
    with pytest.raises(ValueError):
        j.avc_pgn(16)


# --- NAME ------------------------------------------------------------------------------

def _name_bytes_by_bitstruct(n: j.Name) -> bytes:
    """The NAME's 8 bytes from its fields, most significant field first, reversed."""
    packed = bitstruct.pack("u1u3u4u7u1u8u5u3u11u21", n.arbitrary_address_capable,
                            n.industry_group, n.vehicle_system_instance, n.vehicle_system,
                            n.reserved, n.function, n.function_instance, n.ecu_instance,
                            n.manufacturer_code, n.identity_number)
    return packed[::-1]


names = st.builds(j.Name, st.integers(0, (1 << 21) - 1), st.integers(0, 2047),
                  st.integers(0, 7), st.integers(0, 31), st.integers(0, 255),
                  st.integers(0, 1), st.integers(0, 127), st.integers(0, 15),
                  st.integers(0, 7), st.booleans())


def test_name_bytes_by_hand():
    assert j.Name(identity_number=(1 << 21) - 1).to_bytes() == bytes.fromhex("ffff1f0000000000")
    assert j.Name(manufacturer_code=1).to_bytes() == bytes.fromhex("0000200000000000")
    assert j.Name(arbitrary_address_capable=True).to_bytes() == bytes(7) + b"\x80"
    assert j.Name(industry_group=2).to_bytes() == bytes(7) + b"\x20"
    assert j.Name(function=0x81, ecu_instance=1).to_bytes() == bytes.fromhex("0000000001810000")
    n = j.Name(0x12345, 0x123, 1, 2, 0x81, 0, 0x7F, 0xA, 2, True)
    assert n.to_bytes() == _name_bytes_by_bitstruct(n)


@settings(max_examples=300, deadline=None)
@given(n=names, m=names)
def test_name_round_trips_and_orders_by_value(n, m):
    data = n.to_bytes()
    assert data == _name_bytes_by_bitstruct(n)
    assert j.Name.from_bytes(data) == n
    assert j.Name.from_value(n.value) == n
    as_int = lambda name: int.from_bytes(name.to_bytes(), "little")  # noqa: E731
    assert (n < m) == (as_int(n) < as_int(m))


def test_name_priority_and_range():
    assert j.Name(identity_number=5) < j.Name(identity_number=6)
    # arbitrary-address capability is the top bit: such a NAME yields to an equal one without
    assert j.Name(arbitrary_address_capable=False) < j.Name(arbitrary_address_capable=True)
    with pytest.raises(ValueError):
        j.Name(function_instance=32)
    with pytest.raises(ValueError):
        j.Name.from_bytes(bytes(7))


# --- Address claim ---------------------------------------------------------------------

OURS = j.Name(identity_number=1000, manufacturer_code=0x100, function=130, industry_group=0,
              arbitrary_address_capable=True)
HIGHER = j.Name(identity_number=999, manufacturer_code=0x100, function=130)   # lower value
LOWER = j.Name(identity_number=1001, manufacturer_code=0x100, function=130,
               arbitrary_address_capable=True)


def _claim(name: j.Name, sa: int) -> tuple[int, bytes]:
    return 0x18EEFF00 | sa, name.to_bytes()


def test_uncontested_claim_is_usable_after_250_ms():
    c = j.AddressClaimer(OURS, GATEWAY)
    assert not c.address_usable(0.0)
    step = c.start(1.0)
    assert step.frames == [j.Frame(0x18EEFF80, OURS.to_bytes())]
    assert [e.kind for e in step.events] == ["claimed"]
    assert c.state is j.ClaimState.CLAIMED and c.address == GATEWAY
    assert not c.address_usable(1.249)
    assert c.address_usable(1.25) and c.address_usable(100.0)
    assert c.on_frame(*_claim(OURS, GATEWAY), 1.1) == ([], [])  # our own frame echoed
    assert c.on_frame(0x0CFE1030, bytes(8), 1.1) == ([], [])      # not for the claimer
    assert c.events[0].as_dict() == {"t": 1.0, "kind": "claimed", "address": GATEWAY,
                                     "other_name": None}


def test_contested_by_a_higher_priority_name_moves_to_the_next_free_address():
    c = j.AddressClaimer(OURS, GATEWAY)
    c.start(0.0)
    c.on_frame(*_claim(LOWER, 0x81), 0.05)  # 0x81 is taken by someone else
    step = c.on_frame(*_claim(HIGHER, GATEWAY), 0.1)
    assert step.frames == [j.Frame(0x18EEFF82, OURS.to_bytes())]
    assert [(e.kind, e.address) for e in step.events] == [("lost", GATEWAY), ("claimed", 0x82)]
    assert step.events[0].other == HIGHER
    assert c.address == 0x82 and not c.address_usable(0.3) and c.address_usable(0.35)
    assert c.others == {GATEWAY: HIGHER, 0x81: LOWER}


def test_contested_without_arbitrary_address_capability_cannot_claim():
    ours = j.Name(identity_number=1000, manufacturer_code=0x100, function=130)
    c = j.AddressClaimer(ours, GATEWAY)
    c.start(0.0)
    step = c.on_frame(*_claim(HIGHER, GATEWAY), 0.1)
    assert step.frames == [j.Frame(0x18EEFFFE, ours.to_bytes())]
    assert [e.kind for e in step.events] == ["lost", "cannot_claim"]
    assert c.state is j.ClaimState.CANNOT_CLAIM and c.address == j.NULL_ADDRESS
    assert not c.address_usable(10.0)
    # asked for its claim, it answers Cannot Claim
    assert c.on_frame(0x18EAFF31, b"\x00\xee\x00", 0.2).frames == [
        j.Frame(0x18EEFFFE, ours.to_bytes())]


def test_no_free_address_in_the_range_cannot_claim():
    c = j.AddressClaimer(OURS, 0x80, address_range=range(0x80, 0x82))
    c.start(0.0)
    c.on_frame(*_claim(LOWER, 0x81), 0.01)
    step = c.on_frame(*_claim(HIGHER, 0x80), 0.02)
    assert [e.kind for e in step.events] == ["lost", "cannot_claim"]
    assert step.frames[0].frame_id == 0x18EEFFFE


def test_contested_by_a_lower_priority_name_defends():
    c = j.AddressClaimer(OURS, GATEWAY)
    c.start(0.0)
    step = c.on_frame(*_claim(LOWER, GATEWAY), 0.1)
    assert step.frames == [j.Frame(0x18EEFF80, OURS.to_bytes())]
    assert [(e.kind, e.other) for e in step.events] == [("defended", LOWER)]
    assert c.address == GATEWAY and c.address_usable(0.25)  # the wait is not restarted


def test_address_lost_mid_run():
    c = j.AddressClaimer(OURS, GATEWAY)
    c.start(0.0)
    assert c.address_usable(5.0)
    c.on_frame(*_claim(HIGHER, GATEWAY), 5.0)
    assert c.address == 0x81 and not c.address_usable(5.2) and c.address_usable(5.25)
    assert [e.kind for e in c.events] == ["claimed", "lost", "claimed"]


@pytest.mark.parametrize("fid, data, answers", [
    (0x18EAFF31, b"\x00\xee\x00", True),    # to global
    (0x18EA8031, b"\x00\xee\x00", True),    # to us
    (0x18EA8131, b"\x00\xee\x00", False),   # to someone else
    (0x18EAFF31, b"\xca\xfe\x00", False),   # for DM1
    (0x18EAFF31, b"\x00\xee", False),       # too short
])
def test_request_for_address_claimed(fid, data, answers):
    c = j.AddressClaimer(OURS, GATEWAY)
    assert c.on_frame(fid, data, 0.0) == ([], [])  # not started: silent
    c.start(0.0)
    step = c.on_frame(fid, data, 0.5)
    assert step.frames == ([j.Frame(0x18EEFF80, OURS.to_bytes())] if answers else [])
    assert j.request(j.PGN_ADDRESS_CLAIMED, 0x31) == j.Frame(0x18EAFF31, b"\x00\xee\x00")


def test_a_request_to_us_for_a_pgn_we_do_not_serve_is_nacked():
    """J1939-21: a request to this address for a PGN the node does not answer on demand
    (65242, software identification) gets an Acknowledgement with control byte 1 (NACK),
    sent to the global address with the requester in byte 5 and the PGN in bytes 6-8;
    a global request gets nothing, nor one during the claim's 250 ms or to another."""
    c = j.AddressClaimer(OURS, GATEWAY)
    c.start(0.0)
    asked = (0x18EA8031, b"\xda\xfe\x00")  # from 0x31 to 0x80: PGN 0xFEDA
    assert c.on_frame(*asked, 0.1) == ([], [])  # the claim's wait: nothing but claims
    step = c.on_frame(*asked, 0.5)
    assert step.frames == [j.Frame(0x18E8FF80, bytes.fromhex("01ffffff31dafe00"))]
    assert step.frames[0] == j.acknowledgement(j.AckControl.NACK, 0xFEDA, 0x80, 0x31)
    assert j.parse_id(0x18E8FF80).pgn == j.PGN_ACKNOWLEDGEMENT == 59392
    assert c.on_frame(0x18EAFF31, b"\xda\xfe\x00", 0.5) == ([], [])  # global: no NACK
    assert c.on_frame(0x18EA8131, b"\xda\xfe\x00", 0.5) == ([], [])  # to another node
    assert c.on_frame(0x18EA8080, b"\xda\xfe\x00", 0.5) == ([], [])  # our own echo


# --- Auxiliary Valve Command -----------------------------------------------------------

@pytest.mark.parametrize("command, kw, hexbytes", [
    (1.0, {}, "fafd3100faffffff"),                # full extend: 250, 64000 = 0xFA00
    (-1.0, {}, "fafd3200faffffff"),               # full retract
    (1.5, {}, "fafd3100faffffff"),                # clamped
    (-7.0, {}, "fafd3200faffffff"),
    (0.5, {}, "7dfd31007dffffff"),                # 125, 32000 = 0x7D00
    (None, {}, "00fd300000ffffff"),               # null: neutral, blocked, flow 0
    (0.0, {}, "00fd300000ffffff"),
    (math.nan, {}, "00fd300000ffffff"),
    (0.7, {"stop": True}, "00fd300000ffffff"),    # stop: blocked
    (0.5, {"fail_safe": j.FailSafeMode.FLOAT}, "7dfd71007dffffff"),
    (-0.5, {"extended": False}, "7dfc32ffffffffff"),
])
def test_avc_bytes(command, kw, hexbytes):
    assert j.encode_avc(command, **kw).hex() == hexbytes


@pytest.mark.parametrize("c", np.linspace(-1.2, 1.2, 97))
def test_avc_round_trip(c):
    d = j.decode_avc(j.encode_avc(c, j.FailSafeMode.FLOAT))
    assert d.command_fraction == pytest.approx(max(-1, min(1, c)), abs=1e-5)
    assert d.fail_safe is j.FailSafeMode.FLOAT
    std = j.decode_avc(j.encode_avc(c, extended=False))
    assert std.resolution is j.ResolutionMode.STANDARD
    assert std.command_fraction == pytest.approx(max(-1, min(1, c)), abs=0.0021)


def test_avc_decode_edges():
    d = j.decode_avc(bytes.fromhex("fffc30ffffffffff"))  # flow not available
    assert d.port_flow_percent is None and d.command_fraction == 0.0
    d = j.decode_avc(bytes.fromhex("64fd3300ffffffff"))  # float; extended not available
    assert d.state is j.AuxValveState.FLOAT and d.port_flow_percent == 40.0
    assert d.command_fraction == 0.0
    assert j.decode_avc(bytes.fromhex("00fd3a000000ffff")).state is j.AuxValveState.NOT_AVAILABLE
    with pytest.raises(ValueError):
        j.decode_avc(bytes(7))


# --- Auxiliary Valve Estimated Flow ----------------------------------------------------

@pytest.mark.parametrize("flow, kw, hexbytes", [
    (0.5, {}, "af4b311fffffffff"),    # extend 50 %: +50 % out of A (175), -50 % back (75)
    (-1.0, {}, "19e1321fffffffff"),   # retract full: -100 (25) and +100 (225)
    (0.0, {}, "7d7d301fffffffff"),    # blocked: 0 (125) and 0
    (9.0, {}, "fa00311fffffffff"),    # clamped at 125 %
    (0.3, {"state": j.AuxValveState.FLOAT}, "7d7d331fffffffff"),
    (0.2, {"fail_safe": j.FailSafeMode.FLOAT, "limit": j.LimitStatus.LIMITED_HIGH},
     "9169715fffffffff"),
])
def test_avef_bytes(flow, kw, hexbytes):
    assert j.encode_avef(flow, **kw).hex() == hexbytes


@pytest.mark.parametrize("f", np.linspace(-1.0, 1.0, 41))
def test_avef_round_trip(f):
    d = j.decode_avef(j.encode_avef(f, j.FailSafeMode.FLOAT, limit=j.LimitStatus.LIMITED_LOW))
    assert d.flow_fraction == pytest.approx(f, abs=0.005)
    assert d.extend_flow_percent == pytest.approx(100 * f, abs=0.5)
    assert d.retract_flow_percent == pytest.approx(-100 * f, abs=0.5)
    assert (d.fail_safe, d.limit) == (j.FailSafeMode.FLOAT, j.LimitStatus.LIMITED_LOW)


def test_avef_decode_edges():
    d = j.decode_avef(b"\xff" * 8)
    assert d.extend_flow_percent is None and d.retract_flow_percent is None
    assert (d.state, d.limit, d.flow_fraction) == (j.AuxValveState.NOT_AVAILABLE,
                                                   j.LimitStatus.NOT_AVAILABLE, 0.0)
    assert j.decode_avef(bytes.fromhex("7d7d3e9fffffffff")).state is j.AuxValveState.ERROR
    assert j.decode_avef(bytes.fromhex("7d7d3e9fffffffff")).limit is j.LimitStatus.NOT_AVAILABLE
    with pytest.raises(ValueError):
        j.decode_avef(bytes(9))


# --- DM1 -------------------------------------------------------------------------------

def test_dm1_bytes_by_hand():
    assert j.encode_dm1(j.Lamps()).hex() == "00ff00000000ffff"  # no active fault
    assert j.decode_dm1(bytes.fromhex("00ff00000000ffff")).dtcs == ()
    lamps = j.Lamps(amber_warning=j.Lamp.ON)
    data = j.encode_dm1(lamps, [j.Dtc(spn=0x12345, fmi=7, occurrences=3)])
    # SPN 0x12345: 0x45, 0x23, then its 3 high bits (1) over the FMI: 0x20 | 7
    assert data.hex() == "04ff45232703ffff"
    assert j.decode_dm1(data) == j.Dm1(lamps, (j.Dtc(0x12345, 7, 3),))
    red = j.Lamps(malfunction=j.Lamp.ON, red_stop=j.Lamp.ON, protect=j.Lamp.NOT_AVAILABLE,
                  flash=0x00)
    assert red.to_bytes().hex() == "5300"
    assert j.Lamps.from_bytes(red.to_bytes()) == red


@settings(max_examples=200, deadline=None)
@given(dtcs=st.lists(st.builds(j.Dtc, st.integers(1, (1 << 19) - 1), st.integers(0, 31),
                               st.integers(0, 126)), min_size=1, max_size=5),
       lamp=st.sampled_from(list(j.Lamp)))
def test_dm1_round_trips_single_frame_and_multi_dtc_payload(dtcs, lamp):
    lamps = j.Lamps(red_stop=lamp)
    data = j.encode_dm1(lamps, dtcs)
    assert len(data) == (8 if len(dtcs) == 1 else 2 + 4 * len(dtcs))  # more: BAM payload
    assert j.decode_dm1(data) == j.Dm1(lamps, tuple(dtcs))


def test_dtc_ranges():
    with pytest.raises(ValueError):
        j.Dtc(spn=1 << 19, fmi=0)
    with pytest.raises(ValueError):
        j.Dtc(spn=1, fmi=32)
    with pytest.raises(ValueError):
        j.decode_dm1(bytes(5))


# --- The DBC ---------------------------------------------------------------------------

EXPECTED = {"AVC0": (j.avc_pgn(0), GATEWAY, 3, 10), "AVEF0": (j.avef_pgn(0), VALVE, 3, 10),
            "DM1": (j.PGN_DM1, VALVE, 6, 1000), "BoomAngle": (0xFF40, ANGLE, 3, 10),
            "BoomPressures": (0xFF41, PRESSURE, 3, 10),
            "EmulatorClock": (0xFF30, VALVE, 6, None)}  # the emulator's, not periodic


def test_dbc_loads_as_j1939(db):
    assert db.dbc.attributes["ProtocolType"].value == "J1939"
    assert {m.name for m in db.messages} == set(EXPECTED)
    addresses = {n.name: n.dbc.attributes["NmStationAddress"].value for n in db.nodes}
    for m in db.messages:
        pgn, sa, prio, cycle_ms = EXPECTED[m.name]
        assert m.protocol == "j1939" and m.is_extended_frame and m.length == 8
        assert j.parse_id(m.frame_id) == (prio, pgn, sa, 255)
        assert addresses[m.senders[0]] == sa
        assert m.cycle_time == cycle_ms
        assert cycle_time_s(m) == (cycle_ms / 1e3 if cycle_ms else None)
    for name in ("BoomAngle", "BoomPressures"):
        assert db.get_message_by_name(name).frame_id >> 8 & 0xFFFF in j.PROPRIETARY_B
    signals = [s.name for m in db.messages for s in m.signals]
    assert len(signals) == len(set(signals))
    assert db.get_message_by_name("AVC0").get_signal_by_name("AVC_PortFlow").spn == 1907
    # the loop's frames fit 250 kbit/s with room to spare
    load = planned_load([PlannedMessage(m.name, m.frame_id, True, 8, cycle_time_s(m))
                         for m in db.messages if cycle_time_s(m)], 250_000)
    assert load.fits and load.load < 0.3


COMMANDS = sorted({*np.round(np.linspace(-1.25, 1.25, 251), 4), 0.123456, -0.98765, 1e-3})


@pytest.mark.parametrize("extended", [True, False])
def test_dbc_avc_encodes_as_the_codec_byte_for_byte(db, extended):
    m = db.get_message_by_name("AVC0")
    for c in COMMANDS:
        for fs in (j.FailSafeMode.BLOCK, j.FailSafeMode.FLOAT):
            cc = max(-1.0, min(1.0, c))
            percent = 100 * abs(cc)
            moves = round(percent / (0.0015625 if extended else 0.4)) > 0  # else blocked
            signals = {"AVC_PortFlow": percent if moves else 0,
                       "AVC_ResolutionMode": int(extended),
                       "AVC_ValveState": (1 if cc > 0 else 2) if moves else 0,
                       "AVC_FailSafeMode": int(fs),
                       "AVC_PortFlowExt": (percent if moves else 0) if extended
                       else 0xFFFF * 0.0015625}
            mine = j.encode_avc(c, fs, extended=extended)
            assert m.encode(signals, padding=True, strict=False) == mine, c
            got = m.decode(mine, decode_choices=False)
            d = j.decode_avc(mine)
            assert (got["AVC_ValveState"], got["AVC_FailSafeMode"]) == (d.state, d.fail_safe)
            flow = got["AVC_PortFlowExt"] if extended else got["AVC_PortFlow"]
            assert flow == pytest.approx(d.port_flow_percent, abs=1e-9)


def test_dbc_avef_and_dm1_agree_with_the_codec(db):
    avef = db.get_message_by_name("AVEF0")
    for f in COMMANDS:
        for limit in (j.LimitStatus.NOT_LIMITED, j.LimitStatus.LIMITED_HIGH):
            mine = j.encode_avef(f, j.FailSafeMode.FLOAT, limit=limit)
            d = j.decode_avef(mine)
            signals = {"AVEF_ExtendFlow": d.extend_flow_percent,
                       "AVEF_RetractFlow": d.retract_flow_percent,
                       "AVEF_ValveState": int(d.state), "AVEF_FailSafeMode": int(d.fail_safe),
                       "AVEF_LimitStatus": int(d.limit)}
            assert avef.encode(signals, padding=True) == mine, f
            ff = max(-1.25, min(1.25, f))
            assert avef.encode({**signals, "AVEF_ExtendFlow": 100 * ff,
                                "AVEF_RetractFlow": -100 * ff}, padding=True) == mine, f
            assert avef.decode(mine, decode_choices=False) == signals
    dm1 = db.get_message_by_name("DM1")
    for spn, fmi, oc in ((0x12345, 7, 3), ((1 << 19) - 1, 31, 126), (1907, 5, 1)):
        lamps = j.Lamps(amber_warning=j.Lamp.ON, red_stop=j.Lamp.ON)
        data = j.encode_dm1(lamps, [j.Dtc(spn, fmi, oc)])
        got = dm1.decode(data, decode_choices=False)
        assert got["DM1_SPN"] + got["DM1_SPN_High"] == spn
        assert (got["DM1_FMI"], got["DM1_OC"], got["DM1_CM"]) == (fmi, oc, 0)
        assert (got["DM1_AmberWarningLamp"], got["DM1_RedStopLamp"],
                got["DM1_MalfunctionLamp"]) == (1, 1, 0)
        assert dm1.encode(got, padding=True) == data


def test_dbc_sensor_frames_round_trip(db):
    angle = db.get_message_by_name("BoomAngle")
    values = {"JointAngle": 0.785398, "JointVelocity": -0.5, "BoomAngle_Counter": 9,
              "JointVelocityValid": 1}
    data = angle.encode(values, padding=True)
    assert data[7] >> 5 == 0b111  # unused bits sent as 1
    assert angle.decode(data, decode_choices=False) == pytest.approx(values)
    pressures = db.get_message_by_name("BoomPressures")
    values = {"CylinderPressureA": 12000, "CylinderPressureB": 3000, "SupplyPressure": 21000,
              "BoomPressures_Counter": 15}
    assert pressures.decode(pressures.encode(values, padding=True)) == values


def test_the_module_is_pure():
    tree = ast.parse((DBC_DIR / "j1939.py").read_text())
    imported = {a.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, ast.Import) for a in node.names}
    imported |= {(node.module or "").split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)}
    assert not imported & {"can", "time", "socket", "threading", "asyncio"}
