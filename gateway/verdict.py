"""What a run's report says, in one line: healthy, or what went wrong first and why.

Pure: :func:`verdict` reads the report of :meth:`gateway.node.GatewayNode.report` (the
``report.json`` of ``gateway run`` and ``gateway demo``) and nothing else.

The order of events decides the cause. On a real-time loop a starved CPU shows first as
timing: commands sent after their deadline, sensor samples whose halves arrive apart
(late), frames that stop coming for a while (stale), samples lost. What follows is a
consequence, not a cause: a valve that missed its commands reports that it did not
follow, the supervisor enters its safe state. So a fault that timing trouble preceded is
named as CPU starvation (or a bus that does not keep its cycle), with the hint to run the
plant in lockstep on a busy machine; a fault with clean timing before it is named as
itself. A bus that cannot carry the loop (its messages need more than the bitrate, or a
modelled wire's queue overflowed) explains both, and is named first. Timing trouble
without a fault is CPU starvation where this process read its
samples late (it waited for a CPU), and degraded timing otherwise (a bus or a peer that
does not keep its cycle).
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

BUS_HINT = ("a slower loop (a DBC with longer cycle times: docs/deploying.md, device "
            "profiles), fewer or shorter frames, or a faster bus")

LOCKSTEP_HINT = ("on a busy machine run the plant in lockstep (--mode lockstep: it waits "
                 "for each command, so no deadline can be missed), or give the loop a "
                 "quiet CPU (--realtime, --cpu; docs/deploying.md)")


class Cause(Enum):
    """What a run's verdict names."""

    HEALTHY = "healthy"
    BUS_OVERLOAD = "bus overload"  # the messages do not fit the bitrate
    CPU_STARVATION = "cpu starvation"
    FAULT = "fault"  # the run's own error or safe states, with clean timing before them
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


def _first(first: Mapping[str, float], kinds: Mapping[str, str]) -> tuple[str, float] | None:
    seen = [(t, name) for name, t in first.items() if name in kinds and t is not None]
    if not seen:
        return None
    t, name = min(seen)
    return name, float(t)


def verdict(report: Mapping[str, Any]) -> Verdict:
    """The verdict on one run's report (see the module docstring)."""
    loop = report.get("loop") or {}
    error = report.get("error")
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
    what = f"stopped: {error}" if error else \
        f"{safe} safe-state entr{'y' if safe == 1 else 'ies'}" if safe else None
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
    return Verdict(Cause.HEALTHY, f"healthy: {err}{int(loop.get('deadline_misses') or 0)} "
                                  f"deadline misses, no safe state")
