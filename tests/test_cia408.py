"""The CANopen CiA 408 valve profile: the gateway starts, configures (SDO), drives (RPDO1)
and watches (TPDO1, heartbeat) a valve that the emulator impersonates with canopen's
LocalNode; in-process on python-can's virtual bus, the emulator in lockstep."""

from __future__ import annotations

import json
import threading
import time

import can
import canopen
import pytest

from gateway.cli import main
from gateway.config import ConfigError
from gateway.profile import DBC_DIR, load_profile
from plant_emulator.cia408 import RMHD_DISABLED
from plant_emulator.node import start_in_thread

PROFILE = DBC_DIR / "cia408_valve.profile.toml"
CIA_DBC = str(DBC_DIR / "cia408_valve.dbc")


def run_loop(tmp_path, channel, *args, dbc=None, profile=PROFILE, during=None,
             duration="3", mode="lockstep", settle=None):
    """``gateway run`` against an emulator thread; the gateway's report, the emulator,
    and every frame a capture of the bus saw. ``during(emulator)`` runs once the loop
    does; the emulator stops once ``settle(emulator)`` holds (at most 5 s)."""
    capture = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    thread, stop, emulator = start_in_thread(plant_bus, mode=mode, duration_s=60.0,
                                             dbc=dbc)
    if during:  # once the loop runs (the plant has advanced 500 periods)
        def later():
            while emulator.stats.periods < 500 and not stop.is_set():
                time.sleep(0.01)
            during(emulator)

        threading.Thread(target=later, daemon=True).start()
    report = tmp_path / f"{channel}.json"
    profile_args = ["--profile", str(profile)] if profile else []
    try:
        code = main(["run", "-i", "virtual", "-c", channel, *profile_args, "--duration",
                     duration, "--report", str(report), *args])
    finally:
        end = time.monotonic() + 5.0
        while settle is not None and not settle(emulator) and time.monotonic() < end:
            time.sleep(0.01)  # the emulator's thread still reading the gateway's last
        stop.set()
        thread.join(timeout=5)
        plant_bus.shutdown()
    seen = list(iter(lambda: capture.recv(timeout=0), None))
    capture.shutdown()
    return code, json.loads(report.read_text()) if report.exists() else None, emulator, seen


def test_the_loop_on_a_cia408_valve_tracks_as_on_the_projects_own(tmp_path):
    code, own, _, _ = run_loop(tmp_path, "own-valve", "--arm", "--preflight", "0",
                               profile=None)
    assert code == 0
    code, co, emulator, seen = run_loop(
        tmp_path, "cia408", "--arm", "--preflight", "0", dbc=CIA_DBC,
        settle=lambda emulator: emulator.valve.node.nmt.state == "STOPPED")
    assert code == 0 and co["error"] is None and co["profile"] == "CiA 408 valve, node 16"
    loop = co["loop"]
    assert loop["cycles"] == own["loop"]["cycles"] == 3000
    assert loop["valve_lost_events"] == 0 and loop["safe_state_entries"] == 0
    assert loop["valve_faults"] == 0  # the TPDO said ACTIVE and the spool followed
    e_own, e_co = own["tracking"]["max_abs_error_rad"], co["tracking"]["max_abs_error_rad"]
    print(f"max |e| over 3 s lockstep: own profile {e_own:.4e} rad, CiA 408 {e_co:.4e} rad")
    assert e_co <= 2.0 * e_own
    # CANopen as the valve saw it: configured over SDO, started, stopped, DISABLED.
    od = emulator.valve.node
    assert od.sdo[0x1017].raw == 100 and od.sdo[0x6042].raw == 1
    assert od.sdo[0x1A00][1].raw == 0x60410010 and od.sdo[0x1600][2].raw == 0x63000110
    assert od.nmt.state == "STOPPED" and emulator.valve.status_rmhd == RMHD_DISABLED
    assert emulator.stats.commands >= 3000 and emulator.valve.rejected == 0
    nmt = [bytes(m.data) for m in seen if m.arbitration_id == 0]
    assert nmt == [bytes([0x80, 16]), bytes([0x01, 16]), bytes([0x02, 16])]  # pre-op, start, stop
    beats = [m for m in seen if m.arbitration_id == 0x710]
    assert beats and beats[0].data[0] == 0  # the boot-up message, then heartbeats
    rpdo = [m for m in seen if m.arbitration_id == 0x210]
    assert len(rpdo) >= 3000 and rpdo[-1].data[:2] == bytes([1, 0])  # last: DISABLED


def test_a_lost_heartbeat_takes_the_valve_to_null(tmp_path):
    code, report, emulator, seen = run_loop(
        tmp_path, "heartbeat", "--arm", "--preflight", "0", dbc=CIA_DBC, duration="6",
        during=lambda emulator: emulator.valve.node.nmt.stop_heartbeat())
    assert code == 0
    loop = report["loop"]
    assert loop["valve_lost_events"] == 1 and loop["safe_state_entries"] == 1
    hold = [m for m in seen if m.arbitration_id == 0x210 and m.data[0] == 3]
    assert hold and all(m.data[2:4] == b"\0\0" for m in hold)  # HOLD, setpoint 0


def test_a_dry_run_leaves_the_valve_alone(tmp_path):
    code, report, emulator, seen = run_loop(tmp_path, "cia-dry", "--dry-run", dbc=CIA_DBC,
                                            duration="0.3", mode="realtime")
    assert code == 0 and report["dry_run"] is True
    assert not [m for m in seen if m.arbitration_id in (0x000, 0x210, 0x610)]  # no NMT,
    assert emulator.valve.node.nmt.state == "PRE-OPERATIONAL"  # RPDO or SDO


def test_a_valve_that_does_not_answer_is_a_clear_error(tmp_path, capsys):
    quick = tmp_path / "quick.toml"
    quick.write_text(PROFILE.read_text()
                     .replace('dbc = "cia408_valve.dbc"', f'dbc = "{DBC_DIR / "cia408_valve.dbc"}"')
                     .replace('eds = "cia408_valve.eds"', f'eds = "{DBC_DIR / "cia408_valve.eds"}"')
                     .replace("heartbeat_timeout_ms = 350", "heartbeat_timeout_ms = 350\n"
                              "start_timeout_s = 0.3"))
    assert main(["run", "-i", "virtual", "-c", "nobody", "--profile", str(quick), "--arm",
                 "--preflight", "0", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "CANopen valve node 16: a heartbeat or boot-up message" in err and "failed" in err


@pytest.mark.parametrize("old, new, message", [
    ("node_id = 16", "node_id = 200", "node_id: must be 1..127"),
    ('eds = "cia408_valve.eds"', 'eds = "none.eds"', "eds: no such file"),
    ("heartbeat_timeout_ms = 350", "heartbeat_timeout_ms = 50", "must be longer than"),
    ("node_id = 16", "node = 16", "unknown key 'node'"),
], ids=["node_id", "eds", "timeout", "key"])
def test_the_canopen_section_is_validated(tmp_path, old, new, message):
    for name in ("cia408_valve.dbc", "cia408_valve.eds"):
        (tmp_path / name).write_text((DBC_DIR / name).read_text())
    bad = tmp_path / "cia408_valve.profile.toml"
    bad.write_text(PROFILE.read_text().replace(old, new))
    with pytest.raises(ConfigError, match=message):
        load_profile(bad)


def test_the_eds_has_the_cia408_objects_both_sides_use():
    od = canopen.import_od(str(DBC_DIR / "cia408_valve.eds"), 16)
    assert od[0x1000].default == 0x198  # device type: profile 408
    assert od[0x1400][1].default == 0x210 and od[0x1800][1].default == 0x190
    for index in (0x6040, 0x6041):
        assert od[index].pdo_mappable
    assert od[0x6300][1].pdo_mappable and od[0x6301][1].pdo_mappable
