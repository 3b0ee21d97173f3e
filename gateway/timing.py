"""Loop timing and frame health checks; pure: every method takes the time as an argument.

For each message the gateway reads, :class:`FrameMonitor` checks the received period
and jitter against the DBC cycle time, the alive counter and staleness (no fresh frame
for ``timeout_cycles`` cycle times, like opendbc's CANParser or CANoe's timeout checks).
The counter check follows AUTOSAR E2E profile 2's receiver: a step of 1 is OK, a step of
2 .. ``MAX_DELTA_COUNTER`` means frames were lost (the frame is used, the gap booked), a
step of 0 is a repeat, and a larger step within two cycle times of the last frame an
older frame arriving late; neither is fresh data, so they are dropped and do not reset
the stale timer. A larger step after a longer gap is a jump over lost frames.
:class:`LoopStats` keeps the per-cycle compute time, latency, deadline misses and late
reads. What the loop does about it (sample checks, the supervisor, the command's soft
limits) is :mod:`gateway.supervision`.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from hydraulic_hil_dbc.e2e import COUNTER_MODULO

from .config import TIMEOUT_CYCLES  # noqa: F401  (the node's, the replay's)


#: How fast (s per s) the quickest read of a sample may drift up (LoopStats.on_read): a
#: time stamp clock 1000 ppm off the host's still reads as no delay.
READ_FLOOR_DRIFT = 1e-3

#: Largest alive-counter step still taken as "frames lost" rather than "out of order".
MAX_DELTA_COUNTER = 7
FRAME_OK, FRAME_LOST, FRAME_REPEAT, FRAME_OLD = "ok", "lost", "repeat", "old"


def percentiles_us(samples: array | list[float]) -> dict[str, float | None]:
    """``p50``, ``p99`` and ``max`` of samples given in seconds, in microseconds."""
    if len(samples) == 0:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(samples, dtype=float) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


@dataclass
class _Track:
    name: str
    cycle_s: float
    timeout_s: float
    last_t: float | None = None
    last_counter: int | None = None
    frames: int = 0
    counter_jumps: int = 0  # gaps not explained by frames discarded here
    frames_lost: int = 0
    repeats: int = 0
    out_of_order: int = 0
    discarded: int = 0  # since the last good frame (bad CRC, DLC): not lost, rejected
    stale: bool = True  # nothing received yet
    stale_events: int = 0
    periods: array = field(default_factory=lambda: array("d"))


class FrameMonitor:
    """Per-message period, counter and staleness checks."""

    def __init__(self, cycles_s: dict[int, tuple[str, float]], timeout_cycles: float) -> None:
        self.tracks = {fid: _Track(name, c, timeout_cycles * c)
                       for fid, (name, c) in cycles_s.items()}
        self._quiet_from = -math.inf  # see excuse()

    def set_timeout(self, frame_id: int, timeout_s: float) -> None:
        self.tracks[frame_id].timeout_s = timeout_s

    def on_frame(self, frame_id: int, t_s: float, counter: int) -> str:
        """Book a frame that passed its CRC, received at ``t_s``; return its verdict.

        Returns
        -------
        str
            ``FRAME_OK`` or ``FRAME_LOST`` (fresh: use it), ``FRAME_REPEAT`` or
            ``FRAME_OLD`` (not fresh: drop it).
        """
        tr = self.tracks[frame_id]
        verdict = FRAME_OK
        if tr.last_counter is not None:
            delta = (counter - tr.last_counter) % COUNTER_MODULO
            if delta == 0:
                tr.repeats += 1
                return FRAME_REPEAT
            if delta > MAX_DELTA_COUNTER and t_s - tr.last_t < 2 * tr.cycle_s:
                tr.out_of_order += 1
                return FRAME_OLD
            if delta - 1 > tr.discarded:
                tr.counter_jumps += 1
                tr.frames_lost += delta - 1 - tr.discarded
                verdict = FRAME_LOST
            tr.periods.append(t_s - tr.last_t)
        tr.discarded = 0
        tr.last_t, tr.last_counter = t_s, counter
        tr.frames += 1
        tr.stale = False
        return verdict

    def on_discard(self, frame_id: int) -> None:
        """A frame of this message arrived but was rejected (CRC, length): not a loss."""
        self.tracks[frame_id].discarded += 1

    def excuse(self, t_s: float) -> None:
        """This process did not run until ``t_s``, or (lockstep) sent the command the
        plant steps on at ``t_s``: the plant waited with it, and silence is counted from
        ``t_s`` on, for every message heard before."""
        self._quiet_from = max(self._quiet_from, t_s)

    def check(self, t_s: float) -> set[int]:
        """The messages stale at ``t_s``; a fresh-to-stale change counts one stale event."""
        stale = set()
        for fid, tr in self.tracks.items():
            if tr.last_t is None or t_s - max(tr.last_t, self._quiet_from) > tr.timeout_s:
                if not tr.stale:
                    tr.stale = True
                    tr.stale_events += 1
                stale.add(fid)
        return stale

    def summary(self) -> dict[str, dict]:
        out = {}
        for tr in self.tracks.values():
            p = np.asarray(tr.periods) if len(tr.periods) else None
            out[tr.name] = {
                "frames": tr.frames,
                "cycle_time_us": tr.cycle_s * 1e6,
                "period_us": percentiles_us(tr.periods),
                "period_mean_us": None if p is None else float(p.mean() * 1e6),
                "jitter_us": None if p is None else float(np.std(p) * 1e6),
                "counter_jumps": tr.counter_jumps,
                "frames_lost": tr.frames_lost,
                "counter_repeats": tr.repeats,
                "out_of_order": tr.out_of_order,
                "stale_events": tr.stale_events,
                "timeout_us": tr.timeout_s * 1e6,
            }
        return out


@dataclass
class LoopStats:
    """Per control cycle: compute time, latency (sensor frame received -> command sent)."""

    period_s: float
    cycles: int = 0
    deadline_misses: int = 0
    compute_s: array = field(default_factory=lambda: array("d"))
    latency_s: array = field(default_factory=lambda: array("d"))
    cycle_period_s: array = field(default_factory=lambda: array("d"))
    #: Per sample: how much longer than the quickest its Encoder frame waited between
    #: its arrival (the bus's time stamp) and the loop reading it (s): time spent
    #: waiting for a CPU.
    read_delay_s: array = field(default_factory=lambda: array("d"))
    reads_late: int = 0  # samples read more than half a period late
    _last_cycle_t: float | None = None
    _read_floor: tuple[float, float] | None = None  # (quickest delay, when)

    def on_read(self, delay_s: float, now_s: float) -> bool:
        """Book how long a sample's first frame waited to be read (``now_s`` minus its
        time stamp, s); True when more than half a period beyond the quickest: the
        process did not get a CPU in time (it was starved).

        The quickest read so far is the floor, so that an interface whose time stamps
        run on a clock of its own (an offset, a slow drift: the floor may rise by
        :data:`READ_FLOOR_DRIFT` s per s) is judged by the delay, not the offset."""
        floor = self._read_floor
        if floor is None or delay_s <= floor[0] + READ_FLOOR_DRIFT * (now_s - floor[1]):
            self._read_floor = floor = (delay_s, now_s)
        excess = delay_s - floor[0]
        self.read_delay_s.append(excess)
        late = excess > 0.5 * self.period_s
        if late:
            self.reads_late += 1
        return late

    def on_cycle(self, rx_t_s: float, tx_t_s: float, compute_s: float,
                 check_deadline: bool = True) -> bool:
        """Book one cycle; return True if its command missed the deadline (one period)."""
        self.cycles += 1
        self.compute_s.append(compute_s)
        latency = tx_t_s - rx_t_s
        self.latency_s.append(latency)
        if self._last_cycle_t is not None:
            self.cycle_period_s.append(rx_t_s - self._last_cycle_t)
        self._last_cycle_t = rx_t_s
        missed = check_deadline and latency > self.period_s
        if missed:
            self.deadline_misses += 1
        return missed
