"""The gateway as a J1939 node (dbc/j1939_machine.profile.toml): the profile's [j1939]
table, frames matched by PGN and source address, the command as AVC, the address claim
at start and its loss mid-run, the valve's DM1."""

from __future__ import annotations

import itertools
import threading
import tomllib

import can
import numpy as np
import pytest

from gateway.codec import DiagnosticFrame, GatewayCodec, PlantClockFrame, ValveStatusFrame
from gateway.config import ConfigError, load_config
from gateway.node import GatewayNode, GatewayOptions
from gateway.profile import DBC_DIR, load_profile, profile_from_dict
from hydraulic_hil_dbc import j1939 as j
from hydraulic_hil_dbc.values import FAULT_BITS, CommandMode, ValveState

PROFILE = DBC_DIR / "j1939_machine.profile.toml"
_channels = itertools.count()
GATEWAY, VALVE, ANGLE, PRESSURE = 0x80, 0x30, 0x40, 0x41


@pytest.fixture(scope="module")
def profile():
    return load_profile(PROFILE)


def _data() -> dict:
    return tomllib.loads(PROFILE.read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("j1939"), r"\[j1939\]: missing: the DBC is a J1939 one"),
    (lambda d: d["j1939"].update(address=254), "address: must be a claimable address 0..253"),
    (lambda d: d["j1939"].update(address="0x80"), "address: must be a claimable address"),
    (lambda d: d["j1939"].update(valve=16), "valve: must be an auxiliary valve number 0..15"),
    (lambda d: d["j1939"].update(fail_safe="open"), "fail_safe: must be 'block' or 'float'"),
    (lambda d: d["j1939"].update(dm1="AVEF0"), "the DBC has no DM1 message 'AVEF0'"),
    (lambda d: d["j1939"].update(identity_number=1 << 21), "identity_number"),
    (lambda d: d["j1939"].update(arbitrary_address_capable=1), "must be true or false"),
    (lambda d: d["j1939"].update(colour="red"), "unknown key 'colour'"),
    (lambda d: d["inputs"]["valve_state"].update(following=["x"]),
     "following: must be an integer or a list of integers"),
])
def test_the_j1939_table_is_validated(edit, message):
    data = _data()
    edit(data)
    with pytest.raises(ConfigError, match=message) as err:
        profile_from_dict(data, PROFILE)
    assert str(err.value).startswith(str(PROFILE))


def test_a_j1939_table_on_another_bus_is_refused():
    data = tomllib.loads((DBC_DIR / "example_machine.profile.toml").read_text())
    data["j1939"] = _data()["j1939"]
    with pytest.raises(ConfigError, match="the DBC is not a J1939 one"):
        profile_from_dict(data, DBC_DIR / "example_machine.profile.toml")


def test_the_profile_names_the_gateway_and_the_valve(profile):
    spec = profile.j1939
    assert spec.address == GATEWAY and spec.valve == 0 and spec.dm1 == "DM1"
    assert spec.fail_safe is j.FailSafeMode.BLOCK and spec.name.arbitrary_address_capable
    assert spec.name.identity_number == 0x0CAFE and spec.name.industry_group == 5


def _frame(db, name, values, source=None, priority=None):
    msg = db.get_message_by_name(name)
    i = j.parse_id(msg.frame_id)
    fid = j.frame_id(i.pgn, i.source_address if source is None else source,
                     i.destination_address, i.priority if priority is None else priority)
    data = msg.encode({s.name: values.get(s.name, 0) for s in msg.signals}, strict=False)
    return fid, data


def test_frames_are_matched_by_pgn_and_source_not_by_the_id(profile):
    codec = GatewayCodec(profile.db, profile)
    db = profile.db
    fid, data = _frame(db, "BoomAngle", {"JointAngle": 0.25, "JointVelocity": -0.5,
                                         "JointVelocityValid": 1, "BoomAngle_Counter": 7},
                       priority=6)  # another priority: the same message
    canonical = codec.canonical_id(fid, True)
    assert canonical == db.get_message_by_name("BoomAngle").frame_id != fid
    enc = codec.decode(canonical, data)
    assert (enc.counter, enc.angle_rad, enc.velocity_rad_s) == (7, 0.25, -0.5)
    assert codec.canonical_id(j.frame_id(0xFF40, 0x42), True) is None  # another source
    assert codec.canonical_id(0x101, False) is None  # 11-bit frames are not the machine's
    fid, data = _frame(db, "BoomPressures", {"CylinderPressureA": 12000, "CylinderPressureB": 8000,
                                             "SupplyPressure": 21000, "BoomPressures_Counter": 7})
    prs = codec.decode(codec.canonical_id(fid, True), data)
    assert (prs.pressure_a_pa, prs.pressure_b_pa, prs.pressure_supply_pa) == (12e6, 8e6, 21e6)


def test_the_valves_avef_dm1_and_the_emulators_clock_decode(profile):
    codec = GatewayCodec(profile.db, profile)
    ids = {m.name: m.frame_id for m in profile.db.messages}
    status = codec.decode(ids["AVEF0"], j.encode_avef(-0.4))
    assert isinstance(status, ValveStatusFrame) and status.state == ValveState.FOLLOWING
    assert status.spool_position_v == pytest.approx(-4.0)
    blocked = codec.decode(ids["AVEF0"], j.encode_avef(0.0))
    assert blocked.state == ValveState.FOLLOWING and blocked.spool_position_v == 0.0
    error = codec.decode(ids["AVEF0"], j.encode_avef(0.0, state=j.AuxValveState.ERROR))
    assert error.state == ValveState.FAULT
    assert codec.decode(ids["EmulatorClock"], b"\x01" + b"\xff" * 7) == PlantClockFrame(True)
    assert codec.decode(ids["EmulatorClock"], b"\xfe" + b"\xff" * 7) == PlantClockFrame(False)
    dm1 = j.encode_dm1(j.Lamps(amber_warning=j.Lamp.ON), [j.Dtc(1907, 7, 2)])
    assert codec.decode(ids["DM1"], dm1) == DiagnosticFrame(((1907, 7, 2),))
    assert codec.decode(ids["DM1"], j.encode_dm1(j.Lamps())) == DiagnosticFrame(())


@pytest.mark.parametrize("command_v, mode, state, flow_percent", [
    (3.3333, CommandMode.CONTROL, j.AuxValveState.EXTEND, 21333 * 0.0015625),
    (-10.0, CommandMode.CONTROL, j.AuxValveState.RETRACT, 100.0),
    (-12.0, CommandMode.CONTROL, j.AuxValveState.RETRACT, 100.0),  # saturated at full flow
    (2.0, CommandMode.NULL, j.AuxValveState.BLOCKED, 0.0),  # null: neutral, whatever u
    (2.0, CommandMode.STOP, j.AuxValveState.BLOCKED, 0.0),
])
def test_the_command_goes_out_as_avc(profile, command_v, mode, state, flow_percent):
    codec = GatewayCodec(profile.db, profile)
    data = codec.encode_command(0, mode, command_v, 0)
    avc = j.decode_avc(data)
    assert avc.state is state and avc.fail_safe is j.FailSafeMode.BLOCK
    assert avc.port_flow_percent == pytest.approx(flow_percent, abs=1e-9)
    own = codec.decode_own(codec.command.frame_id, data)  # as `gateway monitor` reads it
    sent = codec.command_as_sent(command_v) if mode == CommandMode.CONTROL else 0.0
    assert own.command_v == pytest.approx(sent, abs=1e-12)
    assert codec.command_id(0x81) == j.frame_id(j.avc_pgn(0), 0x81, priority=3)


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


@pytest.fixture
def rig(profile):
    """A J1939 gateway node on a virtual bus with a sniffer, in simulated time."""
    channel = f"j1939-rig-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    clock = Clock()
    node = GatewayNode(bus, GatewayCodec(profile.db, profile), load_config(),
                       GatewayOptions(timeout_cycles=5, recover_cycles=5), clock=clock)
    yield node, sniffer, clock, profile.db
    bus.shutdown()
    sniffer.shutdown()


def _sent(sniffer):
    out = []
    while (m := sniffer.recv(timeout=0)) is not None:
        out.append(m)
    return out


def _msg(fid, data, t):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=True, timestamp=t)


def _sample(node, db, clock, k):
    angle = 0.1 + 1e-4 * k  # a boom that moves: a sensor stuck is a fault of its own
    for name, values in (("BoomAngle", {"JointAngle": angle, "BoomAngle_Counter": k & 15}),
                         ("BoomPressures", {"CylinderPressureA": 4000, "CylinderPressureB": 3000,
                                            "SupplyPressure": 21000,
                                            "BoomPressures_Counter": k & 15})):
        node.on_message(_msg(*_frame(db, name, values), clock.t))
    avef = db.get_message_by_name("AVEF0").frame_id  # a valve that follows the command
    node.on_message(_msg(avef, j.encode_avef(node.cycle.last_command_v / 10.0), clock.t))
    node.check_health(clock.t)


def test_the_claim_comes_first_and_nothing_else_for_250_ms(profile):
    """Over python-can's virtual bus, in real time: the gateway's first frame is its
    Address Claimed, from its preferred address with its NAME; after the 250 ms of
    J1939-81 its Request for Address Claimed, to everyone; nothing in between."""
    channel = "j1939-claim-start"
    bus = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    node = GatewayNode(bus, GatewayCodec(profile.db, profile), load_config(),
                       GatewayOptions(duration_s=10.0))
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    first = sniffer.recv(timeout=5)
    second = sniffer.recv(timeout=5)
    stop.set()
    thread.join(timeout=5)
    bus.shutdown()
    sniffer.shutdown()
    assert first.is_extended_id and j.parse_id(first.arbitration_id) == (
        6, j.PGN_ADDRESS_CLAIMED, GATEWAY, j.GLOBAL_ADDRESS)
    assert j.Name.from_bytes(bytes(first.data)) == profile.j1939.name
    assert j.parse_id(second.arbitration_id)[1:] == (j.PGN_REQUEST, GATEWAY, j.GLOBAL_ADDRESS)
    assert int.from_bytes(bytes(second.data[:3]), "little") == j.PGN_ADDRESS_CLAIMED
    assert second.timestamp - first.timestamp >= j.CLAIM_WAIT_S - 1e-3


def test_an_address_lost_mid_run_is_claimed_anew_and_the_valve_waits(rig):
    """A node of higher priority (a lower NAME) claims the gateway's address mid-run:
    the gateway claims the next free address, sends no command for 250 ms (a lost
    valve: safe state), then commands from the new address and recovers."""
    node, sniffer, clock, db = rig
    node.j1939.start(clock.t - 1.0)  # claimed a second ago: usable
    for k in range(10):
        _sample(node, db, clock, k)
        clock.t += 0.01
    cmds = [m for m in _sent(sniffer) if j.parse_id(m.arbitration_id).pgn == j.avc_pgn(0)]
    assert len(cmds) == 10 and {j.parse_id(m.arbitration_id).source_address for m in cmds} == {
        GATEWAY}
    rival = j.Name(identity_number=1, manufacturer_code=1)
    assert rival < profile_name(node)
    claim = j.address_claimed(rival, GATEWAY)
    node.on_message(_msg(claim.frame_id, claim.data, clock.t))
    answer = _sent(sniffer)
    assert [(j.parse_id(m.arbitration_id).pgn, j.parse_id(m.arbitration_id).source_address)
            for m in answer] == [(j.PGN_ADDRESS_CLAIMED, 0x81)]
    assert node.counts["address_lost_events"] == 1
    for k in range(10, 60):  # 0.5 s: 250 ms without an address, then back in control
        _sample(node, db, clock, k)
        clock.t += 0.01
    sent = [m for m in _sent(sniffer) if j.parse_id(m.arbitration_id).pgn == j.avc_pgn(0)]
    assert sent and {j.parse_id(m.arbitration_id).source_address for m in sent} == {0x81}
    assert 20 <= node.counts["commands_held_no_address"] <= 26
    assert sent[0].timestamp >= clock.t - 0.5 + j.CLAIM_WAIT_S - 0.02
    loop = node.report(0.0)["loop"]
    assert (loop["safe_state_entries"], loop["valve_lost_events"]) == (1, 1), loop["first_events_s"]
    assert node.supervisor.mode == 1  # GatewayMode.RUN: recovered
    events = node.report(0.0)["j1939"]["events"]
    assert [e["kind"] for e in events] == ["claimed", "lost", "claimed"]
    assert events[1]["other_name"] == f"0x{rival.value:016X}" and events[2]["address"] == 0x81


def profile_name(node):
    return node.j1939.spec.name


def test_a_lower_priority_claim_is_defended(rig):
    node, sniffer, clock, db = rig
    node.j1939.start(clock.t - 1.0)
    _sent(sniffer)
    weaker = j.Name(identity_number=0x1FFFFF, manufacturer_code=0x7FF, function=0xFF,
                    industry_group=7, arbitrary_address_capable=True)
    assert profile_name(node) < weaker
    claim = j.address_claimed(weaker, GATEWAY)
    node.on_message(_msg(claim.frame_id, claim.data, clock.t))
    answer = _sent(sniffer)
    assert len(answer) == 1 and j.parse_id(answer[0].arbitration_id).source_address == GATEWAY
    assert j.Name.from_bytes(bytes(answer[0].data)) == profile_name(node)
    assert node.counts["address_lost_events"] == 0 and node.j1939.usable(clock.t)


def test_a_request_for_address_claimed_is_answered(rig):
    node, sniffer, clock, db = rig
    node.j1939.start(clock.t - 1.0)
    _sent(sniffer)
    req = j.request(j.PGN_ADDRESS_CLAIMED, VALVE)
    node.on_message(_msg(req.frame_id, req.data, clock.t))
    answer = _sent(sniffer)
    assert [j.parse_id(m.arbitration_id)[1:3] for m in answer] == [(j.PGN_ADDRESS_CLAIMED,
                                                                     GATEWAY)]


def test_no_address_left_stops_the_loop(profile):
    data = _data()
    data["j1939"]["arbitrary_address_capable"] = False
    p = profile_from_dict(data, PROFILE)
    bus = can.Bus(interface="virtual", channel="j1939-cannot")
    node = GatewayNode(bus, GatewayCodec(p.db, p), load_config(), GatewayOptions(),
                       clock=Clock())
    node.j1939.start(99.0)
    claim = j.address_claimed(j.Name(identity_number=1), GATEWAY)
    node.on_message(_msg(claim.frame_id, claim.data, 100.0))
    bus.shutdown()
    assert node.error.startswith("J1939: the gateway's address was taken")
    assert node.j1939.address == j.NULL_ADDRESS


def test_an_active_trouble_code_is_a_valve_fault(rig):
    """The valve's DM1 with an active DTC: a valve fault (safe state) while it lasts,
    its SPN and FMI in the report; a DM1 without one clears it."""
    node, sniffer, clock, db = rig
    node.j1939.start(clock.t - 1.0)
    for k in range(10):
        _sample(node, db, clock, k)
        clock.t += 0.01
    assert node.supervisor.mode == 1
    dm1_id = db.get_message_by_name("DM1").frame_id
    node.on_message(_msg(dm1_id, j.encode_dm1(j.Lamps(amber_warning=j.Lamp.ON),
                                             [j.Dtc(1907, 7, 1)]), clock.t))
    assert node._conditions & FAULT_BITS.VALVE_NOT_FOLLOWING
    _sample(node, db, clock, 10)
    assert node.supervisor.mode != 1 and node.counts["valve_dtc_events"] == 1
    node.on_message(_msg(dm1_id, j.encode_dm1(j.Lamps()), clock.t))
    for k in range(11, 30):
        clock.t += 0.01
        _sample(node, db, clock, k)
    assert node.supervisor.mode == 1
    rep = node.report(0.0)
    assert rep["j1939"]["valve_dtcs"] == [{"spn": 1907, "fmi": 7, "first_t": pytest.approx(100.1),
                                           "occurrences": 1}]
    assert rep["j1939"]["active_dtcs"] == [] and rep["loop"]["valve_dtc_events"] == 1


# -- the closed loop on the emulated J1939 machine, wire time on -------------------------

def j1939_loop(duration_s, faults=(), sensing="dbc", bitrate=250_000, plant_timeout_s=1.0):
    """The gateway on the J1939 profile and the emulator on the J1939 DBC (its three
    devices), in lockstep over python-can's virtual bus, the emulator's side behind the
    wire model at ``bitrate``; the gateway's report and the emulator."""
    from plant_emulator.bus import WireTimeBus
    from plant_emulator.faults import Scenario
    from plant_emulator.node import start_in_thread

    profile = load_profile(PROFILE)
    channel = f"j1939-loop-{next(_channels)}"
    plant_bus = WireTimeBus(can.Bus(interface="virtual", channel=channel), bitrate)
    bus = can.Bus(interface="virtual", channel=channel)
    thread, stop, emulator = start_in_thread(plant_bus, mode="lockstep",
                                             duration_s=duration_s + 1.0, sensing=sensing,
                                             dbc=str(profile.dbc), faults=Scenario(tuple(faults)),
                                             lockstep_timeout_s=plant_timeout_s)
    node = GatewayNode(bus, GatewayCodec(profile.db, profile), load_config(),
                       GatewayOptions(duration_s=duration_s))
    try:
        report = node.run(threading.Event())
    finally:
        stop.set()
        thread.join(timeout=10)
        bus.shutdown()
        plant_bus.shutdown()
    return report, emulator, plant_bus.stats


def test_closed_loop_at_250_kbit_s_and_10_ms_tracks_as_simulate():
    """issue 14's figure: within 1.5 x of ``simulate`` at the same period and sensing
    (benchmarks/bench_j1939.py measures it over seeds: 1.004 here)."""
    from dataclasses import replace

    from gateway.simulate import simulate
    from plant_emulator.sensors import make_plant

    rep, emulator, wire = j1939_loop(5.0)
    loop = rep["loop"]
    assert rep["plant_clock"] == "lockstep" and loop["cycles"] == 500
    assert loop["safe_state_entries"] == loop["unknown_frames"] == loop["valve_faults"] == 0
    assert rep["j1939"]["address"] == GATEWAY and rep["j1939"]["state"] == "claimed"
    assert set(rep["j1939"]["peers"]) == {"0x30", "0x40", "0x41"}  # they answered
    assert emulator.stats.missed_periods == 0
    assert wire.frames_own > 3 * 500 and wire.queue_full == 0
    cfg = load_config()
    sim = simulate(replace(cfg, loop=replace(cfg.loop, period_s=0.01)), "diarc",
                   make_plant("dbc", 0), 5.0, "dbc")
    e_sim = float(np.nanmax(np.abs(sim.error_rad)))
    assert rep["tracking"]["max_abs_error_rad"] <= 1.5 * e_sim


def test_fault_table_on_j1939_stuck_spool_is_a_dm1_fault():
    """The valve's spool sticks at 2 s, mid-move: its AVEF says ERROR and its DM1 SPN
    1907 FMI 7; the gateway goes safe and reports the code."""
    from plant_emulator.faults import Fault

    rep, _, _ = j1939_loop(3.0, [Fault("stuck_spool", start_s=2.0, end_s=2.5, value=0.0)])
    loop = rep["loop"]
    assert loop["valve_dtc_events"] >= 1 and loop["safe_state_entries"] >= 1
    assert {(d["spn"], d["fmi"]) for d in rep["j1939"]["valve_dtcs"]} >= {(1907, 7)}
    assert loop["first_events_s"]["valve_dtc"] == pytest.approx(2.0, abs=0.03)  # sample time


def test_fault_table_on_j1939_commands_ignored_time_the_valve_out():
    """The valve stops taking the gateway's AVC mid-move (as if they stopped coming):
    after its command timeout (10 periods) it blocks, its fail-safe, and says so in DM1
    (SPN 1907 FMI 9); the gateway sees the valve fault. (In lockstep each period
    without a command waits the emulator's lockstep timeout: 0.2 s here.)"""
    from plant_emulator.faults import Fault

    rep, emulator, _ = j1939_loop(2.5, [Fault("ignore_commands", start_s=2.0, end_s=2.15)],
                                  plant_timeout_s=0.2)
    assert {(d["spn"], d["fmi"]) for d in rep["j1939"]["valve_dtcs"]} >= {(1907, 9)}
    assert rep["loop"]["valve_dtc_events"] >= 1 and rep["loop"]["safe_state_entries"] >= 1
    assert emulator.stats.null_entries >= 1


def test_fault_table_on_j1939_address_lost_mid_run():
    """A node with NAME 0 claims the gateway's address at 2 s: the gateway moves to the
    next free address (0x81), its valve waits 250 ms without commands (a safe state),
    the loop goes on from the new address."""
    from plant_emulator.faults import Fault

    rep, emulator, _ = j1939_loop(3.0, [Fault("address_claim", target="GATEWAY", start_s=2.0)])
    j = rep["j1939"]
    assert [e["kind"] for e in j["events"]] == ["claimed", "lost", "claimed"]
    assert j["address"] == 0x81 and j["events"][1]["other_name"] == "0x0000000000000000"
    loop = rep["loop"]
    assert loop["address_lost_events"] == 1 and loop["safe_state_entries"] >= 1
    assert loop["first_events_s"]["address_lost"] == pytest.approx(2.0, abs=0.03)
    assert loop["cycles"] >= 290 and rep["error"] is None  # (a sample may go by unanswered)


@pytest.mark.slow
def test_analyze_reads_a_j1939_log_through_the_machines_profile(tmp_path, capsys):
    """``gateway analyze --profile`` on the J1939 machine's log (29-bit IDs matched by
    PGN and source address, AVC commands that name no sample, no estimates or truth on
    the bus): every sample rebuilt, and the friction and gravity terms within 2 % of the
    emulator's plant. (Its inertia comes out some 15 % low, online and offline alike: at
    this machine's 10 ms period, not in the log's reading.)"""
    import json

    from gateway.cli import main
    from plant_emulator.params import load_params

    assert main(["demo", "--profile", str(PROFILE), "--mode", "lockstep", "--duration", "20",
                 "--out", str(tmp_path)]) == 0
    out = tmp_path / "a.json"
    assert main(["analyze", str(tmp_path / "traffic.blf"), "--profile", str(PROFILE),
                 "--json", str(out)]) == 0
    (run,) = json.loads(out.read_text())["logs"][0]["runs"]
    online = json.loads((tmp_path / "report.json").read_text())["loop"]["cycles"]
    assert run["samples"] == online == 2000
    c = run["counts"]
    assert c["samples_lost"] == c["incomplete_samples"] == c["unanswered_samples"] == 0
    truth = load_params("default").true_parameters()
    batch = {p["name"]: p["batch"] for p in run["parameters"]}
    for name in ("f", "Bf", "G0"):
        assert batch[name] == pytest.approx(truth[name], rel=0.02), name
    assert batch["inv_beta"] == pytest.approx(truth["inv_beta"], rel=0.05)
