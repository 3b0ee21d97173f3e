"""``gateway monitor``: the pure state from byte-exact frames built by both codecs, the
Textual view under its pilot fed from python-can's virtual bus, the real terminal in
tmux, and the monitor as a separate process beside a running loop (udp_multicast in a
network namespace of its own). No vcan test: in the VM a Python process takes minutes
to start, and the netns test already runs the three processes."""

from __future__ import annotations

import asyncio
import json
import math
import re
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from gateway.cli import main as gateway_main
from gateway.codec import GatewayCodec, load_dbc
from gateway.monitor import Feed, MonitorState, format_snapshot, sparkline
from hydraulic_hil_dbc.values import (FAULT_WORDS, PARAMETER_NAMES, CommandMode, FaultFlag,
                                      GatewayMode, fault_words)
from plant_emulator.codec import PlantCodec, load_dbc as load_plant_dbc

GW = GatewayCodec(load_dbc())
PL = PlantCodec(load_plant_dbc())
ROOT = Path(__file__).resolve().parent.parent
#: The plant's truth and the gateway's estimates: +10 %, 0, -20 %, ...; truth 0: no %.
TRUE = (1.25, 3.5, 1.5, 5.0, 23.5, 1e-9, 0.0, 2e-11)
EST = (1.375, 3.5, 1.2, 5.0, 23.5, 1.1e-9, 1e-12, 2e-11)
ERR = (10.0, 0.0, -20.0, 0.0, 0.0, 10.0, None, 0.0)


def frame(fid: int, data: bytes, t: float) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False)


def traffic(seconds: float = 1.0, t0: float = 100.0, mode: int = GatewayMode.RUN, flags: int = 0,
            skip: tuple[str, ...] = (), encoder_until: float = math.inf) -> list[can.Message]:
    """``seconds`` of the loop's traffic at 1 kHz, every frame built by a codec (the
    gateway's for its own, the emulator's for the plant's), in the order of the bus."""
    out = []

    def add(name, fid, data, t):
        if name not in skip:
            out.append(frame(fid, data, t))

    for k in range(round(seconds * 1000)):
        t, c = t0 + k * 1e-3, k % 16
        if k * 1e-3 < encoder_until:
            add("Encoder", 0x101, PL.encode_encoder(c, 0.5 * math.sin(k * 1e-3), 0.1), t)
        add("Pressures", 0x102, PL.encode_pressures(c, 2e6, 2.5e6, 7e6), t + 1e-5)
        add("ValveCommand", 0x080, GW.encode_command(c, CommandMode.CONTROL, 1.5, c), t + 3e-4)
        if k % 10 == 0:
            j = k // 10
            add("ValveStatus", 0x201, PL.encode_valve_status(j % 16, 1, False, 1.25, 0, 0),
                t + 2e-5)
            # DeadlineMisses over each status period: 3 in every 50th, the 0.5 s.
            add("GatewayStatus", 0x202, GW.encode_status(j % 16, mode, flags, 2,
                                                         3 if j % 50 == 49 else 0,
                                                         2e-4 + 1e-6 * (j % 7)), t + 3.5e-4)
            add("ParameterEstimate", 0x301, GW.encode_estimate(j % 16, j % 8, EST[j % 8]),
                t + 4e-4)
        if k % 100 == 0:
            j = k // 100
            add("PlantTruth", 0x302, PL.encode_truth(j % 16, j % 8, TRUE[j % 8]), t + 3e-5)
    return sorted(out, key=lambda m: m.timestamp)


def state_of(msgs, **kw) -> MonitorState:
    st = MonitorState(GW, **kw)
    for m in msgs:
        st.feed(m)
    return st


# -- the pure state -------------------------------------------------------------------

@pytest.mark.parametrize("mode", list(GatewayMode))
def test_mode_names_from_gateway_status(mode):
    msgs = traffic(0.1, mode=mode)
    snap = state_of(msgs).snapshot(msgs[-1].timestamp)
    assert snap.mode == mode.name.lower()
    assert not snap.status_stale
    assert f"mode {mode.name}" in format_snapshot(snap)


def test_every_fault_flag_has_a_name_and_events_and_conditions_are_named():
    assert set(FAULT_WORDS) == set(FaultFlag)
    assert fault_words(FaultFlag.SUPPLY_LOW | FaultFlag.DEADLINE_MISS) == \
        ("deadline miss", "supply low")
    assert fault_words(FaultFlag.PARAMETER_CHANGE) == ("parameter change",)
    assert len(FAULT_WORDS) == 16  # every bit of the 16-bit signal has its name
    assert fault_words(0) == ()
    msgs = traffic(0.5, flags=FaultFlag.SUPPLY_LOW | FaultFlag.DEADLINE_MISS)
    snap = state_of(msgs).snapshot(msgs[-1].timestamp)
    assert snap.fault_flags == FaultFlag.SUPPLY_LOW | FaultFlag.DEADLINE_MISS
    assert snap.faults == ("deadline miss", "supply low")
    assert dict(snap.faults_seen) == {"deadline miss": 50, "supply low": 50}
    text = format_snapshot(snap)
    assert "faults now: 0x0110 supply low; events: deadline miss" in text


def test_estimates_against_truth_with_percent_error():
    msgs = traffic(1.0)
    snap = state_of(msgs).snapshot(msgs[-1].timestamp)
    assert [e.name for e in snap.estimates] == list(PARAMETER_NAMES)
    for e, est, true, err in zip(snap.estimates, EST, TRUE, ERR):
        assert e.estimate == pytest.approx(est, rel=1e-6)  # float32 on the bus
        assert e.true == pytest.approx(true, rel=1e-6)
        if err is None:
            assert e.error_percent is None  # a true value of 0 has no relative error
        else:
            assert e.error_percent == pytest.approx(err, abs=1e-4)
        assert 0 <= e.age_s <= 0.081  # one estimate each 10 ms, in turn
    text = format_snapshot(snap)
    assert "+10.00 %" in text and "-20.00 %" in text


def test_no_truth_on_a_real_bus_leaves_the_error_empty():
    msgs = traffic(0.2, skip=("PlantTruth",))
    snap = state_of(msgs).snapshot(msgs[-1].timestamp)
    assert all(e.true is None and e.error_percent is None for e in snap.estimates)
    assert snap.message("PlantTruth").state == "missing"
    assert snap.estimates[0].estimate == pytest.approx(EST[0])


def test_rates_ages_counters_and_loop_timing():
    msgs = traffic(2.0)
    now = msgs[-1].timestamp
    snap = state_of(msgs).snapshot(now)
    rate = {m.name: m.rate_hz for m in snap.messages}
    assert rate["Encoder"] == pytest.approx(1000, abs=2)
    assert rate["ValveCommand"] == pytest.approx(1000, abs=2)
    assert rate["GatewayStatus"] == pytest.approx(100, abs=1)
    assert rate["ParameterEstimate"] == pytest.approx(100, abs=1)
    assert rate["PlantTruth"] == pytest.approx(10, abs=1)
    assert snap.command_rate_hz == pytest.approx(1000, abs=2)
    enc = snap.message("Encoder")
    assert enc.frames == 2000 and enc.state == "ok" and enc.dbc_rate_hz == 1000
    assert enc.age_s == pytest.approx(now - (100.0 + 1.999), abs=1e-9)
    assert enc.bad_frames == 0 and enc.counter_anomalies == 0
    assert snap.message("StopRequest").state == "event"
    assert snap.deadline_misses == 3 and snap.deadline_misses_seen == 4 * 3  # summed
    assert snap.safe_state_entries == 2
    assert snap.compute_time_max_s == pytest.approx(2e-4 + 1e-6 * (199 % 7))
    assert snap.compute_time_max_seen_s == pytest.approx(2.06e-4)
    # The monitor's own view of the loop: each command 0.3 ms after its sample.
    assert snap.latency_s["p50"] == pytest.approx(3e-4, abs=1e-9)
    assert snap.latency_s["max"] == pytest.approx(3e-4, abs=1e-9)
    assert snap.command_mode == "control" and snap.command_v == pytest.approx(1.5)
    assert snap.valve_state == "following" and snap.lockstep is False
    assert snap.valve_error_v == pytest.approx(0.25)
    assert snap.pressures_pa == (2e6, 2.5e6, 7e6)
    assert snap.tracking_error_rad is None  # the DBC carries no reference angle
    assert snap.frames == len(msgs) and snap.unknown_frames == 0


def test_a_missing_and_a_stale_message():
    msgs = traffic(1.0, skip=("ValveStatus",), encoder_until=0.5)
    now = msgs[-1].timestamp
    snap = state_of(msgs).snapshot(now)
    assert snap.message("ValveStatus").state == "missing"
    assert snap.message("ValveStatus").age_s is None and snap.valve_state is None
    enc = snap.message("Encoder")
    assert enc.state == "stale" and enc.age_s == pytest.approx(0.5, abs=2e-3)
    assert enc.rate_hz == pytest.approx(500, rel=0.01)  # half of the time heard
    assert state_of(msgs).snapshot(now + 0.6).message("Encoder").rate_hz == 0.0
    assert snap.message("Pressures").state == "ok"
    # Later, with nothing heard at all: every cyclic message stale, the mode too.
    later = state_of(msgs).snapshot(now + 5.0)
    assert all(m.state in ("stale", "missing", "event") for m in later.messages)
    assert later.status_stale and later.mode == "run"
    assert "status stale" in format_snapshot(later)


def test_bad_unknown_and_out_of_order_frames_are_counted_not_used():
    msgs = traffic(0.1)
    t = msgs[-1].timestamp
    good = GW.encode_status(0, GatewayMode.SAFE, 0, 0, 0, 0.0)
    bad = bytes([good[0] ^ 0xFF]) + good[1:]
    extra = [frame(0x202, bad, t + 1e-3),  # CRC broken: not decoded, the mode stays run
             frame(0x202, good[:7], t + 2e-3),  # too short
             frame(0x7FF, bytes(8), t + 3e-3),  # not in the DBC
             can.Message(timestamp=t + 4e-3, is_error_frame=True)]
    st = state_of(msgs + extra)
    snap = st.snapshot(t + 4e-3)
    status = snap.message("GatewayStatus")
    assert status.bad_frames == 2 and snap.mode == "run"
    assert snap.unknown_frames == 1 and snap.error_frames == 1
    st.feed(frame(0x202, GW.encode_status(5, GatewayMode.STOPPED, 0, 0, 0, 0.0), t + 5e-3))
    snap = st.snapshot(t + 5e-3)
    assert snap.mode == "stopped"
    assert snap.message("GatewayStatus").counter_anomalies == 1  # 10 -> 5


def test_decoded_records_can_be_added_directly():
    st = MonitorState(GW)
    rec = GW.decode_own(0x202, GW.encode_status(1, GatewayMode.SAFE, FaultFlag.SUPPLY_LOW,
                                                1, 0, 0.0))
    st.add(rec, 10.0)
    snap = st.snapshot(10.005)
    assert snap.mode == "safe" and snap.faults == ("supply low",)
    assert snap.message("GatewayStatus").frames == 1


def test_plots_keep_a_bounded_rolling_window():
    msgs = traffic(12.0)
    st = state_of(msgs, plot_window_s=10.0, plot_points=200)
    snap = st.snapshot(msgs[-1].timestamp)
    assert 190 <= len(snap.angle_plot) <= 201 and 190 <= len(snap.error_plot) <= 201
    assert max(snap.angle_plot) <= 0.5 and min(snap.angle_plot) >= -0.5
    line = sparkline(snap.angle_plot, 40)
    assert len(line) == 40 and set(line) <= set("▁▂▃▄▅▆▇█")
    assert sparkline([]) == "" and sparkline([1.0, 1.0]) == "▁▁"


def test_profile_without_diagnostics_shows_what_it_has():
    """A real machine's profile: its DBC has no GatewayStatus or estimates."""
    from hydraulic_hil_dbc import DBC_DIR
    from gateway.profile import load_profile

    prof = load_profile(DBC_DIR / "example_machine.profile.toml", None)
    codec = GatewayCodec(prof.db, prof)
    st = MonitorState(codec)
    data = codec.encode_command(0, CommandMode.CONTROL, 2.5, 0)
    st.feed(frame(codec.command.frame_id, data, 1.0))
    snap = st.snapshot(1.0)
    assert snap.mode is None and snap.command_v == pytest.approx(2.5, abs=0.01)
    assert "no GatewayStatus heard" in format_snapshot(snap)


# -- the command line (a replayed log) ------------------------------------------------

def write_log(path: Path, msgs) -> Path:
    with can.Logger(str(path)) as log:
        for m in msgs:
            log.on_message_received(m)
    return path


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv"])
def test_once_replay_prints_a_snapshot_and_writes_json(tmp_path, capsys, suffix):
    log = write_log(tmp_path / f"traffic{suffix}",
                    traffic(1.0, mode=GatewayMode.SAFE, flags=FaultFlag.SUPPLY_LOW))
    out = tmp_path / "snap.json"
    t = time.monotonic()
    rc = gateway_main(["monitor", "--replay", str(log), "--speed", "10", "--once",
                       "--duration", "30", "--json", str(out)])
    wall = time.monotonic() - t
    text = capsys.readouterr().out
    assert rc == 0
    assert wall < 10  # the end of the replay, not --duration, ends it
    assert "mode SAFE" in text and "supply low" in text and "+10.00 %" in text
    snap = json.loads(out.read_text())
    assert snap["mode"] == "safe" and snap["frames"] == 3000 + 3 * 100 + 10
    assert {m["name"]: m["state"] for m in snap["messages"]}["Encoder"] == "ok"


def test_once_replay_without_duration_snapshots_at_the_end_of_the_log(tmp_path, capsys):
    """No --duration: the whole log (3 s of it at its pace), not the first 2 s."""
    msgs = traffic(3.0)
    log = write_log(tmp_path / "traffic.blf", msgs)
    out = tmp_path / "snap.json"
    assert gateway_main(["monitor", "--replay", str(log), "--once", "--json", str(out)]) == 0
    assert "to its end" in capsys.readouterr().err
    snap = json.loads(out.read_text())
    assert snap["frames"] == len(msgs)
    assert {m["name"]: m["state"] for m in snap["messages"]}["Encoder"] == "ok"


def test_usage_errors_are_one_line(tmp_path, capsys):
    assert gateway_main(["monitor", "--replay", str(tmp_path / "none.blf"), "--once"]) == 2
    assert "no such log file" in capsys.readouterr().err
    (tmp_path / "x.unknown").write_text("")
    assert gateway_main(["monitor", "--replay", str(tmp_path / "x.unknown"), "--once"]) == 2
    assert "cannot read log" in capsys.readouterr().err
    assert gateway_main(["monitor", "--replay", "a.blf", "-i", "virtual", "--once"]) == 2
    assert gateway_main(["monitor", "-i", "virtual", "--duration", "0", "--once"]) == 2
    assert gateway_main(["monitor", "-i", "virtual", "--json", "x.json"]) == 2
    # Not a terminal: the live view refuses, --once is the way for scripts.
    assert gateway_main(["monitor", "-i", "virtual", "-c", "hil-mon-none"]) == 2
    assert "--once" in capsys.readouterr().err


def test_once_on_a_silent_bus_exits_1(capsys):
    rc = gateway_main(["monitor", "-i", "virtual", "-c", f"hil-silent-{os.getpid()}",
                       "--once", "--duration", "0.3"])
    assert rc == 1
    assert "0 frames" in capsys.readouterr().out


# -- the Textual view under its pilot, fed from the virtual bus -----------------------

def rows(table: str) -> dict[str, list[str]]:
    """A text table's rows by their first word: the other words."""
    return {w[0]: w[1:] for w in (line.split() for line in table.splitlines()) if w}


def test_textual_view_from_a_virtual_bus_sends_nothing_and_refreshes_at_10_hz():
    pytest.importorskip("textual")
    from gateway.monitor_app import MonitorApp

    channel = f"hil-monitor-{os.getpid()}"
    sender = can.Bus(interface="virtual", channel=channel)
    observer = can.Bus(interface="virtual", channel=channel)  # sees all the others send
    listen = can.Bus(interface="virtual", channel=channel)
    sent_by_monitor = []
    listen.send = lambda msg, timeout=None: sent_by_monitor.append(msg)
    msgs = traffic(0.6, mode=GatewayMode.RUN, flags=FaultFlag.SUPPLY_LOW)  # ~2000 frames

    def send_all():
        # In 10 ms batches at the recorded pace (the bus stamps the time of sending).
        start, batch = time.monotonic(), []
        for m in msgs + [None]:
            if m is None or (batch and m.timestamp - batch[0].timestamp >= 0.01):
                delay = batch[0].timestamp - msgs[0].timestamp - (time.monotonic() - start)
                if delay > 0:
                    time.sleep(delay)
                for b in batch:
                    sender.send(b)
                batch = []
            if m is not None:
                batch.append(m)

    feed = Feed(MonitorState(GW), bus=listen).start()
    app = MonitorApp(feed, "bus virtual", refresh_hz=12.5)
    result = {}

    async def drive():
        async with app.run_test(size=(120, 40)) as pilot:
            thread = threading.Thread(target=send_all)
            thread.start()
            await pilot.pause(0.3)
            # It keeps refreshing while frames come: five more views and screen frames,
            # however long a loaded machine takes (the rate is printed, not asserted:
            # docs/testing.md measures it).
            v0, f0, t0 = app.view_updates, app.screen_frames, time.monotonic()
            while (app.view_updates < v0 + 5 or app.screen_frames < f0 + 5) and \
                    time.monotonic() - t0 < 120:
                await pilot.pause(0.05)
            dt = time.monotonic() - t0
            result["views"], result["screens"] = app.view_updates - v0, app.screen_frames - f0
            result["view_hz"], result["screen_fps"] = result["views"] / dt, result["screens"] / dt
            thread.join()
            await pilot.pause(0.3)
            q = app.query_one
            result["mode"] = str(q("#mode").render())
            result["faults"] = str(q("#faults").render())
            result["loop"] = str(q("#loop").render())
            result["title"] = str(q("#title").render())
            est = rows(str(q("#estimates").render()))
            result["est"] = {n: est[n][:3] for n in PARAMETER_NAMES}  # estimate, true, error
            mt = rows(str(q("#messages").render()))
            result["frames"] = {n: mt[n][4] for n in  # id, rate, DBC rate, age, frames
                                ("Encoder", "ValveCommand", "GatewayStatus", "PlantTruth")}
            result["angle_points"] = len(q("#angle").data or [])
            await pilot.press("q")
            await pilot.pause(0.1)
            result["running_after_q"] = app.is_running

    try:
        asyncio.run(drive())
        observed = 0
        while observer.recv(timeout=0.2) is not None:
            observed += 1
    finally:
        feed.stop()
        for b in (sender, observer, listen):
            b.shutdown()
    print(f"\nview {result['view_hz']:.1f} Hz, screen {result['screen_fps']:.1f} fps")
    # It refreshes on its 12.5 Hz timer: 10 Hz and more on a quiet machine, 7.9 Hz beside
    # a TCG VM on both cores; here only that it keeps refreshing.
    assert app.refresh_hz == 12.5
    assert result["views"] >= 5 and result["screens"] >= 5, result
    assert "mode RUN" in result["mode"] and "valve following" in result["mode"]
    assert "supply low" in result["faults"]
    assert "deadline misses 3 heard" in result["loop"]  # 0.6 s: one period with 3
    assert "safe-state entries 2" in result["loop"]
    assert result["est"]["I"] == ["1.375", "1.25", "+10.00"]
    assert result["est"]["Bf"][2] == "-20.00" and result["est"]["d21n"][2] == "-"
    assert result["frames"] == {"Encoder": "600", "ValveCommand": "600",
                                "GatewayStatus": "60", "PlantTruth": "6"}
    assert f"{len(msgs)} frames" in result["title"]
    assert result["angle_points"] > 10
    assert not result["running_after_q"]
    # Listening only: it sent nothing, and the bus carried only the sender's frames.
    assert sent_by_monitor == [] and observed == len(msgs)


# -- a real terminal: tmux ------------------------------------------------------------

def _tmux(sock: str, *args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(["tmux", "-L", sock, *args], capture_output=True, text=True,
                          timeout=30, **kw)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
@pytest.mark.parametrize("key", ["q", "C-c"])
def test_live_view_in_tmux_shows_the_replay_and_quits_on_q(tmp_path, key):
    pytest.importorskip("textual")
    log = write_log(tmp_path / "traffic.blf", traffic(4.0, flags=FaultFlag.SUPPLY_LOW))
    rc_file = tmp_path / "rc"
    sock = f"hil-monitor-{os.getpid()}"
    cmd = (f"cd {ROOT} && {sys.executable} -m gateway monitor --replay {log}; "
           f"echo $? > {rc_file}")
    env = {**os.environ, "TERM": "xterm-256color"}
    _tmux(sock, "new-session", "-d", "-s", "mon", "-x", "120", "-y", "40", cmd, env=env)
    try:
        screen, rates, end = "", [], time.monotonic() + 60
        while time.monotonic() < end and "replay over" not in screen:
            time.sleep(0.3)
            screen = _tmux(sock, "capture-pane", "-p", "-t", "mon").stdout
            # The view's own count, mid-replay (the screen changes at every refresh).
            m = re.search(r"frames in (\d+\.\d) s.*view ([\d.]+) Hz, screen ([\d.]+) fps",
                          screen)
            if m and "replay over" not in screen and float(m.group(1)) >= 2.5:
                rates.append((float(m.group(2)), float(m.group(3))))
        (tmp_path / "screen.txt").write_text(screen)
        print("\n" + screen + f"\nmid-replay (view Hz, screen fps): {rates}")
        assert "replay over" in screen, screen
        assert "mode RUN" in screen and "supply low" in screen
        assert "1.375" in screen and "+10.00 %" in screen and "-20.00 %" in screen
        assert "ValveCommand" in screen and "4000" in screen  # its frames
        assert rates and max(r[1] for r in rates) >= 8.0, rates
        _tmux(sock, "send-keys", "-t", "mon", key)
        end = time.monotonic() + 20
        while time.monotonic() < end and not rc_file.exists():
            time.sleep(0.1)
        assert rc_file.exists() and rc_file.read_text().strip() == "0"
    finally:
        _tmux(sock, "kill-server")


# -- beside a running loop, from a separate process -----------------------------------

def _can_unshare() -> bool:
    try:
        return subprocess.run(["unshare", "--net", "true"], capture_output=True,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not _can_unshare(), reason="needs unshare --net (root or user namespaces)")
def test_monitor_beside_a_loop_over_udp_multicast(tmp_path):
    """Plant emulator, gateway and monitor as three processes on udp_multicast, in a
    network namespace of their own (``tests/netns/monitor_loop.sh``): the monitor's
    snapshot 3 s in shows the lockstep loop running. First the monitor alone with
    can.logger beside: the bus stays silent."""
    run = subprocess.run(["bash", str(ROOT / "tests" / "netns" / "monitor_loop.sh"),
                          str(tmp_path), "60", "lockstep", "snap"],
                         capture_output=True, text=True, timeout=1200)  # a safety net
    assert run.returncode == 0, (run.stderr, (tmp_path / "gateway.log").read_text())
    assert (tmp_path / "idle.log").read_text().strip() == ""  # the monitor sent nothing
    snap = json.loads((tmp_path / "monitor.json").read_text())
    assert snap["mode"] == "run", (tmp_path / "monitor.txt").read_text()
    msgs = {m["name"]: m for m in snap["messages"]}
    # A lockstep loop runs at the machine's pace, not the DBC's: on a loaded machine a
    # frame may be more than 10 cycles old at the snapshot ("stale"), but it was heard.
    for name in ("Encoder", "Pressures", "ValveCommand", "GatewayStatus", "ParameterEstimate"):
        assert msgs[name]["state"] in ("ok", "stale") and msgs[name]["frames"] > 0, msgs[name]
    assert snap["lockstep"] is True and snap["command_rate_hz"] > 0
    assert all(e["estimate"] is not None for e in snap["estimates"])
    assert any(e["error_percent"] is not None for e in snap["estimates"])
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["loop"]["cycles"] > 500 and report["loop"]["unknown_frames"] == 0
