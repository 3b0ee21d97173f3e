"""Loop timing and frame health checks; pure: every method takes the time as an argument.

For each message the gateway reads, :class:`FrameMonitor` checks the received period
and jitter against the DBC cycle time, the alive counter (each frame must advance it
by exactly one, modulo 16) and staleness (no frame for ``timeout_cycles`` cycle times,
like opendbc's CANParser or CANoe's timeout checks). :class:`LoopStats` keeps the
per-cycle compute time, latency and deadline misses. :class:`Supervisor` turns health
into the gateway mode, with hysteresis on the way back.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

import numpy as np

MODE_INIT, MODE_RUN, MODE_SAFE, MODE_STOPPED = 0, 1, 2, 3
MODE_NAMES = {MODE_INIT: "init", MODE_RUN: "run", MODE_SAFE: "safe", MODE_STOPPED: "stopped"}

FLAG_ENCODER_STALE = 1 << 0
FLAG_PRESSURE_STALE = 1 << 1
FLAG_CRC = 1 << 2
FLAG_COUNTER = 1 << 3
FLAG_DEADLINE = 1 << 4
FLAG_VALVE_STATUS_STALE = 1 << 5
FLAG_INCOMPLETE = 1 << 6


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
    counter_errors: int = 0
    stale: bool = True  # nothing received yet
    stale_events: int = 0
    periods: array = field(default_factory=lambda: array("d"))


class FrameMonitor:
    """Per-message period, counter and staleness checks."""

    def __init__(self, cycles_s: dict[int, tuple[str, float]], timeout_cycles: float) -> None:
        self.tracks = {fid: _Track(name, c, timeout_cycles * c)
                       for fid, (name, c) in cycles_s.items()}

    def set_timeout(self, frame_id: int, timeout_s: float) -> None:
        self.tracks[frame_id].timeout_s = timeout_s

    def on_frame(self, frame_id: int, t_s: float, counter: int) -> bool:
        """Book a valid frame received at ``t_s``; return False on a counter jump or repeat."""
        tr = self.tracks[frame_id]
        ok = True
        if tr.last_counter is not None and (counter - tr.last_counter) % 16 != 1:
            tr.counter_errors += 1
            ok = False
        if tr.last_t is not None:
            tr.periods.append(t_s - tr.last_t)
        tr.last_t, tr.last_counter = t_s, counter
        tr.frames += 1
        tr.stale = False
        return ok

    def check(self, t_s: float) -> set[int]:
        """The messages stale at ``t_s``; a fresh-to-stale change counts one stale event."""
        stale = set()
        for fid, tr in self.tracks.items():
            if tr.last_t is None or t_s - tr.last_t > tr.timeout_s:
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
                "counter_errors": tr.counter_errors,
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
    _last_cycle_t: float | None = None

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


class Supervisor:
    """Gateway mode: RUN while healthy, SAFE when not, RUN again after
    ``recover_cycles`` healthy cycles in a row."""

    def __init__(self, recover_cycles: int) -> None:
        self.recover_cycles = recover_cycles
        self.mode = MODE_INIT
        self.safe_entries = 0
        self._healthy_run = 0

    def update(self, healthy: bool) -> int:
        if self.mode == MODE_STOPPED:
            return self.mode
        if healthy:
            self._healthy_run += 1
            if self.mode == MODE_INIT or (self.mode == MODE_SAFE and
                                          self._healthy_run >= self.recover_cycles):
                self.mode = MODE_RUN
        else:
            self._healthy_run = 0
            if self.mode == MODE_RUN:
                self.mode = MODE_SAFE
                self.safe_entries += 1
        return self.mode

    def stop(self) -> None:
        self.mode = MODE_STOPPED
