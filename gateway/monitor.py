"""``gateway monitor``: a live view of a running loop from another process on the bus.

It listens only (it never sends a frame): it decodes every frame through the gateway's
codec (:mod:`gateway.codec`, the DBC and the device profile), and shows the gateway's
mode and fault flags (GatewayStatus), its online estimates against the plant's truth
(ParameterEstimate vs PlantTruth, by index), its counters and loop timing, each
message's rate and age (stale after ``TIMEOUT_CYCLES`` cycle times, missing when never
heard), and rolling plots of the joint angle and of the valve's following error.

The DBC carries no reference angle (the gateway's trajectory is its own and pauses in
a safe state), so the tracking error cannot be computed on the bus: the error plotted is
the valve's, command (ValveCommand) minus spool position (ValveStatus).

:class:`MonitorState` is pure (frames and their timestamps in, a :class:`Snapshot`
out); :class:`Feed` reads a bus or replays a log on a background thread into it;
:func:`format_snapshot` is the plain-text view (``--once``); the Textual application is
:mod:`gateway.monitor_app` (imported only for the live view).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import can
import numpy as np

from hydraulic_hil_dbc.values import (EVENT_FLAGS, PARAMETER_NAMES, CommandMode, ValveState,
                                      fault_words, mode_name)
from hydraulic_hil_dbc.e2e import COUNTER_MODULO

from .codec import (CommandFrame, EncoderFrame, EstimateFrame, FrameError, GatewayCodec,
                    GatewayStatusFrame, PressureFrame, StopRequestFrame, TruthFrame,
                    ValveStatusFrame)
from .config import TIMEOUT_CYCLES, GatewayError

RATE_WINDOW_S = 1.0  # rates are frames over the last second
PLOT_WINDOW_S = 10.0  # the plots show the last 10 s
PLOT_POINTS = 240  # ... in at most this many points
LATENCY_WINDOW = 1000  # sample-to-command latencies kept for the percentiles
REPLAY_MAX_GAP_S = 5.0  # a longer pause in a replayed log is cut to this
SPARK = "▁▂▃▄▅▆▇█"


def _lower(kind: type, value: int | None) -> str | None:
    """An enum's member name in lower case (``control``), None for no or another value."""
    try:
        return None if value is None else kind(value).name.lower()
    except ValueError:
        return None


@dataclass(frozen=True)
class MessageView:
    """One DBC message as the monitor hears it. ``state``: ``ok``, ``stale`` (nothing for
    ``TIMEOUT_CYCLES`` cycle times), ``missing`` (never heard) or ``event`` (not cyclic)."""

    name: str
    frame_id: int
    frames: int
    rate_hz: float | None
    dbc_rate_hz: float | None
    age_s: float | None
    bad_frames: int  # failed the codec's checks (length, CRC, range)
    counter_anomalies: int  # alive counter not +1 from the frame before
    state: str


@dataclass(frozen=True)
class EstimateView:
    name: str
    estimate: float | None
    true: float | None
    error_percent: float | None  # 100 (estimate - true) / true
    age_s: float | None  # of the estimate


@dataclass(frozen=True)
class Snapshot:
    """What the screen shows at time ``now`` (the bus's time base); ages in seconds."""

    now: float
    listening_s: float  # since the first frame
    frames: int
    unknown_frames: int
    error_frames: int
    mode: str | None  # the gateway's (GatewayStatus): init, run, safe, stopped
    status_age_s: float | None
    status_stale: bool
    fault_flags: int | None
    faults: tuple[str, ...]  # flags of the last status frame
    faults_seen: tuple[tuple[str, int], ...]  # status frames that carried each flag
    deadline_misses: int | None  # in the last status period (GatewayStatus)
    deadline_misses_seen: int | None  # summed over the status frames heard
    safe_state_entries: int | None
    compute_time_max_s: float | None  # the longest cycle of the last status period
    compute_time_max_seen_s: float | None  # ... of all status periods heard
    command_mode: str | None  # ValveCommand: null, control, stop
    command_v: float | None
    command_rate_hz: float | None  # the loop's rate: one command per sample
    latency_s: dict[str, float | None]  # Encoder -> its ValveCommand: p50, p99, max
    valve_state: str | None  # ValveStatus: null, following, fault
    lockstep: bool | None
    spool_v: float | None
    valve_error_v: float | None  # command - spool position
    angle_rad: float | None
    velocity_rad_s: float | None
    pressures_pa: tuple[float | None, float | None, float | None] | None
    tracking_error_rad: float | None  # None: the frames carry no reference angle
    stop_requests: int
    estimates: tuple[EstimateView, ...]
    messages: tuple[MessageView, ...]
    angle_plot: tuple[float, ...]
    error_plot: tuple[float, ...]

    def message(self, name: str) -> MessageView:
        return next(m for m in self.messages if m.name == name)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["faults_seen"] = dict(self.faults_seen)
        for m in d["messages"]:
            m["frame_id"] = f"0x{m['frame_id']:03X}"
        return d


class _Track:
    """One message's frames: count, times over the last rate window, counter check."""

    __slots__ = ("name", "frame_id", "cycle_s", "frames", "bad", "anomalies", "first_t",
                 "last_t", "times", "last_counter")

    def __init__(self, name: str, frame_id: int, cycle_s: float | None) -> None:
        self.name, self.frame_id, self.cycle_s = name, frame_id, cycle_s
        self.frames = self.bad = self.anomalies = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.times: deque[float] = deque()
        self.last_counter: int | None = None

    def seen(self, t: float) -> None:
        self.frames += 1
        if self.first_t is None:
            self.first_t = t
        self.last_t = t
        self.times.append(t)
        self._trim(t)

    def _trim(self, now: float) -> None:
        times, edge = self.times, now - RATE_WINDOW_S
        while times and times[0] <= edge:
            times.popleft()

    def counter(self, c: int | None) -> None:
        if c is None:
            return
        if self.last_counter is not None and (c - self.last_counter) % COUNTER_MODULO != 1:
            self.anomalies += 1
        self.last_counter = c

    def rate(self, now: float, start: float) -> float | None:
        self._trim(now)
        n = len(self.times)
        if now - start >= RATE_WINDOW_S:
            return n / RATE_WINDOW_S
        if n >= 2 and now > start:  # listening for less than a window: since the first
            return (n - 1) / (now - start)
        return None

    def view(self, now: float, start: float | None, stale_cycles: float) -> MessageView:
        age = None if self.last_t is None else max(0.0, now - self.last_t)
        if self.cycle_s is None:
            state = "event"
        elif age is None:
            state = "missing"
        else:
            state = "stale" if age > stale_cycles * self.cycle_s else "ok"
        rate = None if start is None else self.rate(now, start)
        return MessageView(self.name, self.frame_id, self.frames, rate,
                           None if not self.cycle_s else 1.0 / self.cycle_s, age, self.bad,
                           self.anomalies, state)


class MonitorState:
    """What the monitor knows of the loop, from the frames it has heard; pure.

    :meth:`feed` takes a received frame (a ``can.Message`` with its timestamp) and
    decodes it through ``codec`` (the gateway's frames with :meth:`GatewayCodec.decode_own`,
    the devices' with :meth:`GatewayCodec.decode`); :meth:`add` takes a record already
    decoded. :meth:`snapshot` gives what the screen shows at a time ``now`` of the
    frames' time base. Not thread-safe: :class:`Feed` holds a lock around it.
    """

    def __init__(self, codec: GatewayCodec, stale_cycles: float = TIMEOUT_CYCLES,
                 plot_window_s: float = PLOT_WINDOW_S, plot_points: int = PLOT_POINTS) -> None:
        self.codec = codec
        self.stale_cycles = stale_cycles
        self.plot_window_s = plot_window_s
        self._plot_dt = plot_window_s / plot_points
        self._tracks = {m.frame_id: _Track(m.name, m.frame_id, codec.cycle_s(m.frame_id)
                                           if codec.has_cycle(m.frame_id) else None)
                        for m in sorted(codec.db.messages, key=lambda m: m.frame_id)}
        self._by_record = {EncoderFrame: codec.encoder.name, PressureFrame: codec.pressures.name,
                           CommandFrame: codec.command.name}
        for msg, kind in ((codec.valve_status, ValveStatusFrame), (codec.status, GatewayStatusFrame),
                          (codec.estimate, EstimateFrame), (codec.truth, TruthFrame),
                          (codec.stop_request, StopRequestFrame)):
            if msg is not None:
                self._by_record[kind] = msg.name
        self._tracks_by_name = {t.name: t for t in self._tracks.values()}
        self.frames = self.unknown_frames = self.error_frames = 0
        self.start_t: float | None = None
        self.status: GatewayStatusFrame | None = None
        self.misses_heard = 0  # DeadlineMisses is per status period: summed here
        self.compute_max_heard = 0.0
        self.faults_seen: Counter[str] = Counter()
        self.command: CommandFrame | None = None
        self.valve: ValveStatusFrame | None = None
        self.encoder: EncoderFrame | None = None
        self.pressures: PressureFrame | None = None
        self.stop_requests = 0
        n = len(PARAMETER_NAMES)
        self.estimates: list[tuple[float, float] | None] = [None] * n  # (value, t)
        self.truth: list[float | None] = [None] * n
        self._encoder_t: dict[int, float] = {}  # alive counter -> time of its Encoder frame
        self._latency: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.angle_plot: deque[tuple[float, float]] = deque(maxlen=plot_points + 1)
        self.error_plot: deque[tuple[float, float]] = deque(maxlen=plot_points + 1)

    # -- input ----------------------------------------------------------------------
    def feed(self, msg: can.Message) -> None:
        """One received frame; bad and unknown frames are counted, never raised."""
        t = msg.timestamp
        self.frames += 1
        if self.start_t is None:
            self.start_t = t
        if msg.is_error_frame:
            self.error_frames += 1
            return
        fid = None if msg.is_remote_frame else \
            self.codec.canonical_id(msg.arbitration_id, msg.is_extended_id)
        track = self._tracks.get(fid)
        if track is None:
            self.unknown_frames += 1
            return
        track.seen(t)
        data, codec = bytes(msg.data), self.codec
        try:
            record = codec.decode_own(fid, data) if codec.is_own(fid) else codec.decode(fid, data)
        except FrameError:  # a CRC or length error, or a message the codec does not read
            track.bad += 1
            return
        if record is not None:  # None: a SYNC
            track.counter(record.counter)
            self.add(record, t, track)

    def add(self, record: Any, t: float, track: _Track | None = None) -> None:
        """One decoded record received at ``t``; its message's rate is booked only from
        :meth:`feed` (or ``track``)."""
        if track is None and (name := self._by_record.get(type(record))):
            track = self._tracks_by_name[name]
            track.seen(t)
            track.counter(record.counter)
        if self.start_t is None:
            self.start_t = t
        if isinstance(record, EncoderFrame):
            self.encoder = record
            self._encoder_t[record.counter] = t
            self._plot(self.angle_plot, t, record.angle_rad)
        elif isinstance(record, PressureFrame):
            self.pressures = record
        elif isinstance(record, CommandFrame):
            self.command = record
            sent = self._encoder_t.pop(record.source_counter, None) \
                if record.source_counter is not None else None
            if sent is not None and 0.0 <= t - sent < 16 * self.codec.cycle_s(
                    self.codec.encoder.frame_id):
                self._latency.append(t - sent)
        elif isinstance(record, ValveStatusFrame):
            self.valve = record
            if self.command is not None:
                self._plot(self.error_plot, t, self.command.command_v - record.spool_position_v)
        elif isinstance(record, GatewayStatusFrame):
            self.status = record
            self.misses_heard += record.deadline_misses
            self.compute_max_heard = max(self.compute_max_heard, record.compute_time_max_s)
            self.faults_seen.update(fault_words(record.fault_flags))
        elif isinstance(record, EstimateFrame):
            self.estimates[record.index] = (record.value, t)
        elif isinstance(record, TruthFrame):
            self.truth[record.index] = record.value
        elif isinstance(record, StopRequestFrame):
            self.stop_requests += 1

    def _plot(self, plot: deque, t: float, value: float) -> None:
        if not plot or t - plot[-1][0] >= 0.999 * self._plot_dt:  # 0.999: rounding
            plot.append((t, value))
        elif t < plot[-1][0] - 1.0:  # time went back (another log, a restart): afresh
            plot.clear()
            plot.append((t, value))

    # -- output ---------------------------------------------------------------------
    def snapshot(self, now: float) -> Snapshot:
        start = self.start_t
        views = tuple(tr.view(now, start, self.stale_cycles) for tr in self._tracks.values())
        st, codec = self.status, self.codec
        status_view = next((v for v in views if codec.status and v.name == codec.status.name),
                           None)
        estimates = []
        for i, name in enumerate(PARAMETER_NAMES):
            est, true = self.estimates[i], self.truth[i]
            value = None if est is None else est[0]
            err = None
            if value is not None and true:
                err = 100.0 * (value - true) / true
            estimates.append(EstimateView(name, value, true, err,
                                          None if est is None else max(0.0, now - est[1])))
        lat = np.asarray(self._latency)
        latency = {"p50": None, "p99": None, "max": None} if not len(lat) else {
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max())}
        cmd, valve, enc, pr = self.command, self.valve, self.encoder, self.pressures
        command_view = self._tracks[codec.command.frame_id].view(now, start, self.stale_cycles)
        edge = now - self.plot_window_s
        return Snapshot(
            now=now, listening_s=0.0 if start is None else max(0.0, now - start),
            frames=self.frames, unknown_frames=self.unknown_frames,
            error_frames=self.error_frames,
            mode=None if st is None else mode_name(st.mode),
            status_age_s=None if status_view is None else status_view.age_s,
            status_stale=status_view is None or status_view.state != "ok",
            fault_flags=None if st is None else st.fault_flags,
            faults=() if st is None else fault_words(st.fault_flags),
            faults_seen=tuple(sorted(self.faults_seen.items(), key=lambda kv: -kv[1])),
            deadline_misses=None if st is None else st.deadline_misses,
            deadline_misses_seen=None if st is None else self.misses_heard,
            safe_state_entries=None if st is None else st.safe_state_entries,
            compute_time_max_s=None if st is None else st.compute_time_max_s,
            compute_time_max_seen_s=None if st is None else self.compute_max_heard,
            command_mode=None if cmd is None else _lower(CommandMode, cmd.mode),
            command_v=None if cmd is None else cmd.command_v,
            command_rate_hz=command_view.rate_hz, latency_s=latency,
            valve_state=None if valve is None else _lower(ValveState, valve.state),
            lockstep=None if valve is None else valve.lockstep,
            spool_v=None if valve is None else valve.spool_position_v,
            valve_error_v=None if valve is None or cmd is None
            else cmd.command_v - valve.spool_position_v,
            angle_rad=None if enc is None else enc.angle_rad,
            velocity_rad_s=None if enc is None else enc.velocity_rad_s,
            pressures_pa=None if pr is None else (pr.pressure_a_pa, pr.pressure_b_pa,
                                                  pr.pressure_supply_pa),
            tracking_error_rad=None, stop_requests=self.stop_requests,
            estimates=tuple(estimates), messages=views,
            angle_plot=tuple(v for t, v in self.angle_plot if t > edge),
            error_plot=tuple(v for t, v in self.error_plot if t > edge))


# -- reading the bus ------------------------------------------------------------------
class Feed:
    """Frames from a bus (``bus``) or a python-can log (``replay``, at ``speed`` times
    the recorded pace) read on a background thread into ``state``; never sends.

    :meth:`now` is the time of the frames' time base now: the last frame's timestamp
    plus the time since it arrived (a replay: the log's time, frozen at its last frame
    once it is over).
    """

    def __init__(self, state: MonitorState, bus: can.BusABC | None = None,
                 replay: str | None = None, speed: float = 1.0) -> None:
        if (bus is None) == (replay is None):
            raise ValueError("give a bus or a log to replay")
        self.state, self.bus, self.replay, self.speed = state, bus, replay, speed
        self.lock = threading.Lock()
        self.done = threading.Event()  # the replay is over, or the bus failed
        self.error: str | None = None
        self._stop = threading.Event()
        self._offset = time.time() - time.monotonic()  # frame time - monotonic time
        self._end: float | None = None  # a replay's last timestamp, once it is over
        self._thread = threading.Thread(target=self._run, name="monitor-feed", daemon=True)

    def start(self) -> "Feed":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def now(self) -> float:
        if self._end is not None:
            return self._end
        return time.monotonic() * (self.speed if self.replay else 1.0) + self._offset

    def snapshot(self) -> Snapshot:
        with self.lock:
            return self.state.snapshot(self.now())

    def _feed(self, msg: can.Message) -> None:
        with self.lock:
            self.state.feed(msg)

    def _run(self) -> None:
        try:
            if self.bus is not None:
                self._listen()
            else:
                self._replay()
        except Exception as exc:  # shown on the screen and the snapshot, not raised
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.done.set()

    def _listen(self) -> None:
        bus, stop = self.bus, self._stop
        while not stop.is_set():
            msg = bus.recv(timeout=0.1)
            if msg is not None:
                self._offset = msg.timestamp - time.monotonic()
                self._feed(msg)

    def _replay(self) -> None:
        speed, stop = self.speed, self._stop
        last = None
        for msg in _read_log(self.replay):
            if stop.is_set():
                return
            if last is None:
                self._offset = msg.timestamp - speed * time.monotonic()
            elif msg.timestamp - last > REPLAY_MAX_GAP_S:  # skip a long pause
                self._offset += msg.timestamp - last - REPLAY_MAX_GAP_S
            last = msg.timestamp
            # log time of frame = speed * monotonic + offset: wait until then
            delay = (msg.timestamp - self._offset) / speed - time.monotonic()
            if delay > 1e-3 and stop.wait(delay):
                return
            self._feed(msg)
        if last is not None:
            self._end = last


def check_log(path: str) -> None:
    """A log to replay must exist and be of a format python-can reads."""
    if not Path(path).is_file():
        raise GatewayError(f"no such log file: {path}")
    try:
        can.LogReader(path).stop()
    except (ValueError, ImportError, OSError) as exc:
        raise GatewayError(f"cannot read log {path}: {exc}") from exc


def _read_log(path: str) -> Iterator[can.Message]:
    """The frames of a python-can log (.blf .asc .log .csv .trc .mf4, .gz of text ones)."""
    if not Path(path).is_file():
        raise GatewayError(f"no such log file: {path}")
    reader = can.LogReader(path)
    try:
        yield from reader
    finally:
        reader.stop()


# -- plain text -----------------------------------------------------------------------
def sparkline(values: Iterable[float], width: int = 60) -> str:
    """``values`` as one line of block characters, ``width`` wide at most (each a bin's
    mean), scaled from their minimum to their maximum."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return ""
    if len(v) > width:
        v = np.array([b.mean() for b in np.array_split(v, width)])
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):
        return SPARK[0] * len(v)
    idx = np.clip(((v - lo) / (hi - lo) * (len(SPARK) - 1)).round().astype(int), 0,
                  len(SPARK) - 1)
    return "".join(SPARK[i] for i in idx)


def _num(v: float | None, fmt: str = ".4g", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:{fmt}}{unit}"


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{1e3 * v:.2f} ms"


def mode_line(s: Snapshot) -> str:
    if s.mode is None:
        mode = "mode ? (no GatewayStatus heard)"
    else:
        mode = f"mode {s.mode.upper()}" + (
            f" (status stale, {s.status_age_s:.1f} s old)" if s.status_stale else "")
    valve = "valve -" if s.valve_state is None else \
        f"valve {s.valve_state}{' (lockstep)' if s.lockstep else ''}"
    cmd = "command -" if s.command_v is None else \
        f"command {s.command_mode or '?'} {s.command_v:+.3f} V"
    return f"{mode}   {valve}   {cmd}"


def fault_lines(s: Snapshot) -> list[str]:
    """The last status frame's flags (conditions that hold, then the events it reports
    since the frame before), and how many status frames carried each flag."""
    now = "-"
    if s.fault_flags is not None:
        parts = [", ".join(fault_words(s.fault_flags & ~EVENT_FLAGS))]
        if s.fault_flags & EVENT_FLAGS:
            parts.append("events: " + ", ".join(fault_words(s.fault_flags & EVENT_FLAGS)))
        now = f"0x{s.fault_flags:04X} " + ("; ".join(p for p in parts if p) or "none")
    seen = ", ".join(f"{n} x{c}" for n, c in s.faults_seen) or "none"
    return [f"faults now: {now}", f"faults seen: {seen}"]


def loop_lines(s: Snapshot) -> list[str]:
    lat = s.latency_s
    pa = s.pressures_pa
    pressures = "-" if pa is None else " ".join(
        f"{k} {_num(None if p is None else p / 1e6, '.3f')}" for k, p in zip("ABS", pa))
    return [
        f"angle {_num(s.angle_rad, '+.6f', ' rad')}  velocity "
        f"{_num(s.velocity_rad_s, '+.4f', ' rad/s')}  pressures MPa {pressures}",
        f"valve spool {_num(s.spool_v, '+.3f', ' V')}  following error "
        f"{_num(s.valve_error_v, '+.3f', ' V')}  tracking error: "
        + ("n/a (the DBC carries no reference)" if s.tracking_error_rad is None
           else f"{s.tracking_error_rad:+.3e} rad"),
        f"loop {_num(s.command_rate_hz, '.1f', ' Hz')} commands, sample->command latency "
        f"p50 {_ms(lat['p50'])} p99 {_ms(lat['p99'])} max {_ms(lat['max'])}",
        f"deadline misses {_num(s.deadline_misses_seen, 'd')} heard "
        f"({_num(s.deadline_misses, 'd')} last status period)  safe-state entries "
        f"{_num(s.safe_state_entries, 'd')}  compute max {_ms(s.compute_time_max_seen_s)} "
        f"({_ms(s.compute_time_max_s)} last)  stops {s.stop_requests}",
    ]


def _estimate_cells(e: EstimateView) -> tuple[str, ...]:
    return (e.name, _num(e.estimate, ".5g"), _num(e.true, ".5g"),
            _num(e.error_percent, "+.2f", " %"), _num(e.age_s, ".2f", " s"))


def estimate_table(s: Snapshot) -> list[str]:
    """The estimates against the truth, a header line and one line a parameter."""
    lines = [f"{'parameter':10s} {'estimate':>12s} {'true':>12s} {'error':>10s} {'age':>8s}"]
    for e in s.estimates:
        c = _estimate_cells(e)
        lines.append(f"{c[0]:10s} {c[1]:>12s} {c[2]:>12s} {c[3]:>10s} {c[4]:>8s}")
    return lines


def message_table(s: Snapshot) -> list[str]:
    """Each DBC message: a header line and one line a message."""
    lines = [f"{'message':18s} {'id':>6s} {'rate Hz':>8s} {'DBC Hz':>7s} {'age ms':>8s} "
             f"{'frames':>8s} {'bad':>4s} {'cnt':>5s}  state"]
    for m in s.messages:
        age = _num(None if m.age_s is None else 1e3 * m.age_s, ".1f")
        lines.append(f"{m.name:18s} {f'0x{m.frame_id:03X}':>6s} {_num(m.rate_hz, '.1f'):>8s} "
                     f"{_num(m.dbc_rate_hz, '.1f'):>7s} {age:>8s} {m.frames:8d} "
                     f"{m.bad_frames:4d} {m.counter_anomalies:5d}  {m.state}")
    return lines


def plot_label(name: str, values: tuple[float, ...], unit: str) -> str:
    return name + ("  -" if not values else
                   f"  {min(values):+.4g} .. {max(values):+.4g} {unit}, last {values[-1]:+.4g}")


PLOTS = (("angle", "angle", "rad"),
         ("error", "valve following error (command - spool)", "V"))


def format_snapshot(s: Snapshot, source: str = "", plot_width: int = 60) -> str:
    """The snapshot as plain text (``gateway monitor --once``)."""
    lines = [f"gateway monitor{' ' + source if source else ''}: {s.frames} frames in "
             f"{s.listening_s:.1f} s, unknown {s.unknown_frames}, error frames {s.error_frames}",
             mode_line(s), *fault_lines(s), *loop_lines(s), "", *estimate_table(s), "",
             *message_table(s), ""]
    for key, label, unit in PLOTS:
        values = getattr(s, f"{key}_plot")
        lines.append(plot_label(label, values, unit))
        lines.append("  " + sparkline(values, plot_width))
    return "\n".join(lines)
