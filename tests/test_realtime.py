"""Real-time scheduling (--realtime, --cpu) and telling a starved CPU from a valve fault."""

import json
import os
import subprocess
import sys
import threading

import pytest

from gateway.timing import READ_FLOOR_DRIFT, LoopStats
from gateway.verdict import Cause, verdict
from hydraulic_hil_dbc import realtime
from hydraulic_hil_dbc.realtime import (HOW_TO_GRANT, RealtimeError, RealtimeRequest,
                                        busy_poll_refusal, parse_cpu_list, parse_steal_s,
                                        steal_percent)
from hydraulic_hil_dbc.values import FaultFlag, ValveState
from simrig import SimRig


def test_cpu_lists_read_as_the_kernel_writes_them():
    assert parse_cpu_list("") == () and parse_cpu_list("\n") == ()
    assert parse_cpu_list("0-2,5") == (0, 1, 2, 5)
    assert parse_cpu_list("3") == (3,)
    with pytest.raises(ValueError):
        parse_cpu_list("2-1")


def test_the_hosts_steal_is_read_from_proc_stat_and_put_beside_timing_trouble():
    stat = ("cpu  3513330 123221 705513 3199764 6503 0 9319 486167 0 0\n"
            "cpu0 1569952 43442 338767 1819475 1127 0 3518 245560 0 0\n")
    assert parse_steal_s(stat, 100.0) == pytest.approx(4861.67)
    assert parse_steal_s("cpu  1 2 3 4 5 6 7\n", 100.0) is None  # no steal column
    assert parse_steal_s("intr 1 2 3 4 5 6 7 8 9\n", 100.0) is None
    assert steal_percent(None, 3.0, 10.0) is None and steal_percent(1.0, 1.0, 0.0) is None
    assert steal_percent(1.0, 1.0 + 0.2 * os.cpu_count(), 10.0) == pytest.approx(2.0)
    now = realtime.steal_s()  # this machine: a number, never less than it was
    assert now is None or realtime.steal_s() >= now >= 0.0
    # The verdict names it only beside timing trouble, above 1 %.
    starved = {"error": None, "plant_clock": "realtime",
               "realtime": {"host_steal_percent": 3.25},
               "loop": {"cycles": 10000, "deadline_misses": 0, "samples_read_late": 500,
                        "read_delay_us": {"max": 6000.0}, "first_events_s": {}}}
    v = verdict(starved)
    assert v.cause is Cause.CPU_STARVATION
    assert v.line.endswith("the host took 3.2 % of this machine's CPU time (steal: a "
                           "virtual machine's CPUs given to others)")
    starved["realtime"]["host_steal_percent"] = 0.5
    assert "host" not in verdict(starved).line
    clean = {**starved, "loop": {"cycles": 10000, "first_events_s": {}},
             "realtime": {"host_steal_percent": 30.0}}
    assert verdict(clean).healthy


def test_busy_polling_under_fifo_needs_an_isolated_core_and_no_throttling():
    assert busy_poll_refusal(None, None, (), 950000) is None  # normal priority: shared
    why = busy_poll_refusal(50, None, (1,), -1)
    assert why and "no --cpu given" in why
    why = busy_poll_refusal(50, 0, (1,), -1)
    assert why and "CPU 0 is not isolated" in why
    why = busy_poll_refusal(50, 1, (1,), 950000)
    assert why and "throttles real-time tasks (sched_rt_runtime_us = 950000)" in why
    assert busy_poll_refusal(50, 1, (1,), -1) is None


def test_impossible_requests_are_refused_before_anything_runs():
    cpus = sorted(os.sched_getaffinity(0))
    with pytest.raises(RealtimeError, match=rf"--cpu 999: not one of the CPUs this process "
                                            rf"may use \({cpus[0]}"):
        realtime.check(RealtimeRequest(cpu=999))
    with pytest.raises(RealtimeError, match=r"--realtime 0: a SCHED_FIFO priority is 1\.\.99"):
        realtime.check(RealtimeRequest(priority=0))
    realtime.check(RealtimeRequest(priority=99, cpu=cpus[0]))


def test_a_missing_privilege_is_one_error_that_says_how_to_grant_it(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_mlockall", lambda: None)  # not this test process's pages
    with pytest.raises(RealtimeError) as info:
        realtime.apply(RealtimeRequest(priority=50))
    assert str(info.value).startswith("--realtime: not permitted to run under SCHED_FIFO "
                                      "(Operation not permitted); grant it with one of: ")
    assert "setcap cap_sys_nice" in str(info.value) and HOW_TO_GRANT in str(info.value)


def test_fifo_busy_polling_without_a_core_of_its_own_is_downgraded_with_a_warning(monkeypatch):
    set_to = []
    monkeypatch.setattr(realtime.os, "sched_setscheduler", lambda *a: set_to.append(a))
    monkeypatch.setattr(realtime, "_mlockall", lambda: None)
    monkeypatch.setattr(realtime, "_isolated", lambda: ())
    state = realtime.apply(RealtimeRequest(priority=40, busy_poll=True))
    assert set_to and set_to[0][2].sched_priority == 40
    assert state.policy == "SCHED_FIFO" and state.priority == 40 and state.memory_locked
    assert state.busy_poll is False
    assert len(state.warnings) == 1 and state.warnings[0].startswith(
        "busy polling off under SCHED_FIFO (no --cpu given)")
    # Without --realtime the fair scheduler shares the core: polling stays.
    assert realtime.apply(RealtimeRequest(busy_poll=True)).busy_poll is True


def test_realtime_in_a_process_of_its_own_is_in_force_or_refused_with_the_way_to_grant_it():
    """For real, in a child process (never this one): SCHED_FIFO, memory locked, one CPU,
    read back from the kernel; where the privilege is missing, the one-line error."""
    cpu = min(os.sched_getaffinity(0))
    code = ("import json, os\n"
            "from hydraulic_hil_dbc import realtime\n"
            "try:\n"
            f"    s = realtime.apply(realtime.RealtimeRequest(priority=10, cpu={cpu}))\n"
            "except realtime.RealtimeError as e:\n"
            "    print(json.dumps({'error': str(e)})); raise SystemExit\n"
            "print(json.dumps({**s.as_dict(), 'kernel_policy': os.sched_getscheduler(0),\n"
            "    'kernel_priority': os.sched_getparam(0).sched_priority,\n"
            "    'kernel_cpus': sorted(os.sched_getaffinity(0)),\n"
            "    'locked_kb': [int(l.split()[1]) for l in open('/proc/self/status')\n"
            "                  if l.startswith('VmLck')][0],\n"
            "    'after_release': (realtime.release(s), os.sched_getscheduler(0),\n"
            "                      sorted(os.sched_getaffinity(0)))[1:]}))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    if "error" in doc:
        assert doc["error"].startswith("--realtime: not permitted") and "setcap" in doc["error"]
        return
    assert doc["policy"] == "SCHED_FIFO" and doc["kernel_policy"] == os.SCHED_FIFO
    assert doc["priority"] == doc["kernel_priority"] == 10
    assert doc["cpus"] == doc["kernel_cpus"] == [cpu]
    assert doc["memory_locked"] is (doc["locked_kb"] > 0)
    # The report and plot at normal priority, and on the CPUs the process had.
    assert doc["after_release"] == [os.SCHED_OTHER, sorted(os.sched_getaffinity(0))]


def test_an_in_process_loop_gets_one_cpu_the_one_asked_for_or_the_highest():
    assert realtime.choose_cpu(None, {0, 1, 3}) == 3
    assert realtime.choose_cpu(1, (0, 1, 3)) == 1
    with pytest.raises(RealtimeError, match=r"--cpu 2: not one of the CPUs this process "
                                            r"may use \(0, 1, 3\)"):
        realtime.choose_cpu(2, (0, 1, 3))


def test_threads_started_while_pinned_keep_the_cpu_and_the_caller_gets_its_own_back():
    before = os.sched_getaffinity(0)
    cpu = realtime.choose_cpu(None, before)
    seen: dict = {}
    release = threading.Event()

    def note() -> None:
        seen["inside"] = os.sched_getaffinity(0)
        release.wait(10)
        seen["later"] = os.sched_getaffinity(0)

    with realtime.pinned(cpu) as got:
        assert got == cpu and os.sched_getaffinity(0) == {cpu}
        thread = threading.Thread(target=note)
        thread.start()
    assert os.sched_getaffinity(0) == before
    release.set()
    thread.join(10)
    assert seen == {"inside": {cpu}, "later": {cpu}}


def test_a_read_is_late_by_its_excess_over_the_quickest_whatever_the_stamp_clock():
    st = LoopStats(period_s=1e-3)
    offset = 12.5  # an adapter whose time stamps run 12.5 s behind the host's clock
    assert not st.on_read(offset + 80e-6, 100.0)
    assert not st.on_read(offset + 60e-6, 100.001)  # the new quickest
    assert not st.on_read(offset + 400e-6, 100.002)
    assert st.on_read(offset + 60e-6 + 0.6e-3, 100.003)  # 0.6 ms beyond: late
    assert st.reads_late == 1
    assert st.read_delay_s[-1] == pytest.approx(0.6e-3)
    # A stamp clock drifting slower than READ_FLOOR_DRIFT never reads as late.
    st = LoopStats(period_s=1e-3)
    drift = 0.5 * READ_FLOOR_DRIFT
    assert not any(st.on_read(drift * k, float(k)) for k in range(0, 10000, 7))


def test_a_gateway_without_a_cpu_names_the_cpu_not_the_valve_and_goes_on():
    """Three 60 ms spans in which the gateway gets no CPU (SimRig's stalls): the valve,
    short of commands, goes to null; the gateway, reading its backlog, sees that its
    samples waited and says CPU starvation, in the report, the status frame and the
    verdict. A valve fault the CPU explains is a safe state, not a stop: the loop is
    back in control after each, and in control at the end (a virtual machine's host
    freezing it for 100 ms at a time stopped two-process runs beside CPU hogs)."""
    rig = SimRig(stalls=((3.0, 3.06), (3.5, 3.56), (4.0, 4.06)))
    try:
        report = rig.run(5.0).report()
    finally:
        rig.close()
    loop = report["loop"]
    assert report["error"] is None
    assert loop["valve_faults"] == loop["valve_faults_starved"] == 3
    assert loop["safe_state_entries"] == 3 and loop["in_control_at_end"]
    assert loop["samples_read_late"] >= 150 and loop["read_delay_us"]["max"] >= 59000
    assert loop["first_events_s"]["read_late"] == pytest.approx(3.06, abs=1e-3)
    flagged = [p.k for p in rig.periods if p.status and p.status[1] & FaultFlag.CPU_STARVED]
    assert flagged and min(flagged) * rig.period_s >= 3.06 - 1e-9
    assert not [k for k in flagged if k * rig.period_s < 3.0]  # none before the first
    v = verdict(report)
    assert v.cause is Cause.CPU_STARVATION and "samples read late, up to 60.0 ms" in v.line


def test_the_same_valve_fault_with_the_cpu_there_is_the_valve():
    from plant_emulator.faults import Fault

    rig = SimRig(faults=(Fault("ignore_commands", "", 3.0, 3.5),))
    try:
        report = rig.run(4.0).report()
    finally:
        rig.close()
    assert report["error"] == "the valve did not follow its commands 3 times: stopped"
    assert report["loop"]["valve_faults_starved"] == 0
    assert report["loop"]["samples_read_late"] == 0


def test_the_clis_refuse_impossible_realtime_options_in_one_line(capsys):
    from gateway.cli import main as gateway_main
    from plant_emulator.cli import main as plant_main

    for main, argv in ((gateway_main, ["run", "-i", "virtual", "-c", "rt", "--duration", "1"]),
                       (plant_main, ["run", "-i", "virtual", "-c", "rt", "--duration", "1"])):
        assert main([*argv, "--realtime", "0"]) == 2
        assert capsys.readouterr().err == \
            "error: --realtime 0: a SCHED_FIFO priority is 1..99\n"
        assert main([*argv, "--cpu", "4096"]) == 2
        assert capsys.readouterr().err.startswith("error: --cpu 4096: not one of the CPUs")


def test_the_emulator_books_its_own_lateness_every_period():
    import can

    from plant_emulator.node import start_in_thread

    bus = can.Bus(interface="virtual", channel=f"own-timing-{os.getpid()}")
    try:
        thread, _, emulator = start_in_thread(bus, mode="realtime", duration_s=0.3)
        thread.join(timeout=60)
    finally:
        bus.shutdown()
    st = emulator.stats
    assert st.periods == len(st.send_late_s) == 300
    own = st.as_dict()["own_timing"]
    assert own["send_late_us"]["max"] == pytest.approx(max(st.send_late_s) * 1e6)
    assert own["late_periods"] == sum(x > 0.5e-3 for x in st.send_late_s)
    assert 0 <= own["overruns"] <= st.periods  # a period more than one behind: skipped
    assert st.send_late_s[0] < 0.02  # the collector's pause before the loop is not period 0's


def test_a_null_entry_while_the_emulator_itself_ran_late_is_booked_as_its_own():
    """No command for null_after periods: the valve goes to null either way; when the
    emulator's own frames went out late over those periods, that is its CPU, said so."""
    import can

    from plant_emulator.codec import PlantCodec, load_dbc
    from plant_emulator.node import Emulator, EmulatorOptions
    from plant_emulator.sensors import make_plant

    bus = can.Bus(interface="virtual", channel=f"own-null-{os.getpid()}")
    try:
        for late_s, own in ((0.0, 0), (0.004, 1)):
            em = Emulator(bus, PlantCodec(load_dbc()), make_plant("ideal", 0, None),
                          EmulatorOptions(mode="realtime", null_after_periods=10))
            em._state = ValveState.FOLLOWING  # as after a first command
            for _ in range(10):
                em.stats.send_late_s.append(late_s)  # what _periods books each period
                em.advance()
            assert em.stats.null_entries == 1
            assert em.stats.own_timing()["null_entries_own_lateness"] == own
    finally:
        bus.shutdown()
