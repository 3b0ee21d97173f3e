"""What a run's report says, in one line: healthy, or what went wrong first and why.

Pure: :func:`verdict` reads the report of :meth:`gateway.node.GatewayNode.report` (the
``report.json`` of ``gateway run`` and ``gateway demo``) and nothing else.

It is computed from what happened, in this order:

1. *never in control*: the loop never left init (every sample implausible, none at
   all), whatever else the report says;
2. *stopped early*: interrupted (SIGINT, SIGTERM), a StopRequest, the plant gone (no
   fresh sensor frame for ``give_up_s``), or the give-up on frames that came but made
   no complete sample; the line leads with it and then says what came before;
3. *faults*, named by the report's counters (``implausible_samples.range``,
   ``crc_errors``, ...), or the timing that preceded them (below);
4. *timing* without a fault;
5. *sensor corrected*: in control, but a pressure reading stepped or drifted and its offset was
   taken out (:class:`gateway.supervision.PressureSteps`): the transmitter needs a look;
6. *healthy*: only where the loop was in control for the whole run (a report without
   the in-control counts, an older one, is judged on the rest).

Within 3, the order of events decides the cause. On a real-time loop a starved CPU shows
first as timing: commands sent after their deadline, sensor samples whose halves arrive
apart (late), frames that stop coming for a while (stale), samples lost. What follows is
a consequence, not a cause: a valve that missed its commands reports that it did not
follow, the supervisor enters its safe state. So a fault that timing trouble preceded is
named as CPU starvation (or a bus that does not keep its cycle), with the hint to run
the plant in lockstep on a busy machine; a fault with clean timing before it is named as
itself. A bus that cannot carry the loop (its messages need more than the bitrate, or a
modelled wire's queue overflowed) explains both, and is named first. Timing trouble
without a fault is CPU starvation where this process read its samples late (it waited
for a CPU), and degraded timing otherwise (a bus or a peer that does not keep its
cycle).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, Mapping

#: A share of deadline misses above this is trouble (a loop may miss one now and then).
MISS_SHARE_LIMIT = 0.01
#: A share of samples lost (or dropped as late: their halves arrived apart) above this
#: is trouble.
LOST_SHARE_LIMIT = 0.01

#: Steal above this share of the machine's CPU time is named beside timing trouble: a
#: virtual machine's host took the CPUs away, which no priority inside it prevents.
STEAL_LIMIT_PERCENT = 1.0

#: The timing events of ``report["loop"]["first_events_s"]``, in the words of the verdict.
TIMING_EVENTS = {"deadline_miss": "deadline misses", "late_sample": "late samples",
                 "stale": "stale sensor frames", "samples_lost": "samples lost",
                 "read_late": "samples read late"}
#: The faults, in the same words.
FAULT_EVENTS = {"valve_fault": "the valve fault", "safe_state": "the safe state",
                "error": "the stop"}
#: The counters of ``report["loop"]`` that name a sensor, supply, valve or frame fault,
#: in the order a verdict names them (``a.b``: ``loop["a"]["b"]``). Timing's own counts
#: (stale frames, late and lost samples) are :func:`_timing`'s.
FAULT_COUNTERS = ("sensor_steps.pressure_a", "sensor_steps.pressure_b",
                  "sensor_drifts.pressure_a", "sensor_drifts.pressure_b",
                  "implausible_samples.range", "implausible_samples.jump",
                  "implausible_samples.stuck", "supply_low_events", "valve_faults",
                  "valve_lost_events", "valve_dtc_events", "address_lost_events",
                  "crc_errors", "counter_jumps", "counter_repeats", "out_of_order",
                  "incomplete_samples", "sample_timeouts", "wrong_dlc",
                  "malformed_frames")

BUS_HINT = ("a slower loop (a DBC with longer cycle times: docs/deploying.md, device "
            "profiles), fewer or shorter frames, or a faster bus")

LOCKSTEP_HINT = ("on a busy machine run the plant in lockstep (--mode lockstep: it waits "
                 "for each command, so no deadline can be missed), or give the loop a "
                 "quiet CPU (--realtime, --cpu; docs/deploying.md)")


class Cause(Enum):
    """What a run's verdict names."""

    HEALTHY = "healthy"
    NEVER_IN_CONTROL = "never in control"  # the loop never left init
    INTERRUPTED = "interrupted"  # SIGINT or SIGTERM before the duration passed
    STOPPED = "stopped on request"  # a StopRequest frame
    PLANT_GONE = "plant gone"  # no fresh sensor frame for give_up_s: stopped
    NO_SAMPLE = "no complete sample"  # fresh frames, but no sample for give_up_s: stopped
    BUS_OVERLOAD = "bus overload"  # the messages do not fit the bitrate
    CPU_STARVATION = "cpu starvation"
    FAULT = "fault"  # the run's own error or safe states, with clean timing before them
    SENSOR_CORRECTED = "sensor corrected"  # in control, a transmitter's offset taken out
    DEGRADED = "degraded"  # no fault, but the timing was not clean (and not this CPU's)


@dataclass(frozen=True)
class Verdict:
    cause: Cause
    line: str  # one line for a person: "healthy: ..." or "<cause>: ..."
    hint: str | None = None

    @property
    def healthy(self) -> bool:
        return self.cause is Cause.HEALTHY


def _timing(loop: Mapping[str, Any]) -> list[str]:
    """The timing trouble of the run, as phrases (empty: clean)."""
    cycles = max(1, int(loop.get("cycles") or 0))
    out = []
    misses = int(loop.get("deadline_misses") or 0)
    if misses / cycles > MISS_SHARE_LIMIT:
        out.append(f"{misses} deadline misses ({100 * misses / cycles:.1f} % of cycles)")
    read_late = int(loop.get("samples_read_late") or 0)
    if _read_late(loop):
        worst = (loop.get("read_delay_us") or {}).get("max") or 0.0
        out.append(f"{read_late} samples read late, up to {worst / 1e3:.1f} ms (the gateway "
                   "waited for a CPU)")
    late = int(loop.get("late_samples") or 0)
    if late / cycles > LOST_SHARE_LIMIT:
        out.append(f"{late} late samples")
    stale = int(loop.get("stale_events") or 0)
    if stale:
        out.append(f"{stale} stale sensor frames")
    lost = int(loop.get("samples_lost") or 0)
    if lost / cycles > LOST_SHARE_LIMIT:
        out.append(f"{lost} samples lost")
    period = loop.get("period_us") or {}
    if period.get("p50") and period.get("p99") and period["p99"] > 2.0 * period["p50"]:
        out.append(f"period p99 {period['p99'] / 1e3:.2f} ms against "
                   f"{period['p50'] / 1e3:.2f} ms")
    return out


def _read_late(loop: Mapping[str, Any]) -> bool:
    """Whether more than :data:`MISS_SHARE_LIMIT` of the samples were read more than half
    a period after they arrived: the gateway's own process waited for a CPU."""
    cycles = max(1, int(loop.get("cycles") or 0))
    return int(loop.get("samples_read_late") or 0) / cycles > MISS_SHARE_LIMIT


def _bus(report: Mapping[str, Any]) -> list[str]:
    """Why the bus could not carry the loop, as phrases (empty: it could, or unknown):
    the DBC's messages need more than the bitrate (``bus.planned_load``), a modelled
    wire's transmit queue overflowed (``bus.wire``), the gateway's own sends failed."""
    bus = report.get("bus") or {}
    plan, wire = bus.get("planned_load"), bus.get("wire")
    out = []
    if plan is not None and not plan.get("fits", True):
        out.append(f"the DBC's messages need {plan['load_percent']:.0f} % of "
                   f"{plan['bitrate_bps'] / 1e3:g} kbit/s")
    refused = 0 if wire is None else \
        int(wire.get("queue_full") or 0) + int(wire.get("queue_full_other") or 0)
    if refused:
        out.append(f"{refused} frames refused by full transmit queues")
    tx = int((report.get("loop") or {}).get("tx_errors") or 0)
    if out and tx:
        out.append(f"{tx} of the gateway's sends failed")
    return out


def _count(loop: Mapping[str, Any], key: str) -> int:
    v: Any = loop
    for part in key.split("."):
        v = v.get(part) if isinstance(v, Mapping) else None
    return int(v or 0)


def _faults(loop: Mapping[str, Any]) -> list[str]:
    """The fault counters that are not zero, by name: ``"crc_errors 12"``."""
    return [f"{key} {n}" for key in FAULT_COUNTERS if (n := _count(loop, key))]


def _out_of_control(loop: Mapping[str, Any]) -> str | None:
    """Why the loop was not in control for the whole run, as a phrase (None: it was,
    or the report does not say)."""
    cycles, inside = loop.get("cycles"), loop.get("cycles_in_control")
    if cycles is None or inside is None or int(inside) >= int(cycles):
        return None
    out = int(cycles) - int(inside)
    first = loop.get("first_in_control_s")
    late = f", not before {first:.2f} s" if first else ""
    end = "" if loop.get("in_control_at_end", True) else ", nor at the end"
    return f"{out} of {int(cycles)} cycles out of control{late}{end}"


def _first(first: Mapping[str, float], kinds: Mapping[str, str]) -> tuple[str, float] | None:
    seen = [(t, name) for name, t in first.items() if name in kinds and t is not None]
    if not seen:
        return None
    t, name = min(seen)
    return name, float(t)


def verdict(report: Mapping[str, Any]) -> Verdict:
    """The verdict on one run's report (see the module docstring)."""
    loop = report.get("loop") or {}
    early = report.get("stopped_early") or ("interrupted" if report.get("interrupted")
                                            else None)
    first = loop.get("first_events_s") or {}
    error = report.get("error")
    if loop.get("cycles_in_control") is not None and int(loop["cycles_in_control"]) == 0:
        cycles = int(loop.get("cycles") or 0)
        why = ", ".join(_faults(loop)) or "no counter says why"
        what = ["no sensor sample" if not cycles else
                f"none of {cycles} samples taken in control: {why}"]
        if early == "interrupted":
            what.append(f"interrupted at {_ran(report):.2f} s")
        elif error:
            what.append(f"stopped: {error}")
        elif report.get("stop_request") is not None:
            what.append(f"stopped on request (reason {report['stop_request']})")
        return Verdict(Cause.NEVER_IN_CONTROL, f"never in control: {'; '.join(what)}")
    if early == "interrupted" or (report.get("stop_request") is not None and not error):
        rest = _judge(report, None)
        if early == "interrupted":
            cause, lead = Cause.INTERRUPTED, (
                f"interrupted at {_ran(report):.2f} s of {_requested(report)} (SIGINT or "
                f"SIGTERM)")
        else:
            cause, lead = Cause.STOPPED, (f"stopped on request (StopRequest reason "
                                          f"{report['stop_request']}) at "
                                          f"{_ran(report):.2f} s")
        return Verdict(cause, f"{lead}; before it: {rest.line}", rest.hint)
    if early in ("plant_gone", "no_sample"):
        last = loop.get("last_sample_s")
        last = float(report.get("duration_s") or 0.0) if last is None else float(last)
        before = sorted((t, name) for name, t in first.items()
                        if name in TIMING_EVENTS or name in FAULT_EVENTS
                        if t is not None and t < last)
        earlier = "; before it: " + ", ".join(
            f"{TIMING_EVENTS.get(n) or FAULT_EVENTS[n]} from {t:.2f} s"
            for t, n in before) if before else " (the run was clean before it)"
        if early == "plant_gone":
            return Verdict(Cause.PLANT_GONE,
                           f"plant gone: no fresh sensor frame after {last:.2f} s, then "
                           f"stopped: {error}{earlier}",
                           "is the plant emulator (or the machine's sensors) still running?")
        named = ", ".join(_faults(loop)) or "no counter says why"
        return Verdict(Cause.NO_SAMPLE,
                       f"no complete sample after {last:.2f} s though sensor frames came "
                       f"({named}), then stopped: {error}{earlier}")
    return _judge(report, error)


def _ran(report: Mapping[str, Any]) -> float:
    """The run's sample time (s): how far it came (``first_events_s`` is the wall's in
    a realtime run, and a starved plant's samples fall behind the wall)."""
    return float(report.get("duration_s") or 0.0)


def _requested(report: Mapping[str, Any]) -> str:
    want = report.get("duration_requested_s")
    return "the run" if want is None else f"{float(want):g} s"


def _judge(report: Mapping[str, Any], error: str | None) -> Verdict:
    """Steps 3 to 6 of the module docstring: faults, timing, sensor corrected, healthy."""
    loop = report.get("loop") or {}
    safe = int(loop.get("safe_state_entries") or 0)
    lockstep = report.get("plant_clock") == "lockstep"
    trouble = [] if lockstep else _timing(loop)
    steal = (report.get("realtime") or {}).get("host_steal_percent")
    if trouble and steal is not None and steal > STEAL_LIMIT_PERCENT:
        trouble.append(f"the host took {steal:.1f} % of this machine's CPU time (steal: "
                       f"a virtual machine's CPUs given to others)")
    first = loop.get("first_events_s") or {}
    timing_at = _first(first, TIMING_EVENTS)
    fault_at = _first(first, FAULT_EVENTS)
    outside = _out_of_control(loop)
    what = f"stopped: {error}" if error else \
        f"{safe} safe-state entr{'y' if safe == 1 else 'ies'}" if safe else outside
    named = _faults(loop)
    if what is not None and named:  # the cause, by the counters' names
        what = f"{what}: {', '.join(named)}"
    overload = _bus(report)
    if overload and (what is not None or trouble):  # the bus explains what followed
        then = "; ".join(x for x in (", ".join(trouble), what) if x)
        return Verdict(Cause.BUS_OVERLOAD, f"bus overload, not a machine fault: "
                                           f"{', '.join(overload)}; then {then}", BUS_HINT)
    if what is not None:
        starved = bool(trouble) and timing_at is not None and \
            (fault_at is None or timing_at[1] <= fault_at[1])
        if starved:
            then = f" ({FAULT_EVENTS[fault_at[0]]} at {fault_at[1]:.2f} s)" if fault_at else ""
            return Verdict(Cause.CPU_STARVATION,
                           f"cpu starvation, not a machine fault: {', '.join(trouble)}, "
                           f"from {timing_at[1]:.2f} s; then {what}{then}", LOCKSTEP_HINT)
        clean = "" if trouble else " (the timing before it was clean)"
        return Verdict(Cause.FAULT, f"fault: {what}{clean}")
    if trouble:
        if _read_late(loop):  # this process itself waited for a CPU: name it
            return Verdict(Cause.CPU_STARVATION,
                           f"cpu starvation (no fault followed): {', '.join(trouble)}",
                           LOCKSTEP_HINT)
        return Verdict(Cause.DEGRADED, f"degraded timing: {', '.join(trouble)}",
                       LOCKSTEP_HINT)
    tr = report.get("tracking") or {}
    e = tr.get("max_abs_error_rad")
    err = f"max |e| {e:.2e} rad, " if e is not None else ""
    stepped = [n for n in named if n.startswith(("sensor_steps.", "sensor_drifts."))]
    if stepped:
        offsets = loop.get("pressure_offsets_pa") or {}
        left = ", ".join(f"{k} {v / 1e3:+.0f} kPa" for k, v in offsets.items() if v)
        found = [first[k] for k in ("sensor_step", "sensor_drift") if first.get(k) is not None]
        at = min(found) if found else None
        return Verdict(Cause.SENSOR_CORRECTED,
                       f"sensor corrected: {', '.join(stepped)}"
                       + ("" if at is None else f", first at {at:.2f} s")
                       + f" (offsets at the end: {left or 'none'}); in control, {err}"
                       f"{int(loop.get('deadline_misses') or 0)} deadline misses",
                       "a pressure reading stepped or drifted against the flow model and "
                       "its offset was taken out: check that transmitter's zero")
    rode = f"; in control through {', '.join(named)}" if named else ""
    return Verdict(Cause.HEALTHY, f"healthy: {err}{int(loop.get('deadline_misses') or 0)} "
                                  f"deadline misses, no safe state{rode}")
