"""Time on the wire: exact frame bits with stuffing, the worst case, and the planned load
of a DBC's messages against a bitrate in ``gateway check`` and the run's report."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.check import check_frames, planned_messages, table
from gateway.codec import load_dbc
from hydraulic_hil_dbc import DBC_DIR
from hydraulic_hil_dbc.wire import (OVERHEAD_BITS, crc15, frame_bits, planned_load,
                                    stuff_count, worst_case_bits)

# (ID, 29-bit, data) -> (exact bits, worst case), as can-utils' canframelen.c
# (can_frame_length, CFL_EXACT / CFL_WORSTCASE) computes them: the same code canbusload
# uses. Our implementation agreed with it on 20000 random frames (run once, by hand).
PEER_VECTORS = [
    (0x000, False, bytes(8), 127, 135),
    (0x7FF, False, b"\xff" * 8, 126, 135),
    (0x101, False, bytes.fromhex("123456789abcdef0"), 114, 135),
    (0x000, False, b"", 53, 55),
    (0x18FE4A03, True, bytes(8), 146, 160),
    (0x0CFE3080, True, b"\xff" * 8, 147, 160),
    (0x1FFFFFFF, True, bytes.fromhex("55aa55aa55aa55aa"), 138, 160),
    (0x080, False, bytes.fromhex("aa55aa55aa55aa55"), 113, 135),
]


@pytest.mark.parametrize("fid, ext, data, exact, worst", PEER_VECTORS)
def test_frame_bits_equal_can_utils(fid, ext, data, exact, worst):
    assert frame_bits(fid, data, ext) == exact
    assert worst_case_bits(len(data), ext) == worst


def test_crc15_check_value_and_stuffing_rule():
    # CRC-15/CAN of the ASCII "123456789" is 0x059E (the CRC catalogue's check value).
    bits = [int(b) for ch in b"123456789" for b in f"{ch:08b}"]
    assert crc15(bits) == 0x059E
    assert stuff_count([0] * 5) == 1  # a stuff bit after the fifth equal bit
    assert stuff_count([0] * 4 + [1] * 4) == 0
    # the stuff bit (1) counts: 0 0 0 0 0 [1] 1 1 1 1 -> a second stuff bit after it
    assert stuff_count([0] * 5 + [1] * 4) == 2
    assert stuff_count([0] * 10) == 2


@settings(max_examples=300, deadline=None)
@given(fid=st.integers(0, (1 << 29) - 1), ext=st.booleans(),
       data=st.binary(min_size=0, max_size=8))
def test_exact_bits_lie_between_the_unstuffed_length_and_the_worst_case(fid, ext, data):
    fid = fid if ext else fid & 0x7FF
    bits = frame_bits(fid, data, ext)
    assert OVERHEAD_BITS[ext] + 8 * len(data) <= bits <= worst_case_bits(len(data), ext)


def test_bad_frames_are_refused():
    with pytest.raises(ValueError, match="11-bit"):
        frame_bits(0x800, b"")
    with pytest.raises(ValueError, match="DLC"):
        frame_bits(0x1, bytes(9))
    with pytest.raises(ValueError, match="FD"):
        frame_bits(0x1, b"", is_fd=True)
    with pytest.raises(ValueError, match="positive"):
        planned_load([], 0)


def test_the_1khz_loop_does_not_fit_250_kbit_and_fits_1_mbit():
    """The project's DBC at its cycle times (three 8-byte frames a millisecond and the
    status frames): 447 kbit/s in the worst case. J1939's 250 kbit/s cannot carry it."""
    db = load_dbc(DBC_DIR / "hydraulic_hil.dbc")
    msgs = planned_messages(db)
    names = {m.name for m in msgs}
    assert {"Encoder", "Pressures", "ValveCommand", "ValveStatus"} <= names
    assert "StopRequest" not in names  # sent on event, not periodically
    slow, fast = planned_load(msgs, 250_000), planned_load(msgs, 1_000_000)
    assert not slow.fits and fast.fits
    assert slow.load == pytest.approx(4 * fast.load)
    # 135 bits each: 3 frames at 1 kHz, ValveStatus, GatewayStatus, ParameterEstimate at
    # 100 Hz, an operator's Setpoint at 50 Hz, PlantTruth at 10 Hz
    assert fast.bits_per_s == pytest.approx(135 * (3 * 1000 + 3 * 100 + 50 + 10))
    # a loop at 10 ms (cycles overridden as a profile does) fits 250 kbit/s
    slower = planned_messages(db, {"Encoder": 10.0, "Pressures": 10.0, "ValveCommand": 10.0})
    assert planned_load(slower, 250_000).fits


def _frames(n: int, period_s: float = 1e-3) -> list[can.Message]:
    return [can.Message(arbitration_id=0x101, data=bytes.fromhex("123456789abcdef0"),
                        is_extended_id=False, timestamp=i * period_s) for i in range(n)]


def test_check_counts_exact_bits_and_fails_a_loop_that_does_not_fit():
    db = load_dbc(DBC_DIR / "hydraulic_hil.dbc")
    frames = _frames(100)
    result = check_frames(frames, db, set(), 0.1, bitrate_bps=250_000)
    assert result.bits_per_s == pytest.approx(100 * 114 / 0.1)
    assert result.bus_load_percent == pytest.approx(100 * 114_000 / 250_000)
    assert not result.ok and not result.planned.fits
    assert "does not fit" in table(result)
    doc = result.as_dict()
    assert doc["planned_load"]["fits"] is False
    assert doc["planned_load"]["messages"]["Encoder"]["worst_case_bits"] == 135
    assert check_frames(frames, db, set(), 0.1, bitrate_bps=1_000_000).ok
    no_rate = check_frames(frames, db, set(), 0.1)
    assert no_rate.planned is None and no_rate.bus_load_percent is None and no_rate.ok


def test_check_cli_takes_the_bitrate_and_refuses_a_bad_one(tmp_path):
    run = subprocess.run([sys.executable, "-m", "gateway", "check", "-i", "virtual", "-c",
                          "wire-test", "--duration", "0.1", "-b", "250000", "--json",
                          str(tmp_path / "c.json")], capture_output=True, text=True,
                         cwd=tmp_path)
    assert run.returncode == 1, run.stderr
    assert "181 % of 250 kbit/s: the loop does not fit" in run.stdout
    doc = json.loads((tmp_path / "c.json").read_text())
    assert doc["planned_load"]["bitrate_bps"] == 250_000
    bad = subprocess.run([sys.executable, "-m", "gateway", "check", "-i", "virtual", "-c",
                          "wire-test", "--duration", "0.1", "-b", "0"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "error: --bitrate must be 1000..1000000 bit/s (classic " \
                                 "CAN), got 0"


# -- the wire model in front of a bus (plant_emulator.bus) -----------------------------

def _pair(name: str, bitrate: int, **kw):
    from plant_emulator.bus import WireTimeBus

    wired = WireTimeBus(can.Bus(interface="virtual", channel=name), bitrate, **kw)
    return wired, can.Bus(interface="virtual", channel=name)


def _msg(fid: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_own_frames_take_their_wire_time_in_turn():
    import time

    wired, peer = _pair("wire-own", 250_000)
    try:
        t0 = time.monotonic()
        for fid in (0x101, 0x102, 0x103):
            wired.send(_msg(fid))
        ideal = 0.0
        for fid in (0x101, 0x102, 0x103):
            got = peer.recv(timeout=2.0)
            ideal += frame_bits(fid, bytes(8)) / 250_000
            assert got.arbitration_id == fid
            assert time.monotonic() - t0 >= ideal  # never before its last bit
        st = wired.stats.as_dict()
        assert st["frames_own"] == 3 and st["bits"] == sum(
            frame_bits(f, bytes(8)) for f in (0x101, 0x102, 0x103))
    finally:
        wired.shutdown()
        peer.shutdown()


def test_frames_waiting_for_the_wire_go_by_priority_whoever_sent_them():
    wired, peer = _pair("wire-arb", 10_000)  # 12.7 ms a frame: time to queue behind it
    try:
        wired.send(_msg(0x400))  # on the wire first
        import time

        time.sleep(0.003)
        wired.send(_msg(0x300))
        peer.send(_msg(0x100))  # another node's, arriving meanwhile: arbitrated with ours
        wired.send(_msg(0x200))
        order = [peer.recv(timeout=2.0).arbitration_id for _ in range(3)]
        assert order == [0x400, 0x200, 0x300]  # the peer sees ours, in priority order
        got = wired.recv(timeout=2.0)  # the other node's frame, delivered at its end
        assert got.arbitration_id == 0x100
        st = wired.stats
        assert st.frames_other == 1 and st.max_pending == 3
    finally:
        wired.shutdown()
        peer.shutdown()


def test_a_full_transmit_queue_is_enobufs():
    import errno

    wired, peer = _pair("wire-full", 1_000, tx_queue=2)  # 0.13 s a frame
    try:
        wired.send(_msg(0x101))
        wired.send(_msg(0x102))
        with pytest.raises(can.CanOperationError) as exc:
            wired.send(_msg(0x103))
        assert exc.value.error_code == errno.ENOBUFS
        assert wired.stats.queue_full == 1
    finally:
        wired.shutdown()
        peer.shutdown()
    from plant_emulator.bus import WireTimeBus

    with pytest.raises(ValueError, match="bitrate"):
        WireTimeBus(can.Bus(interface="virtual", channel="wire-bad"), 5)


def test_arbitration_key_orders_as_the_bus_does():
    from plant_emulator.bus import arbitration_key

    std = can.Message(arbitration_id=0x123, is_extended_id=False)
    ext = can.Message(arbitration_id=0x123 << 18, is_extended_id=True)  # same 11 bits
    rtr = can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True)
    lower = can.Message(arbitration_id=0x122, is_extended_id=False)
    assert arbitration_key(lower) < arbitration_key(std) < arbitration_key(rtr) \
        < arbitration_key(ext)


def test_emulator_and_demo_with_a_bitrate(tmp_path):
    """plant-emulator run -b puts the wire model in front of its bus and reports what it
    carried; a demo at 250 kbit/s, where the 1 kHz loop needs 181 %, is named a bus
    overload, not CPU starvation or a valve fault."""
    run = subprocess.run([sys.executable, "-m", "plant_emulator", "run", "-i", "virtual",
                          "-c", "wire-emu", "-b", "500000", "--duration", "0.3"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    wire = json.loads(run.stdout)["wire"]
    assert wire["bitrate_bps"] == 500_000 and wire["frames_own"] >= 600
    assert 0 < wire["load_percent"] < 100
    bad = subprocess.run([sys.executable, "-m", "plant_emulator", "run", "-i", "virtual",
                          "-c", "wire-emu", "-b", "5", "--duration", "0.3"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert bad.returncode == 2 and "--bitrate must be 1000..1000000" in bad.stderr
    demo = subprocess.run([sys.executable, "-m", "gateway", "demo", "--duration", "1",
                           "--mode", "realtime", "--wire-bitrate", "250000", "--channel", "no-such-can",
                           "--out", str(tmp_path / "demo")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert "this loop does not fit the bus" in demo.stderr
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert report["bus"]["planned_load"]["fits"] is False
    assert report["bus"]["wire"]["bitrate_bps"] == 250_000
    assert report["verdict"]["cause"] == "bus overload", report["verdict"]
