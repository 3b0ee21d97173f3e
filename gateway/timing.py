"""Loop timing and frame health checks; pure: every method takes the time as an argument.

For each message the gateway reads, :class:`FrameMonitor` checks the received period
and jitter against the DBC cycle time, the alive counter and staleness (no fresh frame
for ``timeout_cycles`` cycle times, like opendbc's CANParser or CANoe's timeout checks).
The counter check follows AUTOSAR E2E profile 2's receiver: a step of 1 is OK, a step of
2 .. ``MAX_DELTA_COUNTER`` means frames were lost (the frame is used, the gap booked), a
step of 0 is a repeat, and a larger step within two cycle times of the last frame an
older frame arriving late; neither is fresh data, so they are dropped and do not reset
the stale timer. A larger step after a longer gap is a jump over lost frames. :class:`LoopStats` keeps the
per-cycle compute time, latency and deadline misses. :class:`Supervisor` turns health
into the gateway mode, with hysteresis on the way back.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from .config import SafetyConfig, SupervisionConfig

MODE_INIT, MODE_RUN, MODE_SAFE, MODE_STOPPED = 0, 1, 2, 3
MODE_NAMES = {MODE_INIT: "init", MODE_RUN: "run", MODE_SAFE: "safe", MODE_STOPPED: "stopped"}

FLAG_ENCODER_STALE = 1 << 0
FLAG_PRESSURE_STALE = 1 << 1
FLAG_CRC = 1 << 2
FLAG_COUNTER = 1 << 3
FLAG_DEADLINE = 1 << 4
FLAG_VALVE_STATUS_STALE = 1 << 5
FLAG_INCOMPLETE = 1 << 6  # no complete sample (Encoder + Pressures) within the timeout
FLAG_SENSOR = 1 << 7  # a reading out of range, jumping or stuck
FLAG_SUPPLY_LOW = 1 << 8  # supply below supply_low_fraction: degraded
FLAG_VALVE = 1 << 9  # the valve does not follow the commands
FLAG_BUS = 1 << 10  # send or receive errors on the bus
FLAG_VALVE_LOST = 1 << 11  # a CANopen valve's heartbeat is late or it left OPERATIONAL
FLAG_CPU_STARVED = 1 << 12  # a sample read more than half a period after it arrived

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
            delta = (counter - tr.last_counter) % 16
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


class CommandLimits:
    """The soft limits of ``[safety]`` on each command the controller computes. Pure.

    In order: ``|u| <= command_limit_v`` (V); no command driving the boom further out
    of ``[angle_min_rad, angle_max_rad]`` (a positive command extends the rod, which
    raises the angle; the other sign still brings the boom back); and over the first
    ``ramp_in_s`` after arming a limit that rises from 0 to ``command_limit_v`` in
    proportion to the time, so the valve never jumps to what a just-started controller
    asks. (A limit, not a scaling: the command that holds the boom at rest is small and
    passes; scaling every command down made the loop's gain ramp too, and the fast
    compensation's integrators wound up against it, 5e-5 rad at rest in the first 0.2 s
    with realistic sensing.)
    """

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg

    def apply(self, command_v: float, angle_rad: float, armed_s: float) -> tuple[float, str | None]:
        """``(command, why)``: the limited command (V) and which limit acted (``command``,
        ``angle`` or ``ramp``), or None. ``armed_s`` is the time since arming (s)."""
        c = self.cfg
        why = None
        u = min(max(command_v, -c.command_limit_v), c.command_limit_v)
        if u != command_v:
            why = "command"
        if (u > 0.0 and angle_rad >= c.angle_max_rad) or (u < 0.0 and angle_rad <= c.angle_min_rad):
            u, why = 0.0, "angle"
        if armed_s < c.ramp_in_s:
            bound = c.command_limit_v * max(armed_s, 0.0) / c.ramp_in_s
            if abs(u) > bound:
                u, why = math.copysign(bound, u), why or "ramp"
        return u, why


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


class SampleChecks:
    """Plausibility of each sensor sample, the supply, and whether the valve follows.

    Pure: every call takes what it judges as arguments. Limits come from the
    configuration's ``[supervision]`` section (angles in rad, pressures in Pa, commands
    in V). A reading is implausible when it is

    - out of range: angle outside ``[angle_min_rad, angle_max_rad]``, a pressure outside
      ``[0, pressure_max_pa]`` or not finite;
    - jumping: ``|q_k - q_(k-n)| / (n T) > angle_rate_max_rad_s`` over the ``n`` periods
      since the last sample (an offset appearing, a burst of noise);
    - stuck: an angle unchanged for ``stuck_samples`` samples in a row while the valve is
      open by at least ``stuck_command_v``, or a pressure unchanged while the boom
      travelled ``stuck_travel_rad`` (gravity's load, hence the pressure, changes with
      the angle); stuck until the value changes. A pressure at the supply or tank
      pressure (a relief or anti-cavitation valve open) is not taken as stuck.
    """

    def __init__(self, sup: SupervisionConfig, supply_nominal_pa: float, tank_pa: float,
                 period_s: float) -> None:
        self.sup = sup
        self.tank_pa = tank_pa
        self.supply_nominal_pa = supply_nominal_pa
        self.period_s = period_s
        self._last_angle: float | None = None
        self._angle_same = 0  # samples the angle has not changed with the valve open
        self._moved_from = [0.0, 0.0, 0.0]  # the angle when each pressure last changed
        self._last_raw: list[float | None] = [None, None, None]
        self._stuck = [False, False, False]
        self._valve_mismatch = self._valve_ok = 0
        self._valve_fault = False
        self._commands = [0.0] * max(1, round(sup.valve_response_s / period_s))
        self._ci = 0

    def sample(self, angle_rad: float, p1_pa: float, p2_pa: float, supply_pa: float,
               steps: int, command_v: float) -> str | None:
        """Why the sample is implausible (``range``, ``jump``, ``stuck``), or None."""
        s = self.sup
        values = (angle_rad, p1_pa, p2_pa)
        if not all(math.isfinite(v) for v in values):
            return "range"
        why = None
        if not s.angle_min_rad <= angle_rad <= s.angle_max_rad or \
                not (0.0 <= p1_pa <= s.pressure_max_pa and 0.0 <= p2_pa <= s.pressure_max_pa):
            why = "range"
        last, self._last_angle = self._last_angle, angle_rad
        if why is None and last is not None and steps <= MAX_DELTA_COUNTER and \
                abs(angle_rad - last) > s.angle_rate_max_rad_s * steps * self.period_s:
            why = "jump"
        # The angle: unchanged while the valve is open. A pressure: unchanged while the
        # boom travelled stuck_travel_rad (the load, hence the pressure, changes with it).
        if angle_rad != self._last_raw[0]:
            self._angle_same, self._stuck[0] = 0, False
        elif abs(command_v) >= s.stuck_command_v:
            self._angle_same += 1
            self._stuck[0] = self._stuck[0] or self._angle_same >= s.stuck_samples
        for i, v in ((1, p1_pa), (2, p2_pa)):
            held = not self.tank_pa * 1.01 < v < supply_pa * 0.99
            if v != self._last_raw[i] or held:
                self._moved_from[i], self._stuck[i] = angle_rad, False
            elif abs(angle_rad - self._moved_from[i]) >= s.stuck_travel_rad:
                self._stuck[i] = True
        self._last_raw = [angle_rad, p1_pa, p2_pa]
        if why is None and any(self._stuck):
            why = "stuck"
        return why

    def supply(self, supply_pa: float) -> tuple[bool, bool]:
        """``(low, too_low)``: below ``supply_low_fraction`` and ``supply_min_fraction``."""
        r = supply_pa / self.supply_nominal_pa if math.isfinite(supply_pa) else 0.0
        return r < self.sup.supply_low_fraction, r < self.sup.supply_min_fraction

    def command(self, command_v: float) -> None:
        """Book the command sent this cycle (V), for the valve check."""
        self._commands[self._ci] = command_v
        self._ci = (self._ci + 1) % len(self._commands)

    def valve(self, following: bool, spool_v: float, commanding: bool) -> bool:
        """Book one ValveStatus; True from ``valve_fault_frames`` frames in a row in which
        the valve did not follow until as many in a row in which it did. The spool must lie within
        ``valve_tolerance_v`` of the range of the commands sent over the last
        ``valve_response_s`` (a spool takes that long to get there), and the valve must
        say it follows while ``commanding``."""
        tol = self.sup.valve_tolerance_v
        lo, hi = min(self._commands), max(self._commands)
        ok = lo - tol <= spool_v <= hi + tol and (following or not commanding)
        if ok:
            self._valve_ok += 1
            self._valve_mismatch = 0
        else:
            self._valve_mismatch += 1
            self._valve_ok = 0
        n = self.sup.valve_fault_frames
        if self._valve_mismatch >= n:
            self._valve_fault = True
        elif self._valve_ok >= n:
            self._valve_fault = False
        return self._valve_fault
