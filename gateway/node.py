"""The gateway on a CAN bus: the one module that wires the pure core to I/O.

Event-driven on sensor frames: when the Encoder and Pressures frames of one sample (same
alive counter) have arrived, decode -> check -> estimate the state -> DIARC or DARC ->
encode -> send, with the command's ``SourceCounter`` set to the sample's counter. Between
frames it checks staleness; when sensor data is stale or invalid it sends the null
(safe) valve command and returns to control only after ``recover_cycles`` healthy
samples in a row. Every frame received and sent goes to the traffic log, if one is given.

When the plant announces lockstep (ValveStatus.Lockstep), sample time is the plant's
and not the wall clock's: deadline checks are off and the stale timeout becomes
``lockstep_timeout_s`` of wall time.

The reference trajectory advances only while the gateway is in control: after a safe
state it resumes where it stopped instead of where the clock would have put it.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from array import array
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import can
import numpy as np

from .actuator import Actuator
from .codec import (COMMAND_CONTROL, COMMAND_NULL, COMMAND_STOP, CrcError, EncoderFrame,
                    FrameError, GatewayCodec, PressureFrame, TruthFrame, ValveStatusFrame)
from .config import THETA_NAMES, GatewayConfig
from .controller import CONTROLLERS
from .measurement import Measurement, StateObserver
from .simulate import RunResult, Trace
from .timing import (FLAG_COUNTER, FLAG_CRC, FLAG_DEADLINE, FLAG_ENCODER_STALE,
                     FLAG_INCOMPLETE, FLAG_PRESSURE_STALE, FLAG_VALVE_STATUS_STALE, MODE_NAMES,
                     MODE_RUN, MODE_SAFE, FrameMonitor, LoopStats, Supervisor, percentiles_us)
from .trajectory import PointToPoint

log = logging.getLogger(__name__)
FRAME_LOG_LEVEL = 5  # below DEBUG, as python-can does for per-frame messages


class BackgroundLogger(can.Listener):
    """Hand frames to a python-can writer on its own thread; ``stop`` drains and closes.

    The loop only pays for a queue put; a writer's compression or disk write (a BLF
    container is zlib-compressed when it fills) happens off the control path.
    """

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="traffic-log", daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def _drain(self) -> None:
        while (msg := self._queue.get()) is not None:
            self.writer.on_message_received(msg)
            # Hand the interpreter back after each frame: a backlog drained in one go would
            # hold it for up to the 5 ms switch interval while the loop thread waits.
            time.sleep(0)

    def stop(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self.writer.stop()


@dataclass(frozen=True)
class GatewayOptions:
    controller: str = "diarc"
    duration_s: float = 20.0  # sample time to run
    timeout_cycles: float = 10.0  # a message is stale after this many cycle times
    lockstep_timeout_s: float = 0.5  # ... or this much wall time with a lockstep plant
    recover_cycles: int = 20  # healthy samples in a row before leaving the safe state
    send_retries: int = 2  # extra tries when the tx queue is full (ENOBUFS)


class GatewayNode:
    """DIARC/DARC gateway behind one CAN bus."""

    def __init__(self, bus: can.BusABC, codec: GatewayCodec, cfg: GatewayConfig,
                 options: GatewayOptions, traffic_log: can.Listener | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.bus, self.codec, self.cfg, self.opt = bus, codec, cfg, options
        self.traffic_log = traffic_log
        self.clock = clock
        self.period_s = codec.cycle_s(codec.encoder.frame_id)
        if abs(self.period_s - cfg.loop.period_s) > 1e-9:
            log.warning("DBC sensor cycle %.4g s differs from the configured period %.4g s; "
                        "using the DBC's", self.period_s, cfg.loop.period_s)
        self.actuator = Actuator(cfg.actuator)
        self.controller = CONTROLLERS[options.controller](cfg, self.actuator)
        self.observer = StateObserver(cfg.observer.bandwidth_hz, self.period_s)
        self.trajectory = PointToPoint(cfg.trajectory)
        watched = {m.frame_id: (m.name, m.cycle_time / 1000.0)
                   for m in (codec.encoder, codec.pressures, codec.valve_status)}
        self.monitor = FrameMonitor(watched, options.timeout_cycles)
        self.stats = LoopStats(self.period_s)
        self.supervisor = Supervisor(options.recover_cycles)
        self.counts: Counter = Counter()
        self.lockstep = False
        self.truth: list[float | None] = [None] * len(THETA_NAMES)
        self.status_every = max(1, round(codec.cycle_s(codec.status.frame_id) / self.period_s))
        self.estimate_every = max(
            1, round(codec.cycle_s(codec.estimate.frame_id) / self.period_s))
        self._pending: tuple[EncoderFrame, float] | None = None
        self._k = -1  # sample index
        self._last_sample_counter: int | None = None
        self._flags = 0
        self._tx_counter = Counter()
        self._accel = 0.0
        self._last_status_t = 0.0
        self._compute_max_s = 0.0
        self._trace: dict[str, array] = {n: array("d") for n in ("t", "ref", "q", "u")}
        self._theta_trace: list[np.ndarray] = []
        self._channel = None  # the bus's channel name, as received frames carry it
        self._t_ref = 0.0  # time along the reference trajectory (s)
        self._last_null_t = -1.0  # null commands while stale go out once per period
        self._t_last = 0.0  # sample time of the last cycle (s)
        gc.collect()
        gc.freeze()  # what exists now is never scanned again: shorter collector pauses

    # -- I/O wrappers ----------------------------------------------------------------
    def _send(self, frame_id: int, data: bytes) -> float | None:
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                          is_rx=False, channel=self._channel)
        for attempt in range(1 + self.opt.send_retries):
            try:
                self.bus.send(msg, timeout=self.period_s)
                break
            except can.CanError as exc:  # ENOBUFS and friends: retry with a bound, count
                self.counts["tx_errors"] += 1
                log.debug("send of 0x%03X failed (try %d): %s", frame_id, attempt + 1, exc)
        else:
            return None
        t = self.clock()
        msg.timestamp = t
        if self.traffic_log is not None:
            self.traffic_log.on_message_received(msg)
        return t

    def _next_counter(self, frame_id: int) -> int:
        c = self._tx_counter[frame_id]
        self._tx_counter[frame_id] = (c + 1) & 0x0F
        return c

    def _send_command(self, mode: int, u: float, source_counter: int) -> float | None:
        fid = self.codec.command.frame_id
        return self._send(fid, self.codec.encode_command(self._next_counter(fid), mode, u,
                                                         source_counter))

    def _send_status(self) -> None:
        fid = self.codec.status.frame_id
        self._send(fid, self.codec.encode_status(
            self._next_counter(fid), self.supervisor.mode, self._flags,
            self.supervisor.safe_entries, self.stats.deadline_misses, self._compute_max_s))
        self._last_status_t = self.clock()

    def _send_estimate(self) -> None:
        fid = self.codec.estimate.frame_id
        index = (self._k // self.estimate_every) % len(THETA_NAMES)
        self._send(fid, self.codec.encode_estimate(self._next_counter(fid), index,
                                                   float(self.controller.theta[index])))

    # -- receive path ----------------------------------------------------------------
    def on_message(self, msg: can.Message) -> None:
        """Dispatch one received frame by CAN ID; bad frames are counted, never raised."""
        if self.traffic_log is not None:
            self.traffic_log.on_message_received(msg)
        self._channel = msg.channel
        if msg.is_error_frame:
            self.counts["error_frames"] += 1
            return
        if msg.is_remote_frame or msg.is_extended_id:
            self.counts["unknown_frames"] += 1
            return
        if self.codec.is_own(msg.arbitration_id):
            return
        log.log(FRAME_LOG_LEVEL, "rx %s", msg)
        try:
            frame = self.codec.decode(msg.arbitration_id, bytes(msg.data))
        except FrameError as exc:
            key = {"unknown_id": "unknown_frames", "wrong_dlc": "wrong_dlc",
                   "crc": "crc_errors"}.get(exc.kind, "malformed_frames")
            self.counts[key] += 1
            if isinstance(exc, CrcError):
                self._flags |= FLAG_CRC
            return
        t = msg.timestamp
        if isinstance(frame, EncoderFrame):
            if not self.monitor.on_frame(msg.arbitration_id, t, frame.counter):
                self._flags |= FLAG_COUNTER
            if self._pending is not None:
                self.counts["incomplete_samples"] += 1
                self._flags |= FLAG_INCOMPLETE
            self._pending = (frame, t)
        elif isinstance(frame, PressureFrame):
            if not self.monitor.on_frame(msg.arbitration_id, t, frame.counter):
                self._flags |= FLAG_COUNTER
            if self._pending is not None and self._pending[0].counter == frame.counter:
                enc, t_enc = self._pending
                self._pending = None
                self._cycle(enc, frame, t_enc)
            else:
                self.counts["incomplete_samples"] += 1
                self._flags |= FLAG_INCOMPLETE
                self._pending = None
        elif isinstance(frame, ValveStatusFrame):
            self.monitor.on_frame(msg.arbitration_id, t, frame.counter)
            if frame.lockstep and not self.lockstep:
                self.lockstep = True
                for fid in self.monitor.tracks:
                    self.monitor.set_timeout(fid, self.opt.lockstep_timeout_s)
        elif isinstance(frame, TruthFrame):
            self.truth[frame.index] = frame.value

    # -- one control cycle -----------------------------------------------------------
    def _cycle(self, enc: EncoderFrame, prs: PressureFrame, rx_t: float) -> None:
        t0 = time.perf_counter()
        if self._last_sample_counter is None:
            self._k = 0
        else:
            step = (enc.counter - self._last_sample_counter) % 16
            if step == 0:  # the same sample again (a repeated frame): nothing new to act on
                self.counts["duplicate_samples"] += 1
                return
            self._k += step
        self._last_sample_counter = enc.counter
        t_s = self._k * self.period_s
        healthy = not (self._flags & (FLAG_CRC | FLAG_COUNTER | FLAG_INCOMPLETE))
        was_run = self.supervisor.mode == MODE_RUN
        mode = self.supervisor.update(healthy)
        if was_run:  # the motion profile runs only while in control, and resumes from there
            self._t_ref += (t_s - self._t_last)
        self._t_last = t_s
        ref = self.trajectory.at(self._t_ref)
        m = Measurement(t_s, enc.angle_rad, enc.velocity_rad_s, prs.pressure_a_pa,
                        prs.pressure_b_pa)
        x = self.observer.update(m, self._accel)
        if mode == MODE_RUN:
            out = self.controller.step(ref, x)
            self._accel = out.model_accel_rad_s2
            u, cmd_mode = out.command_v, COMMAND_CONTROL
        else:  # valve at null; the estimator keeps watching so its filters stay true
            self.controller.observe(x)
            self._accel = 0.0
            u, cmd_mode = 0.0, COMMAND_NULL
        self.controller.applied(u)
        compute = time.perf_counter() - t0
        self._compute_max_s = max(self._compute_max_s, compute)
        tx_t = self._send_command(cmd_mode, u, enc.counter)
        if tx_t is not None:
            if self.stats.on_cycle(rx_t, tx_t, compute, check_deadline=not self.lockstep):
                self._flags |= FLAG_DEADLINE
        tr = self._trace
        tr["t"].append(t_s)
        tr["ref"].append(ref.angle_rad)
        tr["q"].append(enc.angle_rad if mode == MODE_RUN else float("nan"))
        tr["u"].append(u)
        self._theta_trace.append(np.array(self.controller.theta))
        if self._k % self.status_every == 0:
            self._send_status()
            self._flags &= ~(FLAG_CRC | FLAG_COUNTER | FLAG_DEADLINE | FLAG_INCOMPLETE)
        if self._k % self.estimate_every == 0:
            self._send_estimate()

    def _check_health(self, now: float) -> None:
        status_cycle = self.codec.cycle_s(self.codec.status.frame_id)
        if self._k < 0 and now - self._last_status_t >= status_cycle:
            self._send_status()  # announce the gateway (mode init) before the first sample
        stale = self.monitor.check(now)
        enc, prs, vs = (self.codec.encoder.frame_id, self.codec.pressures.frame_id,
                        self.codec.valve_status.frame_id)
        flags = 0
        if enc in stale:
            flags |= FLAG_ENCODER_STALE
        if prs in stale:
            flags |= FLAG_PRESSURE_STALE
        if vs in stale:
            flags |= FLAG_VALVE_STATUS_STALE
        self._flags = (self._flags & ~(FLAG_ENCODER_STALE | FLAG_PRESSURE_STALE |
                                       FLAG_VALVE_STATUS_STALE)) | flags
        if flags & (FLAG_ENCODER_STALE | FLAG_PRESSURE_STALE) and self._k >= 0:
            self.supervisor.update(False)
            if self.supervisor.mode == MODE_SAFE and now - self._last_null_t >= self.period_s:
                self.controller.applied(0.0)
                self._send_command(COMMAND_NULL, 0.0, self._last_sample_counter or 0)
                self._last_null_t = now
                if now - self._last_status_t >= status_cycle:
                    self._send_status()

    # -- the loop ----------------------------------------------------------------------
    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Run until ``duration_s`` of sample time has passed or ``stop`` is set."""
        start = time.perf_counter()
        n_samples = int(round(self.opt.duration_s / self.period_s))
        while not stop.is_set() and self._k < n_samples - 1:
            msg = self.bus.recv(timeout=self.period_s)
            if msg is not None:
                self.on_message(msg)
            self._check_health(self.clock())
        self.supervisor.stop()
        self._send_command(COMMAND_STOP, 0.0, self._last_sample_counter or 0)
        self._send_status()
        return self.report(time.perf_counter() - start)

    # -- results -----------------------------------------------------------------------
    def result(self, wall_s: float) -> RunResult:
        """The run as a :class:`RunResult`, for the same plots as ``gateway simulate``."""
        tr = self._trace
        theta = np.array(self._theta_trace) if self._theta_trace else \
            np.empty((0, len(THETA_NAMES)))
        truth = None if any(v is None for v in self.truth) else \
            dict(zip(THETA_NAMES, self.truth))
        return RunResult(self.opt.controller, "can", self.opt.duration_s, wall_s, truth,
                         Trace(np.array(tr["t"]), np.array(tr["ref"]), np.array(tr["q"]),
                               np.array(tr["u"]), theta))

    def report(self, wall_s: float) -> dict[str, Any]:
        res = self.result(wall_s)
        e = res.error_rad
        e = e[np.isfinite(e)]
        monitor = self.monitor.summary()
        frames = [self.codec.encoder.name, self.codec.pressures.name]
        return {
            "controller": self.opt.controller,
            "plant_clock": "lockstep" if self.lockstep else "realtime",
            "duration_s": self.opt.duration_s,
            "wall_time_s": wall_s,
            "tracking": {
                "max_abs_error_rad": float(np.max(np.abs(e))) if len(e) else None,
                "rms_error_rad": float(np.sqrt(np.mean(e * e))) if len(e) else None,
                "note": "measured angle (DBC resolution) against the reference, in run mode",
            },
            "parameters": {
                "names": list(THETA_NAMES),
                "true": self.truth if all(v is not None for v in self.truth) else None,
                "estimate_final": [float(v) for v in self.controller.theta],
            },
            "loop": {
                "cycles": self.stats.cycles,
                "period_us": percentiles_us(self.stats.cycle_period_s),
                "latency_us": percentiles_us(self.stats.latency_s),
                "compute_us": percentiles_us(self.stats.compute_s),
                "deadline_misses": self.stats.deadline_misses,
                "stale_events": sum(monitor[f]["stale_events"] for f in frames),
                "crc_errors": self.counts["crc_errors"],
                "counter_errors": sum(monitor[f]["counter_errors"] for f in frames),
                "safe_state_entries": self.supervisor.safe_entries,
                "final_mode": MODE_NAMES[self.supervisor.mode],
                "unknown_frames": self.counts["unknown_frames"],
                "wrong_dlc": self.counts["wrong_dlc"],
                "malformed_frames": self.counts["malformed_frames"],
                "error_frames": self.counts["error_frames"],
                "incomplete_samples": self.counts["incomplete_samples"],
                "duplicate_samples": self.counts["duplicate_samples"],
                "tx_errors": self.counts["tx_errors"],
            },
            "frames": monitor,
        }
