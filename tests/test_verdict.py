"""The run's verdict: healthy, a fault, or CPU starvation named from the order of events."""

import threading

import numpy as np
import pytest

from gateway.node import GatewayOptions
from gateway.plots import not_in_control
from gateway.verdict import Cause, verdict
from plant_emulator.faults import Fault
from simrig import COMPUTE_S, SimRig


def _report(error=None, plant_clock="realtime", first=None, **loop):
    base = {"cycles": 10000, "deadline_misses": 0, "late_samples": 0, "stale_events": 0,
            "samples_lost": 0, "safe_state_entries": 0,
            "period_us": {"p50": 1000.0, "p99": 1100.0, "max": 1500.0},
            "first_events_s": first or {}}
    base.update(loop)
    return {"error": error, "plant_clock": plant_clock, "loop": base,
            "tracking": {"max_abs_error_rad": 1.3e-5}}


def test_a_clean_run_is_healthy():
    v = verdict(_report())
    assert v.healthy and v.hint is None
    assert v.line.startswith("healthy: max |e| 1.30e-05 rad, 0 deadline misses")


def test_a_bus_that_cannot_carry_the_loop_is_named_before_the_cpu():
    report = _report(error="the valve did not follow its commands 3 times: stopped",
                     deadline_misses=500, first={"deadline_miss": 0.0, "error": 0.1})
    assert verdict(report).cause is Cause.CPU_STARVATION
    report["bus"] = {"planned_load": {"fits": False, "load_percent": 178.7,
                                      "bitrate_bps": 250_000},
                     "wire": {"queue_full": 205}}
    v = verdict(report)
    assert v.cause is Cause.BUS_OVERLOAD and "faster bus" in v.hint
    assert v.line.startswith("bus overload, not a machine fault: the DBC's messages need "
                             "179 % of 250 kbit/s, 205 frames refused by full transmit "
                             "queues; then 500 deadline misses")
    # a bus that fits names nothing, and an overload with a clean run is still healthy
    report["bus"] = {"planned_load": {"fits": True, "load_percent": 45.0,
                                      "bitrate_bps": 1_000_000}}
    assert verdict(report).cause is Cause.CPU_STARVATION
    assert verdict(_report()).healthy


def test_a_few_late_samples_or_misses_in_a_long_run_are_still_healthy():
    # 21 late samples and 40 misses in 10000 cycles (measured beside gateway monitor)
    assert verdict(_report(late_samples=21, deadline_misses=40)).healthy
    v = verdict(_report(late_samples=150, first={"late_sample": 2.0}))
    assert v.cause is Cause.DEGRADED and "150 late samples" in v.line


def test_timing_trouble_before_a_valve_fault_is_named_cpu_starvation():
    v = verdict(_report(error="the valve did not follow its commands 3 times: stopped",
                        deadline_misses=2444, late_samples=31,
                        first={"deadline_miss": 3.2, "late_sample": 3.3, "valve_fault": 3.6,
                               "error": 4.1}))
    assert v.cause is Cause.CPU_STARVATION
    assert "2444 deadline misses (24.4 % of cycles)" in v.line and "from 3.20 s" in v.line
    assert "the valve fault at 3.60 s" in v.line
    assert "--mode lockstep" in v.hint


def test_a_fault_with_clean_timing_before_it_is_named_as_itself():
    v = verdict(_report(error="the valve did not follow its commands 3 times: stopped",
                        first={"valve_fault": 3.0, "error": 3.4}))
    assert v.cause is Cause.FAULT and "did not follow" in v.line and "clean" in v.line
    # timing trouble only after the fault: still the fault
    v = verdict(_report(error="stopped", deadline_misses=500,
                        first={"valve_fault": 3.0, "deadline_miss": 3.5}))
    assert v.cause is Cause.FAULT


def test_lockstep_timing_is_not_judged_and_trouble_without_a_fault_is_degraded():
    assert verdict(_report(plant_clock="lockstep", deadline_misses=5000)).healthy
    v = verdict(_report(deadline_misses=300, first={"deadline_miss": 1.0}))
    assert v.cause is Cause.DEGRADED and "300 deadline misses" in v.line and v.hint
    # the same with this process's own reads late: it waited for a CPU, and says so
    v = verdict(_report(deadline_misses=300, samples_read_late=200,
                        first={"deadline_miss": 1.0, "read_late": 1.0}))
    assert v.cause is Cause.CPU_STARVATION and v.line.startswith("cpu starvation (no fault")
    assert "200 samples read late" in v.line and v.hint
    v = verdict(_report(safe_state_entries=2, first={"stale": 1.0, "safe_state": 1.01},
                        stale_events=2))
    assert v.cause is Cause.CPU_STARVATION and "2 safe-state entries" in v.line


class StarvedRig(SimRig):
    """The rig with the gateway's compute taking 1.5 periods over a window: its
    commands go out after their deadline, as on a starved CPU."""

    def __init__(self, window_s, **kw):
        super().__init__(**kw)
        self.window_s = window_s

    def step(self):
        import simrig

        t = self.emulator._k * self.period_s
        slow = self.window_s[0] <= t < self.window_s[1]
        simrig.COMPUTE_S = 1.5 * self.period_s if slow else COMPUTE_S
        try:
            return super().step()
        finally:
            simrig.COMPUTE_S = COMPUTE_S


def test_the_node_books_when_trouble_first_came_and_the_verdict_reads_it():
    # Late commands from 2.9 s, then the valve stops following (what missed commands do
    # to a real valve): the verdict names the starvation, not the valve.
    rig = StarvedRig((2.9, 3.0), faults=(Fault("ignore_commands", "", 3.0, 3.5),))
    try:
        report = rig.run(4.0).report()
    finally:
        rig.close()
    first = report["loop"]["first_events_s"]
    assert report["loop"]["deadline_misses"] >= 90
    assert first["deadline_miss"] == pytest.approx(2.9, abs=2e-3)
    assert first["deadline_miss"] < first["valve_fault"] and "error" not in first
    v = verdict(report)
    assert v.cause is Cause.CPU_STARVATION and "samples read late" in v.line
    # The node books the valve faults as the CPU's: the valve only lacked commands, so
    # the run goes on (no stop on them).
    assert report["error"] is None
    assert report["loop"]["valve_faults_starved"] == report["loop"]["valve_faults"] >= 1
    # The same valve fault on a loop that kept its deadlines: the valve.
    rig = SimRig(faults=(Fault("ignore_commands", "", 3.0, 3.5),))
    try:
        report = rig.run(4.0).report()
    finally:
        rig.close()
    assert "deadline_miss" not in report["loop"]["first_events_s"]
    assert verdict(report).cause is Cause.FAULT


def test_spans_out_of_control_are_found_for_the_plot():
    t = np.arange(10) * 0.1
    q = np.array([0, 0, np.nan, np.nan, 0, 0, 0, np.nan, 0, np.nan], dtype=float)
    np.testing.assert_allclose(not_in_control(t, q), [(0.2, 0.4), (0.7, 0.8), (0.9, 0.9)])
    assert not_in_control(t, np.zeros(10)) == []


def test_status_frames_carry_the_misses_and_compute_time_of_their_period_only():
    """GatewayStatus' DeadlineMisses and ComputeTimeMax are over the status period (a
    maximum since the start was pinned at the top of its range on a loaded machine)."""
    from gateway.codec import GatewayCodec, load_dbc

    rig = StarvedRig((2.9, 3.0))
    sent = []
    encode = rig.node.codec.encode_status

    def spy(counter, mode, flags, safe, misses, compute_s):
        sent.append((rig.clock.t, misses, compute_s))
        return encode(counter, mode, flags, safe, misses, compute_s)

    rig.node.codec.encode_status = spy
    try:
        rig.run(4.0)
    finally:
        rig.close()
    in_window = [m for t, m, _ in sent if 2.9 <= t < 3.02]
    outside = [m for t, m, _ in sent if t < 2.9 or t >= 3.02]
    assert sum(m for _, m, _ in sent) == rig.report()["loop"]["deadline_misses"] >= 90
    assert max(in_window) <= 11 and sum(in_window) >= 90 and not any(outside)
    computes = [c for _, _, c in sent[5:]]
    assert 0 < min(computes) and max(computes) < 0.065  # a window's, not the run's
    codec = GatewayCodec(load_dbc())
    status = codec.status.decode(codec.encode_status(0, 1, 0, 300, 400, 0.1),
                                 decode_choices=False)
    assert (status["SafeStateEntries"], status["DeadlineMisses"]) == (255, 255)
    assert status["ComputeTimeMax"] == pytest.approx(0.065535)


# -- the verdict computed from what happened: in control, stopped early -----------------

def test_a_loop_that_never_left_init_is_never_in_control_not_healthy():
    """An angle out of range for the whole run: every sample implausible, the loop never
    in control. It read "healthy: 0 deadline misses, no safe state"."""
    rig = SimRig((Fault("out_of_range", "angle", 0.0, 1e9, value=3.0),))
    try:
        report = rig.run(1.0).report()
    finally:
        rig.close()
    loop = report["loop"]
    assert set(rig.modes(0.0, 1.0)) == {"init"}
    assert loop["cycles"] == 1000 and loop["cycles_in_control"] == 0
    assert loop["first_in_control_s"] is None and not loop["in_control_at_end"]
    assert loop["safe_state_entries"] == 0  # (init is not a safe-state entry)
    v = verdict(report)
    assert v.cause is Cause.NEVER_IN_CONTROL and not v.healthy
    assert v.line == ("never in control: none of 1000 samples taken in control: "
                      "implausible_samples.range 1000")
    # In control only from 0.3 s: not healthy either, and the counter named.
    rig = SimRig((Fault("out_of_range", "angle", 0.0, 0.3, value=3.0),))
    try:
        report = rig.run(1.0).report()
    finally:
        rig.close()
    v = verdict(report)
    assert report["loop"]["first_in_control_s"] == pytest.approx(0.301)  # (0.3: a jump)
    assert v.cause is Cause.FAULT and v.line == (
        "fault: 301 of 1000 cycles out of control, not before 0.30 s: "
        "implausible_samples.range 300, implausible_samples.jump 1 (the timing before it "
        "was clean)")


class LoopBus:
    """The gateway's bus for :meth:`GatewayNode.run` itself in simulated time: ``recv``
    hands over what the emulator sent at its period's start; with nothing waiting the
    time runs on by the timeout, and at each period's start the emulator takes what the
    gateway answered, advances and sends. ``interrupt_at_s``: the stop event set then
    (SIGINT); ``plant_dies_at_s``: from then the emulator sends nothing (killed)."""

    def __init__(self, rig, stop, interrupt_at_s=None, plant_dies_at_s=None):
        self.rig, self.stop = rig, stop
        self.interrupt_at_s, self.plant_dies_at_s = interrupt_at_s, plant_dies_at_s
        self.waiting = []
        self.next_t = 0.0
        self.periods = 0

    def send(self, msg, timeout=None):
        self.rig.gateway_bus.send(msg, timeout)

    def recv(self, timeout=None):
        clock = self.rig.clock
        if not self.waiting and timeout and clock.t + timeout >= self.next_t:
            clock.t = self.next_t
            self._period()
        if self.waiting:
            msg = self.waiting.pop(0)
            clock.t = max(clock.t, msg.timestamp) + COMPUTE_S
            return msg
        clock.t += timeout or 0.0
        return None

    def _period(self):
        rig, em, t = self.rig, self.rig.emulator, self.next_t
        self.next_t += rig.period_s
        if self.interrupt_at_s is not None and t >= self.interrupt_at_s:
            self.stop.set()
        if self.plant_dies_at_s is not None and t >= self.plant_dies_at_s:
            return
        if self.periods:
            while (m := rig.plant_bus.recv(timeout=0)) is not None:
                m.timestamp = t
                em.on_message(m)
            em.advance()
        self.periods += 1
        em.send_samples()
        while (m := rig.gateway_bus.recv(timeout=0)) is not None:
            m.timestamp = t + 50e-6
            self.waiting.append(m)


def _run_loop(duration_s=20.0, **kw):
    """A rig's gateway through its own run loop (``LoopBus``): the rig and the report."""
    rig = SimRig(options=GatewayOptions(duration_s=duration_s))
    stop = threading.Event()
    rig.node.bus = LoopBus(rig, stop, **kw)
    try:
        report = rig.node.run(stop)
    finally:
        rig.close()
    return rig, report


def test_an_interrupted_run_says_so_with_its_own_duration():
    """SIGINT at 0.67 s of a 20 s run: the report said duration_s 20.0 and nothing of
    the interrupt, and the verdict blamed the CPU."""
    rig, report = _run_loop(interrupt_at_s=0.67)
    assert report["interrupted"] is True and report["stopped_early"] == "interrupted"
    assert report["error"] is None
    assert report["duration_s"] == pytest.approx(0.67, abs=2e-3)
    assert report["duration_requested_s"] == 20.0
    assert report["loop"]["first_events_s"]["interrupted"] == pytest.approx(0.67, abs=2e-3)
    v = verdict(report)
    assert v.cause is Cause.INTERRUPTED
    assert v.line.startswith("interrupted at 0.67 s of 20 s (SIGINT or SIGTERM); "
                             "before it: healthy: max |e|"), v.line
    # A run of its whole duration is not interrupted, driven the same way.
    rig, report = _run_loop(duration_s=0.3)
    assert report["interrupted"] is False and report["duration_s"] == pytest.approx(0.3)
    assert verdict(report).healthy


def test_a_plant_killed_in_realtime_mode_is_named_before_any_cpu_starvation():
    """The plant killed at 1.0 s: stale frames, the safe state, the give-up 5 s later.
    The verdict led with CPU starvation (stale frames before the safe state)."""
    rig, report = _run_loop(plant_dies_at_s=1.0)
    assert report["plant_clock"] == "realtime"
    assert report["error"].startswith("no sensor sample for 5.0 s")
    assert report["stopped_early"] == "plant_gone" and not report["interrupted"]
    assert report["duration_s"] == pytest.approx(1.0, abs=2e-3)
    first = report["loop"]["first_events_s"]
    assert first["stale"] <= first["safe_state"] < first["error"]  # what misled it
    v = verdict(report)
    assert v.cause is Cause.PLANT_GONE
    assert v.line.startswith("plant gone: no fresh sensor frame after 1.00 s, then "
                             "stopped: no sensor sample for 5.0 s"), v.line
    assert v.line.endswith("(the run was clean before it)") and "cpu" not in v.line
