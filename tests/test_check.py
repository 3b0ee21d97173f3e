"""``gateway check``: the pre-flight verdicts on synthetic traffic, and the command on
the in-process virtual bus with the emulator (on vcan0 in tests/test_vcan.py)."""

import json
import threading

import can
import pytest

from gateway.check import LinkInfo, check_frames, table
from gateway.cli import main
from gateway.codec import load_dbc, protect
from hydraulic_hil_dbc.wire import frame_bits
from plant_emulator.faults import Fault, Scenario
from plant_emulator.node import start_in_thread

NEEDED = {"Encoder", "Pressures", "ValveStatus"}


def frames(db, seconds=1.0, skip=(), corrupt=None, jitter_s=0.0):
    """The plant's periodic frames as a bus would carry them, protected and time-stamped."""
    out = []
    for name in ("Encoder", "Pressures", "ValveStatus"):
        if name in skip:
            continue
        msg = db.get_message_by_name(name)
        period = msg.cycle_time / 1000.0
        values = {s.name: 0 for s in msg.signals}
        for k in range(int(seconds / period)):
            payload = bytearray(msg.encode(values, strict=False))
            data = bytearray(protect(msg.frame_id, payload, k))
            if corrupt == (name, k):
                data[0] ^= 0xFF
            t = k * period + (jitter_s if k % 2 else 0.0)
            out.append(can.Message(timestamp=t, arbitration_id=msg.frame_id, data=data,
                                   is_extended_id=False))
    return sorted(out, key=lambda m: m.timestamp)


def by_name(result):
    return {m.name: m for m in result.messages}


def test_healthy_traffic_passes_with_cycle_times_and_load():
    db = load_dbc()
    traffic = frames(db) + [can.Message(timestamp=0.5, arbitration_id=0x7FF, data=b"\x01",
                                        is_extended_id=False)]
    link = LinkInfo("can0", True, "can", 500_000, "ERROR-ACTIVE", 0, 0)
    result = check_frames(traffic, db, NEEDED, 1.0, link)
    assert result.ok, table(result)
    m = by_name(result)
    assert m["Encoder"].frames == 1000 and m["Encoder"].cycle_ms == pytest.approx(1.0)
    assert m["ValveStatus"].cycle_ms == pytest.approx(10.0)
    assert m["ValveCommand"].frames == 0 and m["ValveCommand"].ok  # not needed to arm
    assert result.unknown_ids == {0x7FF: 1}
    # 2000 8-byte frames, 100 of ValveStatus, one 1-byte unknown frame: 111 bits each
    # (56 the unknown one) before stuffing, at most 135 (65) with it; counted exactly.
    bits = sum(frame_bits(f.arbitration_id, bytes(f.data)) for f in traffic)
    assert 2100 * 111 + 56 < bits < 2100 * 135 + 65
    assert result.bus_load_percent == pytest.approx(100 * bits / 500_000)
    assert result.planned.fits and result.planned.load == pytest.approx(453_600 / 500_000)
    assert "PASS" in table(result)


@pytest.mark.parametrize("case, problem", [
    (dict(skip=("Pressures",)), "missing"),
    (dict(corrupt=("Encoder", 10)), "1 CRC errors"),
    (dict(jitter_s=0.0004), None),  # jitter alone: the mean cycle holds, it passes
])
def test_a_missing_or_broken_message_fails(case, problem):
    db = load_dbc()
    result = check_frames(frames(db, **case), db, NEEDED, 1.0)
    problems = [p for m in result.messages for p in m.problems]
    if problem is None:
        assert result.ok and by_name(result)["Encoder"].jitter_ms == pytest.approx(0.4)
    else:
        assert not result.ok and any(problem in p for p in problems), problems
        assert "FAIL" in table(result)


def test_counter_jumps_and_slow_cycle_fail():
    db = load_dbc()
    traffic = [m for m in frames(db) if not (m.arbitration_id == 0x101 and 100 <= m.timestamp * 1e3 < 103)]
    slow = [m for m in frames(db, seconds=2.0) if m.arbitration_id == 0x102]
    for i, m in enumerate(slow):
        m.timestamp = i * 1.2e-3  # 20 % slow
    traffic = [m for m in traffic if m.arbitration_id != 0x102] + slow
    result = check_frames(traffic, db, NEEDED, 1.0)
    m = by_name(result)
    assert m["Encoder"].counter_errors == 1 and not m["Encoder"].ok
    assert any("cycle 1.2 ms" in p for p in m["Pressures"].problems)
    lenient = by_name(check_frames(traffic, db, NEEDED, 1.0, cycle_tolerance=0.25))
    assert lenient["Pressures"].ok and not lenient["Encoder"].ok  # the counter still counts


def test_a_down_or_error_passive_link_fails():
    db = load_dbc()
    for link in (LinkInfo("can0", False, "can", 500_000, "STOPPED", 0, 0),
                 LinkInfo("can0", True, "can", 500_000, "ERROR-PASSIVE", 130, 0)):
        assert not check_frames(frames(db), db, NEEDED, 1.0, link).ok


@pytest.mark.parametrize("fault, rc", [(None, 0),
                                       (Fault("silence", "Pressures", 0.0), 1),
                                       (Fault("bad_crc", "Encoder", 0.0), 1)])
def test_check_command_against_the_emulator(tmp_path, fault, rc):
    channel = f"check-{rc}-{fault is None}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    scenario = Scenario((fault,)) if fault else None
    thread, stop, _ = start_in_thread(plant_bus, mode="realtime", duration_s=3.0,
                                      faults=scenario)
    out = tmp_path / "check.json"
    try:
        code = main(["check", "-i", "virtual", "-c", channel, "--duration", "1",
                     "--cycle-tolerance", "0.5", "--jitter-limit", "20", "--timeout-cycles",
                     "100", "--json", str(out)])  # a thread beside the check: rough 1 ms
    finally:
        stop.set()
        thread.join(timeout=5)
        plant_bus.shutdown()
    doc = json.loads(out.read_text())
    assert code == rc and doc["ok"] is (rc == 0)
    enc = next(m for m in doc["messages"] if m["name"] == "Encoder")
    assert doc["cycle_tolerance"] == 0.5
    if rc == 0:
        assert enc["cycle_ms"] == pytest.approx(1.0, rel=0.5)


def test_check_refuses_a_missing_interface_and_a_bad_tolerance(capsys):
    assert main(["check", "-i", "socketcan", "-c", "nosuchcan0", "--duration", "0.1"]) == 2
    assert "no such CAN interface" in capsys.readouterr().err
    for bad in ("0", "1.5", "nan"):
        assert main(["check", "-i", "virtual", "--cycle-tolerance", bad]) == 2
        assert "--cycle-tolerance must be a fraction" in capsys.readouterr().err




GATEWAY_IDS = {0x080, 0x202, 0x301}  # ValveCommand, GatewayStatus, ParameterEstimate


def run_gateway(tmp_path, channel, *args, plant=True):
    """``gateway run`` in this process on the virtual bus, the emulator in a thread, and
    a capture of the bus beside them."""
    capture = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    peer = start_in_thread(plant_bus, mode="realtime", duration_s=5.0) if plant else None
    log = tmp_path / "traffic.log"
    try:
        code = main(["run", "-i", "virtual", "-c", channel, "--duration", "0.5", "--log",
                     str(log), "--report", str(tmp_path / "report.json"), *args])
    finally:
        if peer:
            peer[1].set()
            peer[0].join(timeout=5)
        plant_bus.shutdown()
    seen = list(iter(lambda: capture.recv(timeout=0), None))
    capture.shutdown()
    return code, seen, list(can.LogReader(str(log))) if log.exists() else []


@pytest.mark.parametrize("args", [(), ("--dry-run",)])
def test_an_unarmed_or_dry_gateway_sends_nothing_and_logs_what_it_would(tmp_path, args):
    code, seen, logged = run_gateway(tmp_path, f"dry-{len(args)}", *args)
    assert code == 0
    assert not [m for m in seen if m.arbitration_id in GATEWAY_IDS]  # the bus saw none
    assert any(m.arbitration_id == 0x101 for m in seen)  # while the plant talked
    commands = [m for m in logged if m.arbitration_id == 0x080]
    assert len(commands) >= 100 and not any(m.is_rx for m in commands)  # computed, logged
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["dry_run"] is True and report["loop"]["frames_not_sent"] >= len(commands)


def test_arming_needs_a_passing_preflight_check(tmp_path, capsys):
    code, seen, _ = run_gateway(tmp_path, "arm-noplant", "--arm", plant=False)
    assert code == 1 and "pre-flight check failed" in capsys.readouterr().err
    assert not seen  # nothing sent
    # An emulator thread beside the gateway in one process keeps its 1 ms only roughly on
    # a busy machine (1.82 ms in a clean-clone run here, the host slow by 1.5x): the
    # pre-flight here is as lenient on cycle time, jitter and gaps as it can be, strict on
    # the rest. Its timing rules are held on recorded timestamps above and below.
    code, seen, _ = run_gateway(tmp_path, "arm-plant", "--arm", "--cycle-tolerance", "0.99",
                                 "--jitter-limit", "50", "--timeout-cycles", "1000")
    assert code == 0
    assert len([m for m in seen if m.arbitration_id == 0x080]) >= 100
    assert main(["run", "-i", "virtual", "-c", "x", "--arm", "--dry-run"]) == 2


def test_soft_limits_clamp_hold_and_ramp():
    from gateway.config import SafetyConfig
    from gateway.supervision import CommandLimits

    lim = CommandLimits(SafetyConfig(command_limit_v=6.0, angle_min_rad=0.1,
                                     angle_max_rad=1.5, ramp_in_s=0.5))
    assert lim.apply(3.0, 0.8, 2.0) == (3.0, None)
    assert lim.apply(-9.0, 0.8, 2.0) == (-6.0, "command")
    assert lim.apply(2.0, 1.6, 2.0) == (0.0, "angle")  # would lift it further out
    assert lim.apply(-2.0, 1.6, 2.0) == (-2.0, None)  # brings it back: allowed
    assert lim.apply(-2.0, 0.05, 2.0) == (0.0, "angle")
    assert lim.apply(4.0, 0.8, 0.125) == (1.5, "ramp")  # the limit rises: 6 V x 0.125/0.5
    assert lim.apply(-4.0, 0.8, 0.125) == (-1.5, "ramp")
    assert lim.apply(1.0, 0.8, 0.125) == (1.0, None)  # below the rising limit: as it is
    assert lim.apply(4.0, 0.8, 0.0) == (0.0, "ramp")


def test_the_gateway_ramps_in_after_arming_and_simulate_does_the_same():
    from simrig import SimRig

    from gateway.config import load_config
    from gateway.simulate import simulate
    from plant_emulator.sensors import make_plant

    rig = SimRig().run(1.0)
    rig.close()
    limited = rig.report()["loop"]["commands_limited"]
    assert limited["command"] == limited["angle"] == 0
    assert 0 < limited["ramp"] < 500  # the first samples' commands, above the rising limit
    sim = simulate(load_config(), "diarc", make_plant("dbc", 0), 1.0, "dbc")
    sent = [p.commands[0][1] for p in rig.periods]
    assert sent[0] == 0.0 and sim.trace.command_v[0] == 0.0
    assert max(abs(a - b) for a, b in zip(sent, sim.trace.command_v)) < 1e-3  # 1 mV


def test_a_stop_request_on_the_bus_stops_the_gateway_with_the_stop_command():
    from gateway.codec import GatewayCodec
    from gateway.config import load_config
    from gateway.node import GatewayNode, GatewayOptions

    channel = "stop-request"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    panel = can.Bus(interface="virtual", channel=channel)
    thread, plant_stop, _ = start_in_thread(plant_bus, mode="realtime", duration_s=10.0)
    codec = GatewayCodec(load_dbc())
    node = GatewayNode(bus, codec, load_config(), GatewayOptions(duration_s=10.0))
    request = can.Message(arbitration_id=codec.stop_request.frame_id, is_extended_id=False,
                          data=codec.encode_stop_request(0, 1))
    timer = threading.Timer(0.5, panel.send, args=(request,))
    timer.start()
    try:
        report = node.run(threading.Event())
    finally:
        plant_stop.set()
        thread.join(timeout=5)
    seen = list(iter(lambda: panel.recv(timeout=0), None))
    for b in (plant_bus, bus, panel):
        b.shutdown()
    assert report["stop_request"] == 1 and report["error"] is None
    assert 100 < report["loop"]["cycles"] < 2000  # stopped at 0.5 s, not 10 s
    modes = [codec.command.decode(bytes(m.data))["CommandMode"] for m in seen
             if m.arbitration_id == codec.command.frame_id]
    assert modes[-1] == "Stop" and "Control" in modes


def test_a_jittery_bus_and_a_gap_fail_although_the_mean_cycle_holds():
    db = load_dbc()
    # The Encoder's frames bunched, six at a time every 6 ms (a sender stalled by its
    # CPU and catching up): the mean cycle is 1 ms, the p99 jitter 5 ms.
    traffic = frames(db)
    for m in traffic:
        if m.arbitration_id == 0x101:
            k = round(m.timestamp * 1e3)
            m.timestamp = ((k // 6) * 6 + 5) * 1e-3 + (k % 6) * 1e-6
    traffic.sort(key=lambda m: m.timestamp)
    m = by_name(check_frames(traffic, db, NEEDED, 1.0))["Encoder"]
    assert m.cycle_ms == pytest.approx(1.0, rel=0.01) and m.jitter_ms > 4.9
    assert m.counter_errors == 0 and m.max_gap_ms < 6.1
    assert any("jitter p99" in p for p in m.problems), m.problems
    # 16 Encoder frames lost at once: the 4-bit counter wraps and sees nothing wrong,
    # the clock sees a 17 ms gap, past the 10-cycle timeout.
    gap = [f for f in frames(db) if not (f.arbitration_id == 0x101 and
                                         0.500 <= f.timestamp < 0.516 - 1e-9)]
    m = by_name(check_frames(gap, db, NEEDED, 1.0))["Encoder"]
    assert m.counter_errors == 0 and m.max_gap_ms == pytest.approx(17.0)
    assert any("gap 17 ms > timeout 10 ms" in p for p in m.problems), m.problems
    healthy = by_name(check_frames(frames(db, jitter_s=0.0004), db, NEEDED, 1.0))["Encoder"]
    assert healthy.ok and healthy.max_gap_ms == pytest.approx(1.4)
    loose = check_frames(gap, db, NEEDED, 1.0, timeout_cycles=20.0, jitter_limit=8.0)
    assert loose.ok and loose.as_dict()["timeout_cycles"] == 20.0
