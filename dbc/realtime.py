"""Real-time scheduling for either process: SCHED_FIFO, locked memory, one CPU, and
whether polling the bus may replace sleeping.

Both the gateway and the plant emulator take ``--realtime[=PRIO]`` and ``--cpu N``
(:func:`add_arguments`) and apply them with :func:`apply` once they are built, just
before their loop: the start-up (imports, numba's compilation) runs at normal priority.
What is in force goes into the run's report (:meth:`RealtimeState.as_dict`).

The rule for busy polling (:func:`busy_poll_refusal`, pure): at normal priority the
kernel's fair scheduler shares a polling process's core with everything else, so
polling costs a core's worth of CPU time and nothing more. Under SCHED_FIFO a process
that never sleeps keeps its core from every normal process, and the kernel's real-time
throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 950000 of 1000000 us by default)
then stops it for the rest of each second: 50 ms without a command. So under
SCHED_FIFO polling is kept only on a core of its own (``--cpu N`` on a CPU the kernel
keeps free, ``isolcpus=N``) with throttling off (``sched_rt_runtime_us = -1``);
otherwise the process sleeps between frames, with a warning that says why (on a 2-core
machine with other load, a FIFO poller missed 4.6 % of its deadlines and stopped; a FIFO
sleeper 0.06 %).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import math
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import HilError

#: SCHED_FIFO priority for ``--realtime`` without a value: at the level of a PREEMPT_RT
#: kernel's interrupt threads (50 by default), so that the CAN interface's interrupt
#: thread still delivers the frames the loop waits for.
DEFAULT_PRIORITY = 50

#: How to grant the privilege, for the error that says it is missing.
HOW_TO_GRANT = (
    "grant it with one of: `sudo setcap cap_sys_nice,cap_ipc_lock+ep "
    "$(readlink -f $(command -v python3))`; an rtprio line in /etc/security/limits.conf "
    "(`@realtime - rtprio 80` and `@realtime - memlock unlimited`, then log in again); "
    "or a systemd unit with LimitRTPRIO=80, LimitMEMLOCK=infinity and CPUAffinity= "
    "(docs/examples/hil-gateway.service)")

#: In lockstep, a wake-up later than this fraction of the lockstep timeout past the
#: one asked for is a stall of the process or of the whole machine (a virtual machine
#: under emulation stops for hundreds of ms now and then, its kernel timers with it):
#: the peer waited through it too, so it is not the peer's silence.
LOCKSTEP_STALL_FRACTION = 0.2


def lockstep_stall_s(slept_s: float, asked_s: float, timeout_s: float) -> float:
    """How long a lockstep process was stalled in one wake-up, or 0.0 (pure).

    Parameters
    ----------
    slept_s : float
        Wall time from the process's last wake-up to this one (s).
    asked_s : float
        The wait it asked for in between (s).
    timeout_s : float
        Its lockstep timeout: this much wall time without the peer is silence (s).

    Returns
    -------
    float
        ``slept_s - asked_s`` when that exceeds :data:`LOCKSTEP_STALL_FRACTION` of
        ``timeout_s`` (the process then counts the peer's silence from this wake-up
        on), else 0.0.
    """
    stall = slept_s - asked_s
    return stall if stall > LOCKSTEP_STALL_FRACTION * timeout_s else 0.0


_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
_RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")
_ISOLATED = Path("/sys/devices/system/cpu/isolated")
_PROC_STAT = Path("/proc/stat")


class RealtimeError(HilError, ValueError):
    """A ``--realtime`` or ``--cpu`` request that cannot be met (each CLI reports it as
    its own one-line error)."""


@dataclass(frozen=True)
class RealtimeRequest:
    """What the command line asked for."""

    priority: int | None = None  # SCHED_FIFO priority 1..99; None: normal scheduling
    cpu: int | None = None  # run on this CPU only; None: wherever the kernel likes
    busy_poll: bool = False  # poll the bus instead of sleeping between frames
    # sleep until this long (s) before the next frame is due, then poll for it
    wake_early_s: float = 0.0


@dataclass(frozen=True)
class RealtimeState:
    """What is in force once :func:`apply` ran: for the report."""

    policy: str = "SCHED_OTHER"
    priority: int = 0
    cpus: tuple[int, ...] = ()
    memory_locked: bool = False
    busy_poll: bool = False
    wake_early_s: float = 0.0
    rt_runtime_us: int | None = None  # the kernel's RT throttling (-1: off)
    rt_period_us: int | None = None
    isolated_cpus: tuple[int, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)
    #: The thread's CPUs before ``--cpu`` pinned it (for :func:`release`; not reported).
    cpus_before: tuple[int, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, "priority": self.priority, "cpus": list(self.cpus),
                "memory_locked": self.memory_locked, "busy_poll": self.busy_poll,
                "wake_early_us": self.wake_early_s * 1e6,
                "rt_throttling_us": None if self.rt_runtime_us is None else
                [self.rt_runtime_us, self.rt_period_us],
                "isolated_cpus": list(self.isolated_cpus), "warnings": list(self.warnings)}


def parse_steal_s(stat: str, ticks_per_s: float) -> float | None:
    """The steal time of ``/proc/stat``'s text (its first line, all CPUs), in s: CPU
    time the hypervisor gave to others while this virtual machine's CPUs wanted it. No
    priority inside the machine gets it back: a loop that stalls through it is starved
    by the host, not by a process beside it. None where the line has no such column
    (before Linux 2.6.11) or is not a ``cpu`` line."""
    fields = stat.split("\n", 1)[0].split()
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    try:
        return int(fields[8]) / ticks_per_s
    except ValueError:
        return None


def steal_s() -> float | None:
    """:func:`parse_steal_s` of this machine now; None where there is no ``/proc/stat``
    (not Linux)."""
    try:
        return parse_steal_s(_PROC_STAT.read_text(), os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError):
        return None


def steal_percent(steal0_s: float | None, steal1_s: float | None,
                  wall_s: float) -> float | None:
    """The host's steal between two :func:`steal_s` readings ``wall_s`` apart, in percent
    of this machine's CPU time over it (all CPUs); None where either is unknown."""
    if steal0_s is None or steal1_s is None or wall_s <= 0:
        return None
    return 100.0 * max(0.0, steal1_s - steal0_s) / (wall_s * (os.cpu_count() or 1))


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """The kernel's CPU list format (``"0-2,5"``) as a sorted tuple; ``""``: none.

    Raises
    ------
    ValueError
        On anything else.
    """
    cpus: set[int] = set()
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        a, b = int(lo), int(hi) if hi else int(lo)
        if a < 0 or b < a:
            raise ValueError(f"bad CPU range {part!r}")
        cpus.update(range(a, b + 1))
    return tuple(sorted(cpus))


def wake_early_refusal(wake_early_s: float, period_s: float) -> str | None:
    """Why ``--wake-early`` (s) cannot serve a loop of ``period_s``, or None: it must be
    0 or more and under half the period (the poll window is twice it)."""
    if 0.0 <= wake_early_s < 0.5 * period_s:
        return None
    return (f"wake-early must be 0 or more and under half the period "
            f"({0.5e6 * period_s:g} us), got {wake_early_s * 1e6:g} us")


def busy_poll_refusal(priority: int | None, cpu: int | None, isolated: tuple[int, ...],
                      rt_runtime_us: int | None) -> str | None:
    """Why a process asked to poll must sleep instead, or None when it may poll.

    Parameters
    ----------
    priority : SCHED_FIFO priority asked for, None for normal scheduling.
    cpu : the one CPU it is pinned to, or None.
    isolated : the CPUs the kernel keeps free of other tasks (``isolcpus``).
    rt_runtime_us : ``sched_rt_runtime_us`` (-1: no throttling; None: unknown).
    """
    if priority is None:
        return None  # the fair scheduler shares the core: polling only costs CPU time
    if cpu is None or cpu not in isolated:
        where = "no --cpu given" if cpu is None else f"CPU {cpu} is not isolated"
        return (f"busy polling off under SCHED_FIFO ({where}): a real-time process that "
                "never sleeps takes its core from everything else on it, the other node "
                "included; it needs a core of its own (isolcpus= and --cpu N)")
    if rt_runtime_us != -1:
        return ("busy polling off under SCHED_FIFO: the kernel throttles real-time tasks "
                f"(sched_rt_runtime_us = {rt_runtime_us}), so a poller that never sleeps "
                "would be stopped for the rest of each second; set it to -1 on a machine "
                "with a core isolated for the loop")
    return None


def choose_cpu(cpu: int | None, allowed: Iterable[int]) -> int:
    """The CPU to run on: ``cpu`` (``--cpu``), which must be one of ``allowed``, or, when
    None, the highest of ``allowed`` (CPU 0 usually serves more of the machine's
    interrupts).

    An in-process run (both nodes threads of one interpreter) takes all its threads to
    this one CPU. The interpreter's lock lets one of them run at a time, so a second CPU
    buys no parallelism; it only makes every hand-over (a frame put on the virtual bus,
    the other thread woken) the wake-up of an idle CPU, which a virtual machine serves
    late. Measured here (2 cores, in-process, 2 kHz, 15 s runs in turns): 0.15-0.40 %
    deadline misses on one CPU against 1.5-3.9 % on two, and 8.5 % against 35.6 %
    beside two CPU hogs.

    Raises
    ------
    RealtimeError
        ``cpu`` is not one of ``allowed``.
    """
    cpus = sorted(allowed)
    if cpu is None:
        return cpus[-1]
    if cpu not in cpus:
        raise RealtimeError(f"--cpu {cpu}: not one of the CPUs this process may use "
                            f"({', '.join(map(str, cpus))})")
    return cpu


#: ``gateway demo --mode auto``: a probe's share of late cycles above which the machine
#: does not hold the period and the demo's plant runs in lockstep (with half the period
#: of CPU a cycle, a quiet 2-core VM here: 0-0.8 %; beside two CPU hogs: 66-96 %).
PROBE_LATE_SHARE = 0.02


@dataclass(frozen=True)
class DeadlineProbe:
    """What :func:`probe_deadlines` found: cycles run, those that started more than one
    period late, the latest start (s)."""

    cycles: int
    late: int
    latest_s: float

    @property
    def late_share(self) -> float:
        return self.late / self.cycles if self.cycles else 0.0

    @property
    def holds(self) -> bool:
        """Whether the machine holds the period (at most :data:`PROBE_LATE_SHARE`)."""
        return self.late_share <= PROBE_LATE_SHARE


def probe_deadlines(period_s: float, duration_s: float, work_s: float,
                    clock=None, sleep=None) -> DeadlineProbe:
    """Run ``duration_s`` of a loop's pattern on this thread: sleep to each period's
    absolute deadline, then spin ``work_s`` of CPU (a cycle's compute); count the
    cycles that start more than one period after their deadline, as a loop's deadline
    misses. What a machine shared with other work gives a loop, before one is run on
    it (``gateway demo --mode auto``). ``clock`` and ``sleep``: ``time.monotonic`` and
    ``time.sleep`` unless given."""
    import time

    clock = clock or time.monotonic
    sleep = sleep or time.sleep
    start = clock()
    n = max(1, int(duration_s / period_s))
    late, latest = 0, 0.0
    for k in range(1, n + 1):
        due = start + k * period_s
        now = clock()
        if due > now:
            sleep(due - now)
        behind = clock() - due
        latest = max(latest, behind)
        late += behind > period_s
        spin_until = clock() + work_s
        while clock() < spin_until:
            pass
    return DeadlineProbe(n, late, latest)


@contextmanager
def pinned(cpu: int) -> Iterator[int]:
    """Run the calling thread on ``cpu`` alone while inside, so that every thread it
    starts meanwhile runs there for its life (a new thread inherits its creator's
    affinity); the calling thread's CPUs are restored on exit."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        yield cpu
    finally:
        os.sched_setaffinity(0, before)


def _read_int(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _isolated() -> tuple[int, ...]:
    try:
        return parse_cpu_list(_ISOLATED.read_text())
    except (OSError, ValueError):
        return ()


def _mlockall() -> str | None:
    """Lock every page in memory, now and later, as it is first touched (MCL_ONFAULT:
    what the loop uses stays resident, and the libraries' untouched reservations, some
    400 MB in a gateway here, are not pulled in); the reason it failed, or None."""
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name, use_errno=True)
    except OSError as exc:
        return f"cannot load the C library to lock memory: {exc}"
    ok = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0
    if not ok and ctypes.get_errno() == errno.EINVAL:  # a kernel before 4.4
        ok = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0
    if not ok:
        err = ctypes.get_errno()
        return (f"memory not locked (mlockall: {os.strerror(err)}): page faults may "
                "delay the loop; raise the memlock limit (LimitMEMLOCK=infinity)")
    return None


def check(request: RealtimeRequest) -> None:
    """Refuse what cannot be met on this machine, before anything runs.

    Raises
    ------
    RealtimeError
        A CPU this process may not run on, a priority out of range, a negative or
        non-finite ``--wake-early``.
    """
    if not 0.0 <= request.wake_early_s < math.inf:
        raise RealtimeError(f"--wake-early {request.wake_early_s * 1e6:g}: microseconds, "
                            "0 or more")
    if request.cpu is not None:
        choose_cpu(request.cpu, os.sched_getaffinity(0))
    if request.priority is not None:
        lo, hi = (os.sched_get_priority_min(os.SCHED_FIFO),
                  os.sched_get_priority_max(os.SCHED_FIFO))
        if not lo <= request.priority <= hi:
            raise RealtimeError(f"--realtime {request.priority}: a SCHED_FIFO priority "
                                f"is {lo}..{hi}")


def apply(request: RealtimeRequest) -> RealtimeState:
    """Pin, lock and schedule this process as ``request`` asks; what is in force.

    Raises
    ------
    RealtimeError
        What :func:`check` refuses, or no privilege for SCHED_FIFO (the message says how
        to grant it).
    """
    check(request)
    warnings: list[str] = []
    before = tuple(sorted(os.sched_getaffinity(0)))
    if request.cpu is not None:
        os.sched_setaffinity(0, {request.cpu})
    runtime, period = _read_int(_RT_RUNTIME), _read_int(_RT_PERIOD)
    isolated = _isolated()
    busy_poll = request.busy_poll
    locked = False
    policy, priority = "SCHED_OTHER", 0
    if request.priority is not None:
        if busy_poll:
            why = busy_poll_refusal(request.priority, request.cpu, isolated, runtime)
            if why is not None:
                warnings.append(why)
                busy_poll = False
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(request.priority))
        except PermissionError as exc:
            raise RealtimeError(f"--realtime: not permitted to run under SCHED_FIFO "
                                f"({exc.strerror}); {HOW_TO_GRANT}") from exc
        policy, priority = "SCHED_FIFO", request.priority
        why_not_locked = _mlockall()
        locked = why_not_locked is None
        if why_not_locked:
            warnings.append(why_not_locked)
    return RealtimeState(policy=policy, priority=priority,
                         cpus=tuple(sorted(os.sched_getaffinity(0))), memory_locked=locked,
                         busy_poll=busy_poll, wake_early_s=request.wake_early_s,
                         rt_runtime_us=runtime, rt_period_us=period,
                         isolated_cpus=isolated, warnings=tuple(warnings),
                         cpus_before=before if request.cpu is not None else ())


def release(state: RealtimeState) -> None:
    """Back to normal scheduling after the loop, so that what follows (a report, a plot
    that takes seconds) does not hold a real-time priority, and back to the CPUs the
    thread had before ``--cpu`` (a library caller's thread is not left pinned)."""
    if state.policy == "SCHED_FIFO":
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if state.cpus_before:
        os.sched_setaffinity(0, state.cpus_before)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--realtime[=PRIO]`` and ``--cpu N``, the same on both CLIs."""
    parser.add_argument("--realtime", nargs="?", type=int, const=DEFAULT_PRIORITY,
                        default=None, metavar="PRIO",
                        help="run the loop under SCHED_FIFO at priority PRIO (default "
                             f"{DEFAULT_PRIORITY}) with its memory locked; needs "
                             "CAP_SYS_NICE or an rtprio limit (the error says how)")
    parser.add_argument("--cpu", type=int, default=None, metavar="N",
                        help="run on CPU N only (with --realtime: a core of its own, "
                             "isolcpus=N, lets it poll the bus)")
    parser.add_argument("--wake-early", dest="wake_early_us", type=float, default=0.0,
                        metavar="US",
                        help="sleep until US microseconds before the next frame is due, "
                             "then poll the bus for it (for at most 2 US): no late wake-up "
                             "of an idle CPU when it comes, for a fraction of --busy-poll's "
                             "CPU time (default 0: sleep until a frame comes)")


def request_from(args: argparse.Namespace, busy_poll: bool = False) -> RealtimeRequest:
    """The request of :func:`add_arguments`' options."""
    return RealtimeRequest(priority=getattr(args, "realtime", None),
                           cpu=getattr(args, "cpu", None), busy_poll=busy_poll,
                           wake_early_s=getattr(args, "wake_early_us", 0.0) * 1e-6)
