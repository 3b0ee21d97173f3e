"""The plant emulator as a J1939 machine (dbc/j1939_machine.dbc): its frames byte for
byte, the three devices' address claims, AVC in, the command timeout, a stuck spool and
the address_claim fault; a lockstep emulator on python-can's virtual bus, stepped in
simulated time by calling ``send_samples()``, ``on_message()`` and ``advance()``."""

from __future__ import annotations

import itertools
import json

import can
import cantools
import pytest

from hydraulic_hil_dbc import j1939
from hydraulic_hil_dbc.values import ValveState
from hydraulic_hil_dbc.wire import frame_bits, message_bits
from plant_emulator.bus import arbitration_key
from plant_emulator.cli import main
from plant_emulator.codec import PlantCodec, load_dbc
from plant_emulator.faults import Fault, Scenario, check_address_claims
from plant_emulator.j1939_devices import device_name
from plant_emulator.node import (ASK_GATEWAY_AFTER_S, ASK_GATEWAY_EVERY_S, Emulator,
                                 EmulatorOptions)
from plant_emulator.params import ConfigError
from plant_emulator.sensors import make_plant

DBC = "dbc/j1939_machine.dbc"
GATEWAY = 0x80
AVC_ID = j1939.frame_id(j1939.PGN_AVC, GATEWAY, priority=3)
_channels = itertools.count()


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC, strict=True)


@pytest.fixture
def machine():
    """A lockstep J1939 emulator and a sniffer on one virtual bus."""
    channel = f"j1939-{next(_channels)}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    made = []

    def make(faults=(), null_after=10):
        e = Emulator(plant_bus, PlantCodec(load_dbc(DBC)), make_plant("dbc", 0),
                     EmulatorOptions(mode="lockstep", null_after_periods=null_after),
                     faults=Scenario(tuple(faults)), clock=lambda: 0.0)
        made.append(e)
        return e

    yield make, sniffer
    plant_bus.shutdown()
    sniffer.shutdown()


def frames(sniffer):
    return list(iter(lambda: sniffer.recv(timeout=0), None))


def avc(fraction, source=GATEWAY, priority=3, fail_safe=j1939.FailSafeMode.BLOCK):
    return can.Message(arbitration_id=j1939.frame_id(j1939.PGN_AVC, source, priority=priority),
                       data=j1939.encode_avc(fraction, fail_safe), is_extended_id=True)


def claim_msg(name, address):
    f = j1939.address_claimed(name, address)
    return can.Message(arbitration_id=f.frame_id, data=f.data, is_extended_id=True)


def keys(msgs):
    return [j1939.message_key(m.arbitration_id) for m in msgs]


def test_one_period_byte_for_byte(machine, db):
    make, sniffer = machine
    e = make()
    e.send_samples()  # sample 0: the claims, then clock, DM1, AVEF0, BoomAngle, BoomPressures
    sent = frames(sniffer)
    assert all(m.is_extended_id for m in sent)
    assert [hex(m.arbitration_id) for m in sent] == [
        "0x18eeff30", "0x18eeff40", "0x18eeff41",  # Address Claimed, to global, priority 6
        "0x18ff3030", "0x18feca30", "0xcfe1030", "0xcff4040", "0xcff4141"]
    clock, dm1, avef, angle, pressures = (bytes(m.data) for m in sent[3:])
    assert clock == b"\xff" * 8  # lockstep 1, every other bit 1
    assert dm1 == bytes.fromhex("00ff00000000ffff")  # lamps off, no DTC
    assert avef == bytes.fromhex("7d7d301fffffffff")  # blocked, flows 0 %, not limited
    r = e.plant.read()
    a = db.decode_message("BoomAngle", angle, decode_choices=False)
    assert a["JointAngle"] == pytest.approx(r.angle_rad, abs=1e-6)
    assert a["BoomAngle_Counter"] == 0 and a["JointVelocityValid"] == 1
    assert angle[7] >> 5 == 0b111  # unused bits 61-63 sent as 1
    p = db.decode_message("BoomPressures", pressures)
    assert p["CylinderPressureA"] == round(r.pressure_a_pa / 1000.0)
    assert p["CylinderPressureB"] == round(r.pressure_b_pa / 1000.0)
    assert p["SupplyPressure"] == round(e.plant.plant.supply_pressure_pa / 1000.0)
    assert pressures[6] >> 4 == 0xF and pressures[7] == 0xFF and p["BoomPressures_Counter"] == 0
    # Sample 1 after an AVC of +30 %: counters 1, the spool's flow in AVEF0.
    e.on_message(avc(0.3))
    assert e._u == pytest.approx(3.0) and e._state == ValveState.FOLLOWING
    e.advance()
    e.send_samples()
    sent = frames(sniffer)
    assert keys(sent) == [(0xFE10, 0x30), (0xFF40, 0x40), (0xFF41, 0x41)]  # no clock, no DM1
    flow = j1939.decode_avef(bytes(sent[0].data))
    spool_v = e._spool_v()
    assert flow.state is j1939.AuxValveState.EXTEND
    assert flow.extend_flow_percent == round(10.0 * spool_v)
    assert bytes(sent[0].data) == j1939.encode_avef(spool_v / 10.0)
    assert db.decode_message("BoomAngle", bytes(sent[1].data))["BoomAngle_Counter"] == 1
    assert db.decode_message("BoomPressures", bytes(sent[2].data))["BoomPressures_Counter"] == 1
    for k in range(2, 20):  # counters wrap at 16; the clock every tenth period
        e.on_message(avc(0.3))
        e.advance()
        e.send_samples()
        sent = frames(sniffer)
        assert ((0xFF30, 0x30) in keys(sent)) == (k % 10 == 0)
        assert e.codec.counter_of(sent[-2].arbitration_id, bytes(sent[-2].data)) == k & 15
    assert e.stats.commands == 19 and e.stats.late_commands == 0


def test_claims_at_boot_before_any_sample_and_a_request_answered(machine):
    make, sniffer = machine
    e = make()
    e.send_samples()
    sent = frames(sniffer)
    claims = [m for m in sent if j1939.parse_id(m.arbitration_id).pgn == j1939.PGN_ADDRESS_CLAIMED]
    assert sent[:3] == claims and len(claims) == 3
    assert [m.arbitration_id & 0xFF for m in claims] == [0x30, 0x40, 0x41]
    names = [j1939.Name.from_bytes(bytes(m.data)) for m in claims]
    assert len({n.identity_number for n in names}) == 3
    assert not any(n.arbitrary_address_capable for n in names)
    assert names == [device_name(r, a) for r, a in (("valve", 0x30), ("angle", 0x40),
                                                     ("pressure", 0x41))]
    # A global request: all three answer; one to 0x40: the angle sensor alone.
    req = j1939.request(j1939.PGN_ADDRESS_CLAIMED, GATEWAY)
    e.on_message(can.Message(arbitration_id=req.frame_id, data=req.data, is_extended_id=True))
    assert keys(frames(sniffer)) == [(j1939.PGN_ADDRESS_CLAIMED, a) for a in (0x30, 0x40, 0x41)]
    req = j1939.request(j1939.PGN_ADDRESS_CLAIMED, GATEWAY, 0x40)
    e.on_message(can.Message(arbitration_id=req.frame_id, data=req.data, is_extended_id=True))
    answer = frames(sniffer)
    assert keys(answer) == [(j1939.PGN_ADDRESS_CLAIMED, 0x40)]
    assert bytes(answer[0].data) == names[1].to_bytes()
    assert e.stats.as_dict()["j1939"]["address_lost"] == 0


def test_a_device_nacks_a_request_to_it_for_a_pgn_it_does_not_serve():
    """The emulator's devices are J1939-21 nodes as the gateway is (one claimer rule):
    the valve NACKs a request to it for software identification (65242); the sensors,
    not asked, say nothing; a global request for it gets no answer at all."""
    from plant_emulator.j1939_devices import J1939Devices

    devices = J1939Devices({"valve": ("VALVE", 0x30), "angle": ("ANGLE_SENSOR", 0x40)})
    devices.boot(0.0)
    asked = j1939.request(0xFEDA, GATEWAY, 0x30)
    frames, _ = devices.on_frame(asked.frame_id, asked.data, 1.0)
    assert frames == [j1939.Frame(0x18E8FF30, bytes.fromhex("01ffffff80dafe00"))]
    glob = j1939.request(0xFEDA, GATEWAY)
    assert devices.on_frame(glob.frame_id, glob.data, 1.0) == ([], [])


def test_lockstep_run_claims_before_it_waits_for_the_gateway(machine):
    make, sniffer = machine
    e = make()
    import threading

    stop = threading.Event()
    e.opt = EmulatorOptions(mode="lockstep", duration_s=0.0)
    e._recv = lambda timeout: stop.set()  # nobody on the bus: stop at the first wait
    e.run(stop)
    # The three claims, and no question yet (it asks after ASK_GATEWAY_AFTER_S).
    assert keys(frames(sniffer)) == [(j1939.PGN_ADDRESS_CLAIMED, a) for a in (0x30, 0x40, 0x41)]
    assert e.stats.periods == 0


def test_lockstep_finds_a_gateway_that_started_first(machine):
    """A gateway already past its claim (it asked for claims before the emulator listened)
    only answers the valve's request (asked from ASK_GATEWAY_AFTER_S on, every
    ASK_GATEWAY_EVERY_S): its claim is enough, and the first sample goes out
    ASK_GATEWAY_EVERY_S after it, without the gateway's own request. In simulated time:
    every wait returns at its timeout."""
    make, sniffer = machine
    e = make()
    import threading

    now = [0.0]
    e.clock = lambda: now[0]
    answer = j1939.address_claimed(j1939.Name.from_value(0x1234), GATEWAY)
    heard, answered = [], []

    def recv(timeout):
        sent = frames(sniffer)
        heard.extend(sent)
        now[0] += timeout
        if any(j1939.parse_id(m.arbitration_id).pgn == j1939.PGN_REQUEST for m in sent) \
                and now[0] > ASK_GATEWAY_AFTER_S + 2.5 and not answered:  # it answers late
            answered.append(now[0])
            return can.Message(arbitration_id=answer.frame_id, data=answer.data,
                               is_extended_id=True, timestamp=now[0])
        return None

    e._recv = recv
    stop = threading.Event()
    e.opt = EmulatorOptions(mode="lockstep")
    e._boot_j1939()
    e._wait_for_gateway(stop)
    asks = [m for m in heard if j1939.parse_id(m.arbitration_id).pgn == j1939.PGN_REQUEST]
    assert len(asks) == 4 and all(m.arbitration_id & 0xFF == 0x30 for m in asks)
    assert all(int.from_bytes(bytes(m.data[:3]), "little") == j1939.PGN_ADDRESS_CLAIMED
               for m in asks)
    assert answered[0] + ASK_GATEWAY_EVERY_S <= now[0] <= answered[0] + ASK_GATEWAY_EVERY_S + 1e-9
    assert e.stats.periods == 0


def test_a_contended_device_goes_silent(machine):
    make, sniffer = machine
    e = make()
    e.send_samples()
    frames(sniffer)
    ours = device_name("pressure", 0x41)
    weaker = j1939.Name.from_value(ours.value + 1)
    e.on_message(claim_msg(weaker, 0x41))  # a lower-priority NAME: defended
    defence = frames(sniffer)
    assert keys(defence) == [(j1939.PGN_ADDRESS_CLAIMED, 0x41)]
    assert bytes(defence[0].data) == ours.to_bytes()
    stronger = j1939.Name.from_value(ours.value - 1)
    e.on_message(claim_msg(stronger, 0x41))  # higher priority: lost, Cannot Claim
    cannot = frames(sniffer)
    assert [hex(m.arbitration_id) for m in cannot] == ["0x18eefffe"]
    assert bytes(cannot[0].data) == ours.to_bytes()
    e.on_message(avc(0.2))
    e.advance()
    e.send_samples()
    assert keys(frames(sniffer)) == [(0xFE10, 0x30), (0xFF40, 0x40)]  # no BoomPressures
    doc = e.stats.as_dict()["j1939"]
    assert doc["address_lost"] == 1 and doc["frames_silenced"] == 1
    assert [ev["kind"] for ev in doc["address_events"] if ev["node"] == "PRESSURE_SENSOR"] \
        == ["claimed", "defended", "lost", "cannot_claim"]


def test_avc_from_any_source_and_priority_drives_the_plant(machine):
    make, sniffer = machine
    e = make()
    e.send_samples()
    e.on_message(avc(-0.45, source=0x27, priority=6))
    assert e._u == pytest.approx(-4.5) and e._state == ValveState.FOLLOWING
    assert e._got_command_for_k and e.stats.commands == 1
    e.advance()
    e.send_samples()
    e.on_message(avc(None))  # a null command: blocked
    assert e._u == 0.0 and e._state == ValveState.NULL
    e.on_message(can.Message(arbitration_id=AVC_ID, data=b"\x00" * 7, is_extended_id=True))
    e.on_message(can.Message(arbitration_id=AVC_ID & 0x7FF, data=j1939.encode_avc(0.5),
                             is_extended_id=False))  # an 11-bit ID is no AVC
    assert e.stats.bad_frames == {"wrong_dlc": 1} and e.stats.commands == 2
    frames(sniffer)


def test_command_timeout_blocks_the_valve_with_dm1_fmi_9(machine):
    make, sniffer = machine
    e = make(null_after=3)
    e.send_samples()
    for _ in range(5):
        e.on_message(avc(0.5, fail_safe=j1939.FailSafeMode.BLOCK))
        e.advance()
        e.send_samples()
    frames(sniffer)
    for _ in range(3):  # three periods without a command: fail-safe
        e.advance()
        e.send_samples()
    sent = frames(sniffer)
    assert e._state == ValveState.NULL and e._u == 0.0 and e.stats.null_entries == 1
    dm1 = [m for m in sent if j1939.message_key(m.arbitration_id)[0] == j1939.PGN_DM1]
    assert len(dm1) == 1  # at once when the DTC came, not at its 1 s cycle
    d = j1939.decode_dm1(bytes(dm1[0].data))
    assert d.dtcs == (j1939.Dtc(1907, 9, 1),) and d.lamps.amber_warning is j1939.Lamp.ON
    avef = [j1939.decode_avef(bytes(m.data)) for m in sent
            if j1939.message_key(m.arbitration_id)[0] == j1939.PGN_AVEF]
    assert avef[-1].state is j1939.AuxValveState.BLOCKED and avef[-1].flow_fraction == 0.0
    e.advance()
    e.send_samples()  # still timed out: no DM1 until its cycle
    assert j1939.PGN_DM1 not in [k[0] for k in keys(frames(sniffer))]
    e.on_message(avc(0.5))  # commands again: the DTC goes, DM1 at once
    e.advance()
    e.send_samples()
    sent = frames(sniffer)
    dm1 = [m for m in sent if j1939.message_key(m.arbitration_id)[0] == j1939.PGN_DM1]
    assert len(dm1) == 1 and j1939.decode_dm1(bytes(dm1[0].data)).dtcs == ()
    avef = next(m for m in sent if j1939.message_key(m.arbitration_id)[0] == j1939.PGN_AVEF)
    assert j1939.decode_avef(bytes(avef.data)).state is j1939.AuxValveState.EXTEND


def test_stuck_spool_is_avef_error_and_dm1_fmi_7(machine):
    make, sniffer = machine
    e = make(faults=[Fault("stuck_spool", start_s=0.02, end_s=0.05, value=2.0)])
    for k in range(7):
        e.send_samples()
        sent = frames(sniffer)
        by_pgn = {j1939.message_key(m.arbitration_id)[0]: bytes(m.data) for m in sent}
        avef = j1939.decode_avef(by_pgn[j1939.PGN_AVEF])
        stuck = 2 <= k < 5
        assert (avef.state is j1939.AuxValveState.ERROR) == stuck
        if k in (2, 5):  # the DTC comes and goes: DM1 at once
            d = j1939.decode_dm1(by_pgn[j1939.PGN_DM1])
            assert d.dtcs == ((j1939.Dtc(1907, 7, 1),) if stuck else ())
            assert d.lamps.amber_warning is (j1939.Lamp.ON if stuck else j1939.Lamp.OFF)
        else:
            assert (j1939.PGN_DM1 in by_pgn) == (k == 0)
        e.on_message(avc(-0.2))
        e.advance()


def test_the_address_claim_fault_takes_the_gateways_address(machine, db):
    make, sniffer = machine
    e = make(faults=[Fault("address_claim", target="GATEWAY", start_s=0.02)])
    for k in range(5):
        e.send_samples()
        sent = frames(sniffer)
        taken = [m for m in sent if j1939.message_key(m.arbitration_id)
                 == (j1939.PGN_ADDRESS_CLAIMED, GATEWAY)]
        assert len(taken) == (k == 2)  # once, at its start
        if taken:
            assert taken[0].arbitration_id == 0x18EEFF80 and bytes(taken[0].data) == bytes(8)
            assert taken[0].is_extended_id and sent[0] is taken[0]  # before the sample
        e.on_message(avc(0.1))
        e.advance()
    assert e.stats.faults_injected == {} and e.faults.injected["address_claim:GATEWAY"] == 1
    assert e.stats.as_dict()["j1939"]["address_lost"] == 0  # not one of the emulator's


def test_the_address_claim_fault_on_the_valve_silences_it(machine):
    make, sniffer = machine
    e = make(faults=[Fault("address_claim", target="VALVE", start_s=0.01)])
    e.send_samples()
    frames(sniffer)
    e.advance()
    e.send_samples()
    sent = frames(sniffer)
    assert [hex(m.arbitration_id) for m in sent] == ["0x18eeff30", "0x18eefffe",
                                                     "0xcff4040", "0xcff4141"]
    e.on_message(avc(0.5))  # off the network: its commands are not taken
    assert e.stats.commands == 0 and e.stats.address_lost == 1


def test_address_claim_targets_are_checked_against_the_dbc(machine):
    make, _ = machine
    with pytest.raises(ConfigError, match="choose from GATEWAY, VALVE, ANGLE_SENSOR, "
                                          "PRESSURE_SENSOR"):
        make(faults=[Fault("address_claim", target="ENGINE")])
    with pytest.raises(ConfigError, match="needs a J1939 DBC"):
        check_address_claims(Scenario((Fault("address_claim", target="GATEWAY"),)), {})


def test_wire_time_counts_29_bit_frames(machine):
    """What WireTimeBus times a frame by (message_bits) takes the 29-bit ID: 131..160 bits
    for 8 bytes (67 + 64 before stuffing), and arbitrates it after an 11-bit one."""
    make, sniffer = machine
    e = make()
    e.send_samples()
    sent = frames(sniffer)
    for m in sent:
        bits = message_bits(m)
        assert bits == frame_bits(m.arbitration_id, bytes(m.data), is_extended=True)
        assert 131 <= bits <= 160
    angle = next(m for m in sent if m.arbitration_id == e.codec.encoder.frame_id)
    assert message_bits(angle) > frame_bits(0x101, bytes(angle.data))
    assert arbitration_key(angle) > arbitration_key(can.Message(arbitration_id=0x7FF))


def test_cli_says_j1939_and_runs(tmp_path, capsys):
    out = tmp_path / "stats.json"
    code = main(["run", "--dbc", DBC, "-i", "virtual", "-c", "cli-j1939", "--duration",
                 "0.05", "--stats-json", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "J1939 (VALVE 0x30, ANGLE_SENSOR 0x40, PRESSURE_SENSOR 0x41)" in err
    doc = json.loads(out.read_text())
    assert doc["periods"] == 5 and len(doc["j1939"]["address_events"]) == 3


def test_help_names_the_j1939_dbc(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "dbc/j1939_machine.dbc" in " ".join(capsys.readouterr().out.split())
