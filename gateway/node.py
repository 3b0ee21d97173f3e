"""The gateway on a CAN bus: the one module that wires the pure core to I/O.

Event-driven on sensor frames: when the Encoder and Pressures frames of one sample (same
alive counter) have arrived, decode -> check -> estimate the state -> DIARC or DARC ->
encode -> send, with the command's ``SourceCounter`` set to the sample's counter. Between
frames it checks staleness; when sensor data is stale or invalid it sends the null
(safe) valve command and returns to control only after ``recover_cycles`` healthy
samples in a row. Every frame received and sent goes to the traffic log, if one is given.

When the plant announces lockstep (ValveStatus.Lockstep), sample time is the plant's
and not the wall clock's: deadline checks are off and the stale timeout becomes
``lockstep_timeout_s`` of wall time. Wall time that this process did not run (a
wake-up later than asked by a fifth of that timeout,
``hydraulic_hil_dbc.realtime.lockstep_stall_s``: the machine stopped, as a virtual one
under emulation does now and then) is then not the plant's silence, as the plant waited
through it too: silence is counted from the wake-up.

The reference trajectory advances only while the gateway is in control: after a safe
state it resumes where it stopped, from rest, along a ramp (``trajectory.resume``).
"""

from __future__ import annotations

import errno
import gc
import logging
import math
import queue
import socket
import threading
import time
from array import array
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import can
from can.interfaces.virtual import VirtualBus
import numpy as np

from hydraulic_hil_dbc.j1939 import CLAIM_WAIT_S, parse_id
from hydraulic_hil_dbc.e2e import COUNTER_MASK
from hydraulic_hil_dbc.realtime import lockstep_stall_s, wake_early_refusal
from hydraulic_hil_dbc.values import (FAULT_BITS, PARAMETER_NAMES, CommandMode, GatewayMode,
                                      ValveState, mode_name)

from .assembler import PAIR_WAIT_PERIODS, Sample, SampleAssembler
from .codec import (CrcError, DiagnosticFrame, EncoderFrame, FrameError, GatewayCodec,
                    PlantClockFrame, PressureFrame, SetpointFrame, StopRequestFrame,
                    TruthFrame, ValveStatusFrame)
from .config import ConfigError, GatewayConfig
from .cycle import RECOVER_CYCLES, ControlCycle, with_period
from .j1939 import J1939Link
from .kernel import LIMITS, REFUSED, SampleKernel, unavailable
from .measurement import Measurement
from .simulate import ChangeLog, RunResult, Trace, changes_detected
from .socketcan import ForeignFrames, kernel_drops, loop_filters
from .timing import (FRAME_OK, FRAME_OLD, FRAME_REPEAT, TIMEOUT_CYCLES, FrameMonitor,
                     LoopStats, percentiles_us)
from .trajectory import ReferenceSpec, StreamSpec

if TYPE_CHECKING:
    from .cia408 import ValveLink

log = logging.getLogger(__name__)
#: errno values of a send or receive on an interface that is down or gone.
BUS_DOWN_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO)
FLUSH_EVERY_S = 0.2  # the traffic log reaches the OS at least this often
#: The conditions that take the loop out of control, and those of no samples coming.
_OUT_OF_CONTROL = (FAULT_BITS.SENSOR_IMPLAUSIBLE | FAULT_BITS.VALVE_NOT_FOLLOWING
                   | FAULT_BITS.VALVE_LOST)
_NO_SAMPLES = (FAULT_BITS.ENCODER_STALE | FAULT_BITS.PRESSURES_STALE
               | FAULT_BITS.NO_COMPLETE_SAMPLE)
#: The conditions under which the compiled sample kernel still runs the steady loop
#: (it takes the offsets out as the Python path does).
_KERNEL_SERVES = FAULT_BITS.PRESSURE_OFFSET
#: A valve fault within this long (wall s) of a sample read late is the CPU's, not the
#: valve's: a starved gateway sent its commands late or not at all, and a valve that
#: misses its commands goes to null.
STARVED_WINDOW_S = 1.0
FRAME_LOG_LEVEL = 5  # below DEBUG, as python-can does for per-frame messages
GC_YOUNG_EVERY = 16  # cycles between collections of the collector's youngest generation
GC_MIDDLE_EVERY = 16  # young collections between collections of the middle generation


class BackgroundLogger(can.Listener):
    """Hand frames to a python-can writer on its own thread; ``stop`` drains and closes.

    The loop only pays for a queue put; a writer's compression or disk write (a BLF
    container is zlib-compressed when it fills) happens off the control path. The file
    is flushed every ``FLUSH_EVERY_S`` when the queue runs empty.
    """

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="traffic-log", daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def _drain(self) -> None:
        last_flush = time.monotonic()
        while (msg := self._queue.get()) is not None:
            self.writer.on_message_received(msg)
            # Hand the interpreter back after each frame: a backlog drained in one go would
            # hold it for up to the 5 ms switch interval while the loop thread waits.
            time.sleep(0)
            now = time.monotonic()
            if self._queue.empty() and now - last_flush >= FLUSH_EVERY_S:
                self._flush()
                last_flush = now

    def _flush(self) -> None:
        """Push what the writer has buffered to the OS, so that a process killed with
        SIGKILL leaves a text log complete up to the last flush."""
        fh = getattr(self.writer, "file", None)
        if fh is not None and not fh.closed:
            try:
                fh.flush()
            except (OSError, ValueError) as exc:
                log.warning("cannot flush the traffic log: %s", exc)

    def stop(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self.writer.stop()


@dataclass(frozen=True)
class GatewayOptions:
    controller: str = "diarc"
    duration_s: float = 20.0  # sample time to run
    timeout_cycles: float = TIMEOUT_CYCLES  # a message is stale after this many cycle times
    lockstep_timeout_s: float = 0.5  # ... or this much wall time with a lockstep plant
    recover_cycles: int = RECOVER_CYCLES  # healthy samples in a row before leaving safe state
    send_retries: int = 2  # extra tries when the tx queue is full (ENOBUFS)
    # Wait for frames by polling the bus, never sleeping in the kernel: the lowest
    # latency (no wake-up of a sleeping process, or of an idle virtual CPU), for one CPU
    # core's time. For a machine with a core to spare; not on python-can's in-process
    # virtual bus, whose other thread would then wait for the interpreter.
    busy_poll: bool = False
    # Sleep until this long (s) before the next sample's Encoder frame is due, then poll
    # for it (and for its Pressures frame) until it came or as long again after it was
    # due; 0: sleep in the kernel until a frame comes. An idle virtual CPU, or a core
    # in a deep C-state, wakes up late when a frame arrives; one awake early need not.
    wake_early_s: float = 0.0
    # Compute, check and log every frame the gateway would send, and send none of them
    # (an unarmed gateway): the traffic log shows them as sent, the bus never sees them.
    dry_run: bool = False
    # Stop with an error when no sensor sample at all came in this many wall seconds
    # (``gateway run --give-up``); 0 waits for ever: a plant may start after the gateway.
    first_sample_s: float = 0.0
    # On SocketCAN, receive filters keep every frame the gateway does not read off its
    # socket, and a second socket counts them (gateway.socketcan): a flood costs the
    # loop nothing. Off: the loop's socket gets (and the traffic log holds) every frame.
    kernel_filters: bool = True
    # The steady loop's samples through the compiled sample kernel (gateway.kernel): the
    # same bytes as the Python cycle, in a fraction of its time. Off: every sample runs
    # ControlCycle (``gateway run --python-cycle``).
    compiled_cycle: bool = True
    # The plant is known to run in lockstep (``gateway demo --mode lockstep`` started
    # it), whether or not its frames say so: a machine's profile maps no emulator flag.
    plant_lockstep: bool = False
    # The reference to follow (``gateway run --reference``), as
    # gateway.trajectory.parse_reference read it; None: the config's [trajectory] cycle.
    reference: ReferenceSpec = None


def bus_setpoint(codec: GatewayCodec, timeout_cycles: float) -> StreamSpec:
    """``--reference bus`` on ``codec``'s profile: the setpoint it maps, lost after
    ``timeout_cycles`` of its message's cycle time; :class:`ConfigError` where it maps
    none."""
    try:
        sm = codec.setpoint_input()
    except ConfigError as exc:
        raise ConfigError(f"--reference bus: {exc}") from None
    return StreamSpec(sm.quantity == "setpoint_velocity",
                      timeout_cycles * codec.cycle_s(codec.setpoint.frame_id),
                      f"{sm.message}.{sm.signal}")


class GatewayNode:
    """DIARC/DARC gateway behind one CAN bus."""

    def __init__(self, bus: can.BusABC, codec: GatewayCodec, cfg: GatewayConfig,
                 options: GatewayOptions, traffic_log: can.Listener | None = None,
                 clock: Callable[[], float] = time.time,
                 valve_link: "ValveLink | None" = None) -> None:
        """``valve_link``: a CANopen valve's :class:`~gateway.cia408.ValveLink`, whose
        frames the node hands on and whose health it checks once it is started."""
        self.bus, self.codec, self.cfg, self.opt = bus, codec, cfg, options
        self.valve_link = valve_link
        self._link_ids = valve_link.ids if valve_link is not None else frozenset()
        #: On a J1939 machine: the gateway's address claim and the valve's DM1.
        self.j1939 = J1939Link(codec.j1939) if codec.j1939 is not None else None
        self._foreign: ForeignFrames | None = None
        self._foreign_count = 0  # counted by the watch, once closed
        if options.kernel_filters:
            self._filter_bus()
        if (options.busy_poll or options.wake_early_s > 0) and isinstance(bus, VirtualBus):
            raise ConfigError("polling the bus needs the plant in another process: the "
                              "in-process virtual bus shares one interpreter with it")
        why = wake_early_refusal(options.wake_early_s, cfg.loop.period_s)
        if why is not None:
            raise ConfigError(why)
        full = codec.profile.command_full_scale_v
        if cfg.actuator.command_limit_v > full * (1.0 + 1e-9):
            raise ConfigError(f"[actuator] command_limit_v {cfg.actuator.command_limit_v:g} V "
                              f"is more than the valve's full command, {full:g} V "
                              f"(command_full_scale_v of {codec.profile.source})")
        self.traffic_log = traffic_log
        self.clock = clock
        self.period_s = codec.cycle_s(codec.encoder.frame_id)
        if abs(self.period_s - cfg.loop.period_s) > 1e-9:
            log.warning("DBC sensor cycle %.4g s differs from the configured period %.4g s; "
                        "using the DBC's", self.period_s, cfg.loop.period_s)
            # The estimator's filters and the fast compensation integrate over it too.
            cfg = with_period(cfg, self.period_s)
            self.cfg = cfg
        reference = options.reference
        if isinstance(reference, StreamSpec):
            reference = bus_setpoint(codec, options.timeout_cycles)
        #: What happens to each sample: checks, supervisor, reference, controller, limits.
        self.cycle = ControlCycle(cfg, options.controller, options.recover_cycles,
                                  codec.command_as_sent, reference)
        self.actuator, self.controller = self.cycle.actuator, self.cycle.controller
        self.supervisor, self.checks = self.cycle.supervisor, self.cycle.checks
        #: The steady samples' compiled path (None: every sample runs ``self.cycle``).
        self.kernel: SampleKernel | None = None
        if options.compiled_cycle:
            # (J1939: the command's ID is the address claimed, and only once it may be used.)
            why = "a dry run" if options.dry_run else "J1939" if self.j1939 else \
                unavailable(self.cycle, codec)
            if why is None:
                self.kernel = SampleKernel(self.cycle, codec)
            else:
                log.info("every sample on the Python cycle (the compiled one does not "
                         "serve %s)", why)
        watched = {m.frame_id: (m.name, codec.cycle_s(m.frame_id))
                   for m in (codec.encoder, codec.pressures, codec.valve_status)
                   if m is not None}
        self.monitor = FrameMonitor(watched, options.timeout_cycles)
        self.stats = LoopStats(self.period_s)
        self.counts: Counter = Counter()
        #: When each kind of trouble first happened (s since the first sample): the
        #: order that :func:`gateway.verdict.verdict` reads the cause from.
        self.first_events_s: dict[str, float] = {}
        self.lockstep = False
        self.truth: list[float | None] = [None] * len(PARAMETER_NAMES)
        # The gateway's own diagnostics, when the DBC has them (0: never sent).
        self._status_cycle_s = codec.cycle_s(codec.status.frame_id) if codec.status else math.inf
        self.status_every = max(1, round(self._status_cycle_s / self.period_s)) \
            if codec.status else 0
        self.estimate_every = max(1, round(codec.cycle_s(codec.estimate.frame_id) /
                                           self.period_s)) if codec.estimate else 0
        # The estimates half a status period after the status: two frames encoded on the
        # same sample made every tenth cycle twice as long as the others (the cycle's p99).
        self._estimate_phase = self.status_every // 2
        self.error: str | None = None  # set when the loop stops on an error
        self.stop_request: int | None = None  # a StopRequest's reason, once one came
        #: Why the loop ended before its duration other than on its own error or a
        #: StopRequest: "interrupted" (the stop event: SIGINT, SIGTERM), "plant_gone"
        #: (no fresh sensor frame for give_up_s), "no_sample" (fresh sensor frames but
        #: no complete sample for give_up_s); None: it did not.
        self.stopped_early: str | None = None
        #: Pairs the sensor frames into samples and numbers them (as the log reader does).
        self.samples: SampleAssembler[EncoderFrame, PressureFrame] = SampleAssembler(
            self.period_s, cfg.supervision.pressure_hold_samples, self.counts, self._note)
        self._pair_wait_s = PAIR_WAIT_PERIODS * self.period_s
        self._pair_ids = (codec.encoder.frame_id, codec.pressures.frame_id)
        self._waiting_since: float | None = None
        self._valve_dtc = False  # J1939: the valve's DM1 has an active trouble code
        self._quiet_from = -math.inf  # lockstep: silence counts from here (a stall's end)
        self._turn_from = -math.inf  # lockstep: the plant's samples are due from here on
        self._last_tx_t: float | None = None  # when the last command went out (clock s)
        self._warned_waiting = False
        self._sample_timeout_s = options.timeout_cycles * self.period_s
        self._events = 0  # fault flags since the last status frame
        self._conditions = 0  # fault flags that hold now
        self._changes = ChangeLog(self.controller)  # the estimator's payload/load changes
        self._tx_counter = Counter()
        self._last_status_t = 0.0
        self._compute_max_s = 0.0  # the longest cycle since the last status frame
        self._misses_reported = 0  # deadline misses up to the last status frame
        self._trace: dict[str, array] = {n: array("d") for n in ("t", "ref", "q", "u")}
        # theta's rows one after the other (float64): 64 bytes a sample, not an array's 176
        self._theta_trace = array("d")
        self._channel = None  # the bus's channel name, as received frames carry it
        self._sent: dict[int, can.Message] = {}  # by CAN ID, sent again (_send)
        # Per-frame logging as set when the node starts (logging's own check per frame
        # took 0.5 us of a 15 us cycle).
        self._log_frames = log.isEnabledFor(FRAME_LOG_LEVEL)
        # A steady sample's two frames read in the kernel too (SampleKernel.pair): the
        # Encoder frame waits here (_stash) for its Pressures frame, and the Pressures
        # record the assembler would hold is decoded only if it is needed (_lazy_pressures).
        self._pairs = self.kernel is not None and not self._log_frames and \
            not set(self._pair_ids) & self._link_ids and \
            self.kernel.reads(codec.sample_layouts(), self.period_s)
        self._stash: can.Message | None = None
        self._lazy_pressures: bytes | None = None
        self._last_null_t = -1.0  # null commands while stale go out once per period
        self._starved_at: float | None = None  # wall time of the last sample read late
        self._stall_max_s = 0.0  # lockstep: the longest time this process did not run
        if options.plant_lockstep:
            self._on_plant_clock(True)
        gc.collect()
        gc.freeze()  # what exists now is never scanned again: shorter collector pauses

    # -- I/O wrappers ----------------------------------------------------------------
    def _send(self, frame_id: int, data: bytes) -> float | None:
        """Send one frame (not in a dry run) and log it; its time, or None if not sent.
        Without a traffic log (which keeps what it is given) one message per CAN ID is
        sent again with new bytes: python-can's buses take what they send from it in
        ``send`` (0.5 us of a cycle's 8 us was building a new one)."""
        msg = self._sent.get(frame_id)
        if msg is None or self.traffic_log is not None:
            msg = can.Message(arbitration_id=frame_id, data=data,
                              is_extended_id=self.codec.is_extended(frame_id), is_rx=False,
                              channel=self._channel)
            if self.traffic_log is None:
                self._sent[frame_id] = msg
        else:
            msg.data[:] = data
            msg.dlc, msg.channel = len(data), self._channel
        if self.opt.dry_run:
            self.counts["frames_not_sent"] += 1
        elif not self._transmit(msg):
            return None
        t = self.clock()
        msg.timestamp = t
        if self.traffic_log is not None:
            self.traffic_log.on_message_received(msg)
        return t

    def _transmit(self, msg: can.Message) -> bool:
        for attempt in range(1 + self.opt.send_retries):
            try:
                self.bus.send(msg, timeout=self.period_s)
                return True
            except can.CanError as exc:  # ENOBUFS and friends: retry with a bound, count
                self.counts["tx_errors"] += 1
                self._events |= FAULT_BITS.BUS_ERROR
                log.debug("send of 0x%03X failed (try %d): %s", msg.arbitration_id,
                          attempt + 1, exc)
                if getattr(exc, "error_code", None) in BUS_DOWN_ERRNOS:
                    self._fail(f"CAN bus went down: {exc}")
                    return False
        return False

    def _next_counter(self, frame_id: int) -> int:
        c = self._tx_counter[frame_id]
        self._tx_counter[frame_id] = (c + 1) & COUNTER_MASK
        return c

    def _send_command(self, mode: int, u: float, source_counter: int) -> float | None:
        self._python_state()
        self.cycle.sent(u)
        fid = self.codec.command.frame_id
        data = self.codec.encode_command(self._next_counter(fid), mode, u, source_counter)
        if self.j1939 is not None:  # from the address claimed, once it may be used
            if not self.j1939.usable(self.clock()):
                self.counts["commands_held_no_address"] += 1
                return None
            fid = self.codec.command_id(self.j1939.address)
        return self._send(fid, data)

    def _send_status(self) -> None:
        if self.codec.status is None:
            return
        fid = self.codec.status.frame_id
        misses = self.stats.deadline_misses
        self._send(fid, self.codec.encode_status(
            self._next_counter(fid), self.supervisor.mode, self._events | self._conditions,
            self.supervisor.safe_entries, misses - self._misses_reported, self._compute_max_s))
        self._last_status_t = self.clock()
        self._events = 0  # events are reported once, conditions while they last
        # DeadlineMisses and ComputeTimeMax are over the status period: a maximum since
        # the start was pinned at the top of its range on a loaded machine.
        self._misses_reported = misses
        self._compute_max_s = 0.0

    def _send_estimate(self) -> None:
        fid = self.codec.estimate.frame_id
        index = ((self._k + self._estimate_phase) // self.estimate_every) % len(PARAMETER_NAMES)
        self._send(fid, self.codec.encode_estimate(self._next_counter(fid), index,
                                                   float(self.controller.theta[index])))

    # -- receive path ----------------------------------------------------------------
    def _filter_bus(self) -> None:
        """On SocketCAN, unless the bus already has filters (python-can's ``--filter``):
        receive filters for the frames the loop reads, and the watch that counts the
        rest (:mod:`gateway.socketcan`)."""
        if self._can_socket() is None or self.bus.filters or self.codec.j1939 is not None:
            return  # (a J1939 node hears every claim and request, from any address)
        read = self.codec.received_ids | self._link_ids
        known = {m.frame_id for m in self.codec.db.messages}
        extended = self.codec.extended_ids
        self.bus.set_filters(loop_filters(read, extended))
        try:
            self._foreign = ForeignFrames(self.bus.channel, known | read, extended)
        except OSError as exc:  # the loop is filtered all the same; the count is not kept
            log.warning("cannot count the frames the filters keep out: %s", exc)

    def _can_socket(self) -> socket.socket | None:
        """The bus's SocketCAN socket, or None on any other interface."""
        sock = getattr(self.bus, "socket", None)
        return sock if isinstance(sock, socket.socket) and sock.family == socket.AF_CAN \
            else None

    def _close_watch(self) -> None:
        if self._foreign is not None:
            self._foreign_count = self._foreign.poll()
            self._foreign.close()
            self._foreign = None

    def on_message(self, msg: can.Message) -> None:
        """Dispatch one received frame by CAN ID; bad frames are counted, never raised."""
        if self.traffic_log is not None:
            self.traffic_log.on_message_received(msg)
        self._channel = msg.channel
        if self._pairs and self.kernel.held and not self._conditions & ~_KERNEL_SERVES and \
                not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame):
            fid = msg.arbitration_id
            if fid == self._pair_ids[0] and self._stash is None and not self.samples.waiting:
                self._stash = msg  # the assembler's place: waiting for its pressures
                return
            if fid == self._pair_ids[1] and self._stash is not None and self._pair(msg):
                return
        self._to_python()
        self._dispatch(msg)

    def _pair(self, msg: can.Message) -> bool:
        """The stashed Encoder frame and its Pressures frame ``msg`` as one steady sample
        in the kernel (:meth:`SampleKernel.pair`); whether it took them. Then the frame
        monitor and the assembler book them as their own paths would have."""
        t0 = time.perf_counter()
        enc, mon, s = self._stash, self.monitor.tracks, self.samples
        fe, fp = self._pair_ids
        t_e, t_p = enc.timestamp, msg.timestamp
        last_e, last_p = mon[fe].last_counter, mon[fp].last_counter
        data = bytes(msg.data)
        limited = self.kernel.pair(bytes(enc.data), data, t_e, t_p, s.k,
                                   -1 if last_e is None else last_e,
                                   -1 if last_p is None else last_p,
                                   -1 if s.last_counter is None else s.last_counter,
                                   s.last_t_s)
        if limited == REFUSED:
            return False
        self._stash = None
        # The command first; the bookkeeping after it is out.
        compute, tx_t = self._command_out(t0, self.kernel.frame())
        c = data[1] & COUNTER_MASK
        self.monitor.on_frame(fe, t_e, c)
        self.monitor.on_frame(fp, t_p, c)
        s.took(c, t_e)
        self._lazy_pressures = data
        if limited:
            self.counts[f"limited_{LIMITS[limited]}"] += 1
        ref, u, _, q = self.kernel.out.tolist()
        self._after_command(t_e, s.k, 1, q, compute, tx_t, GatewayMode.RUN, ref, u)
        return True

    def _to_python(self) -> None:
        """What the compiled pair path holds back, given to the Python path: the last
        Pressures record to the assembler, then a stashed Encoder frame dispatched."""
        if self._lazy_pressures is not None:
            self.samples.last_pressures = self.codec.decode(self._pair_ids[1],
                                                            self._lazy_pressures)
            self._lazy_pressures = None
        if self._stash is not None:
            msg, self._stash = self._stash, None
            self._dispatch(msg)

    def _dispatch(self, msg: can.Message) -> None:
        """One frame (logged already) by CAN ID, on the Python path."""
        if msg.is_error_frame:
            self.counts["error_frames"] += 1
            return
        if msg.is_remote_frame:
            self.counts["unknown_frames"] += 1
            return
        fid = msg.arbitration_id
        if self.j1939 is not None and msg.is_extended_id and self._on_j1939(msg):
            return
        if msg.is_extended_id or self.j1939 is not None:
            fid = self.codec.canonical_id(fid, msg.is_extended_id)
            if fid is None:
                self.counts["unknown_frames"] += 1
                return
        if self.codec.is_own(fid):
            return
        if self._log_frames:
            log.log(FRAME_LOG_LEVEL, "rx %s", msg)
        if fid in self._link_ids:
            self.valve_link.notify(msg)  # heartbeat, SDO, EMCY: the CANopen stack's
            return
        try:
            frame = self.codec.decode(fid, bytes(msg.data))
        except FrameError as exc:
            self.counts[exc.counted_as] += 1
            if isinstance(exc, CrcError):
                self._events |= FAULT_BITS.CRC_ERROR
            if fid in self.monitor.tracks:
                self.monitor.on_discard(fid)
            return
        t = msg.timestamp
        if isinstance(frame, (EncoderFrame, PressureFrame, ValveStatusFrame)):
            verdict = self.monitor.on_frame(fid, t, frame.counter)
            if verdict != FRAME_OK:
                self._events |= FAULT_BITS.COUNTER_ANOMALY
            if verdict in (FRAME_REPEAT, FRAME_OLD):
                return  # not fresh: never acted on
        if isinstance(frame, EncoderFrame):
            for sample in self.samples.encoder(frame, t):
                self._cycle(sample)
        elif isinstance(frame, PressureFrame):
            for sample in self.samples.pressures(frame, t):
                self._cycle(sample)
        elif isinstance(frame, ValveStatusFrame):
            self._on_valve_status(frame)
        elif isinstance(frame, PlantClockFrame):
            self._on_plant_clock(frame.lockstep)
        elif isinstance(frame, DiagnosticFrame):
            self._on_dtcs(frame.dtcs, t)
        elif isinstance(frame, TruthFrame):
            self.truth[frame.index] = frame.value
        elif isinstance(frame, SetpointFrame):
            if self.cycle.stream is None:
                self.counts["setpoints_ignored"] += 1  # (not --reference bus)
            else:  # heard at the last sample's time: the loss is judged in sample time
                self.cycle.setpoint(max(self._k, 0) * self.period_s, frame.value)
        elif isinstance(frame, StopRequestFrame) and self.stop_request is None:
            self.stop_request = frame.reason
            log.warning("stop requested over the bus (reason %d): valve to null, stopping",
                        frame.reason)

    def _on_j1939(self, msg: can.Message) -> bool:
        """A 29-bit frame on a J1939 machine: an address claim or a request is the
        claimer's (what it answers goes out now), and so is the echo of the gateway's
        own frames; whether it was one of those."""
        link = self.j1939
        losses = link.losses
        frames = link.on_frame(msg.arbitration_id, bytes(msg.data), msg.timestamp or self.clock())
        if frames is None:
            return parse_id(msg.arbitration_id).source_address == link.address  # an echo
        if self.traffic_log is not None:
            self.traffic_log.on_message_received(msg)
        for f in frames:
            self._send(f.frame_id, f.data)
        if link.losses > losses:
            self.counts["address_lost_events"] += 1
            self._note("address_lost")
        if link.gave_up():
            self._fail("J1939: the gateway's address was taken and no other is free: stopped")
        return True

    def _on_dtcs(self, dtcs: tuple[tuple[int, int, int], ...], t: float) -> None:
        """The valve's DM1: an active trouble code is a valve fault while it lasts."""
        if self.j1939.on_dtcs(dtcs, t) and dtcs:
            self.counts["valve_dtc_events"] += 1
            self._note("valve_dtc")
            log.warning("valve reports %s", ", ".join(f"SPN {s} FMI {f}" for s, f, _ in dtcs))
        self._valve_dtc = bool(dtcs)
        if dtcs:
            self._set(FAULT_BITS.VALVE_NOT_FOLLOWING, True)

    def _on_plant_clock(self, lockstep: bool) -> None:
        if lockstep and not self.lockstep:
            self.lockstep = self.samples.lockstep = True
            self._pairs = False  # (the pair path takes the real-time rules only)
            for fid in self.monitor.tracks:
                self.monitor.set_timeout(fid, self.opt.lockstep_timeout_s)
            self._sample_timeout_s = self.opt.lockstep_timeout_s
            self._pair_wait_s = 0.5 * self.opt.lockstep_timeout_s  # the plant waits for us
            if self._last_tx_t is not None:
                self._plants_turn(self._last_tx_t)

    def _plants_turn(self, tx_t: float) -> None:
        """Lockstep: a command went out at ``tx_t``; the plant steps on it, so its silence
        counts from then, not from its last frames (the time this process took to
        answer them is its own: a first cycle that loads the compiled code took 0.45 to
        0.8 s under TCG, before the plant's clock frame said lockstep, and made a
        sample timeout in CI). Its sensor frames only: a CANopen valve's heartbeat
        keeps its own clock."""
        self._turn_from = tx_t
        self.monitor.excuse(tx_t)

    def _on_valve_status(self, frame: ValveStatusFrame) -> None:
        self._on_plant_clock(frame.lockstep)
        if self._k < 0 or self.opt.dry_run:  # a valve not commanded need not follow
            return
        fault = self.checks.valve(frame.state == ValveState.FOLLOWING, frame.spool_position_v,
                                  self.supervisor.mode == GatewayMode.RUN) or self._valve_dtc
        if fault and not self._conditions & FAULT_BITS.VALVE_NOT_FOLLOWING:
            self._python_state()  # (the last command, for the warning)
            self.counts["valve_faults"] += 1
            starved = self._starved()
            self.counts["valve_faults_starved"] += starved
            self._note("valve_fault")
            log.warning("valve does not follow: state %d, spool %.3f V, command %.3f V%s",
                        frame.state, frame.spool_position_v, self.cycle.last_command_v,
                        " (this process was starved of CPU just before)" if starved else "")
            # A valve short of commands from a starved CPU (this machine frozen: a
            # virtual machine's host takes its CPUs for 100 ms at a time when they run
            # flat out) is not a failing valve: safe, back when healthy, never a stop.
            real = self.counts["valve_faults"] - self.counts["valve_faults_starved"]
            if not starved and real >= self.cfg.supervision.valve_fault_limit:
                self._fail(f"the valve did not follow its commands {real} times: stopped")
        self._set(FAULT_BITS.VALVE_NOT_FOLLOWING, fault)

    def _on_read(self, delay_s: float, now: float) -> None:
        """A sample's Encoder frame was read ``delay_s`` after it arrived (realtime)."""
        if self.stats.on_read(delay_s, now):
            self._events |= FAULT_BITS.CPU_STARVED
            self._starved_at = now
            self._note("read_late")

    def _starved(self) -> bool:
        """Whether a sample was read late within the last :data:`STARVED_WINDOW_S`."""
        return self._starved_at is not None and \
            self.clock() - self._starved_at <= STARVED_WINDOW_S

    def _set(self, flag: int, on: bool) -> None:
        self._conditions = self._conditions | flag if on else self._conditions & ~flag

    def _fail(self, message: str) -> None:
        """Stop with an error: the loop ends, the valve gets the stop command."""
        if self.error is None:
            self.error = message
            self._note("error")
            log.error("%s", message)

    def _supervise(self, healthy: bool) -> GatewayMode:
        """The supervisor's mode after this judgement; a safe-state entry is noted."""
        self._python_state()
        mode, entered_safe, _ = self.cycle.supervise(healthy)
        if entered_safe:
            self._note("safe_state")
        return mode

    def _note(self, kind: str) -> None:
        """Book the first time ``kind`` of trouble happened (see ``first_events_s``)."""
        if kind not in self.first_events_s:
            if self.lockstep:  # the plant's time, not the wall's: the sample's
                self.first_events_s[kind] = max(0, self._k) * self.period_s
                return
            now = self.clock()
            t0 = self.samples.first_t_s
            self.first_events_s[kind] = max(0.0, now - (now if t0 is None else t0))

    # -- one control cycle -----------------------------------------------------------
    @property
    def _k(self) -> int:
        """The last sample's index (-1 before the first)."""
        return self.samples.k

    def _python_state(self) -> None:
        """The loop's state back in the cycle's Python objects, where the compiled kernel
        held it: before anything but the kernel reads or changes it."""
        if self.kernel is not None and self.kernel.held:
            self._tx_counter[self.codec.command.frame_id] = self.kernel.release()

    def _cycle(self, s: Sample[EncoderFrame, PressureFrame]) -> None:
        """One assembled sample: the control cycle (compiled while the loop is steady),
        the command sent, the trace."""
        t0 = time.perf_counter()
        enc, prs, step = s.encoder, s.pressures, s.steps
        done = (s.t_s, s.k, step, enc.angle_rad, enc.counter, t0)
        kernel = self.kernel
        if kernel is not None and kernel.held and step == 1 and \
                not self._conditions & ~_KERNEL_SERVES:
            limited = kernel.step(s.k * self.period_s, enc.angle_rad, enc.velocity_rad_s,
                                  prs.pressure_a_pa, prs.pressure_b_pa,
                                  prs.pressure_supply_pa, enc.counter)
            if limited != REFUSED:
                if limited:
                    self.counts[f"limited_{LIMITS[limited]}"] += 1
                ref, u, _, _ = kernel.out.tolist()
                self._finish(*done, GatewayMode.RUN, ref, u, kernel.frame())
                return
        self._python_state()
        self._set(FAULT_BITS.NO_COMPLETE_SAMPLE, False)
        sample = Measurement(s.k * self.period_s, enc.angle_rad, enc.velocity_rad_s,
                             prs.pressure_a_pa, prs.pressure_b_pa, prs.pressure_supply_pa, step)
        # The sample's own faults are judged by the cycle; the rest are the frames' and
        # the valve's, which this node keeps.
        elsewhere = self._conditions & _OUT_OF_CONTROL & ~FAULT_BITS.SENSOR_IMPLAUSIBLE
        out = self.cycle.step(sample, healthy=not elsewhere)
        why = out.sensed.implausible
        if why is not None:
            self.counts[f"implausible_{why}"] += 1
        self._set(FAULT_BITS.SENSOR_IMPLAUSIBLE, why is not None)
        if out.sensed.stepped is not None:
            self._note("sensor_step")
            log.warning("%s stepped at %.3f s against the flow model: offsets now A %.0f Pa, "
                        "B %.0f Pa", out.sensed.stepped, sample.t_s,
                        *self.cycle.pressure.offsets_pa)
        stream = self.cycle.stream
        if stream is not None:
            if stream.lost and not self._conditions & FAULT_BITS.SETPOINT_LOST:
                self.counts["setpoint_lost_events"] += 1
                self._note("setpoint_lost")
                log.warning("no setpoint (%s) for %.3g s at %.3f s: the reference holds",
                            stream.spec.source, stream.spec.timeout_s, sample.t_s)
            elif not stream.lost and self._conditions & FAULT_BITS.SETPOINT_LOST:
                log.info("setpoint (%s) back at %.3f s", stream.spec.source, sample.t_s)
            self._set(FAULT_BITS.SETPOINT_LOST, stream.lost)
        if out.sensed.supply_low and not self._conditions & FAULT_BITS.SUPPLY_LOW:
            self.counts["supply_low_events"] += 1
        self._set(FAULT_BITS.SUPPLY_LOW, out.sensed.supply_low)
        if out.entered_safe:
            self._note("safe_state")
        if out.limited is not None:
            self.counts[f"limited_{out.limited}"] += 1
        u = out.command_v
        # What the valve holds: ours, or (dry run) whatever it held, nothing of ours.
        self.cycle.applied(0.0 if self.opt.dry_run else u)
        self._finish(*done, out.mode, out.reference.angle_rad, u, None, out.command_mode)
        kernel = self.kernel
        if kernel is not None and not self._conditions & ~_KERNEL_SERVES and kernel.steady():
            kernel.take(self._tx_counter[self.codec.command.frame_id])

    def _finish(self, t_s: float, k: int, step: int, angle_rad: float, counter: int,
                t0: float, mode: GatewayMode, ref_rad: float, u: float, frame: bytes | None,
                command_mode: CommandMode = CommandMode.CONTROL) -> None:
        """A cycle's end: the command out (``frame``, the kernel's, or one encoded now),
        then :meth:`_after_command`. The sample: received at ``t_s``, index ``k``,
        ``step`` periods after the last, its angle and counter; ``t0``: when its cycle
        began (``time.perf_counter``)."""
        if frame is None:
            compute = time.perf_counter() - t0
            tx_t = self._send_command(command_mode, u, counter)
        else:
            compute, tx_t = self._command_out(t0, frame)
        self._after_command(t_s, k, step, angle_rad, compute, tx_t, mode, ref_rad, u)

    def _command_out(self, t0: float, frame: bytes) -> tuple[float, float | None]:
        """The kernel's command ``frame`` sent: the cycle's compute time (s, since ``t0``)
        and the send's time (None: not sent)."""
        compute = time.perf_counter() - t0
        return compute, self._send(self.codec.command.frame_id, frame)

    def _after_command(self, t_s: float, k: int, step: int, angle_rad: float,
                       compute: float, tx_t: float | None, mode: GatewayMode, ref_rad: float,
                       u: float) -> None:
        """What follows a command sent at ``tx_t`` (None: not sent) for the sample of
        :meth:`_finish`, its cycle ``compute`` s long: its timing, the trace, the
        diagnostics due."""
        self._compute_max_s = max(self._compute_max_s, compute)
        if tx_t is not None:
            self._last_tx_t = tx_t
            if self.lockstep:
                self._plants_turn(tx_t)
            if self.stats.on_cycle(t_s, tx_t, compute, check_deadline=not self.lockstep):
                self._events |= FAULT_BITS.DEADLINE_MISS
                self._note("deadline_miss")
        pressure = self.cycle.pressure
        drifted = pressure.new_drift()
        if drifted is not None:
            self._note("sensor_drift")
            log.warning("%s found drifting at %.3f s against the flow model: offsets now "
                        "A %.0f Pa, B %.0f Pa", drifted, k * self.period_s,
                        *pressure.offsets_pa)
        self._set(FAULT_BITS.PRESSURE_OFFSET, any(pressure.offsets_pa))
        if self._changes.new(k * self.period_s):
            self._events |= FAULT_BITS.PARAMETER_CHANGE
            self._note("parameter_change")
            log.info("a parameter change (payload or load) at %.3f s: d1n and G0 learnt "
                     "again", k * self.period_s)
        tr = self._trace
        tr["t"].append(k * self.period_s)
        tr["ref"].append(ref_rad)
        tr["q"].append(angle_rad if mode == GatewayMode.RUN else float("nan"))
        tr["u"].append(u)
        self._theta_trace.frombytes(self.controller.theta.tobytes())
        n = self.status_every
        if n and k // n != (k - step) // n:
            self._send_status()
        n, k = self.estimate_every, k + self._estimate_phase
        if n and k // n != (k - step) // n:
            self._send_estimate()

    def idle(self, now: float) -> None:
        """Nothing left to read at ``now``: settle a sample still waiting for its
        pressures, then check health."""
        if self._stash is not None:
            self._to_python()  # (its pressures are late: the assembler settles it)
        pending = self.samples.pending_since
        if pending is not None and now - max(pending, self._quiet_from) >= self._pair_wait_s:
            for sample in self.samples.resolve():
                self._cycle(sample)
        self.check_health(now)

    def check_health(self, now: float) -> None:
        """Staleness at ``now``, the safe command while stale, giving up."""
        status_cycle = self._status_cycle_s
        if self._k < 0 and now - self._last_status_t >= status_cycle:
            self._send_status()  # announce the gateway (mode init) before the first sample
        stale = self.monitor.check(now)
        vs = self.codec.valve_status
        enc, prs, vs = (self.codec.encoder.frame_id, self.codec.pressures.frame_id,
                        None if vs is None else vs.frame_id)
        self._set(FAULT_BITS.ENCODER_STALE, enc in stale)
        self._set(FAULT_BITS.PRESSURES_STALE, prs in stale)
        self._set(FAULT_BITS.VALVE_STATUS_STALE, vs in stale)
        link = self.valve_link
        if link is not None and link.started:
            why = link.check(now, self._quiet_from)
            if why is not None and not self._conditions & FAULT_BITS.VALVE_LOST:
                self.counts["valve_lost_events"] += 1
                log.warning("CANopen valve: %s: valve to null", why)
            self._set(FAULT_BITS.VALVE_LOST, why is not None)  # the next sample goes safe
        if self.j1939 is not None and self._k >= 0:
            why = self.j1939.check(now)
            if why is not None and not self._conditions & FAULT_BITS.VALVE_LOST:
                self.counts["valve_lost_events"] += 1
                log.warning("%s: the valve cannot be commanded", why)
            self._set(FAULT_BITS.VALVE_LOST, why is not None)
        if self._k < 0:  # before the first sample: wait (the plant may start later)
            if self._waiting_since is None:
                self._waiting_since = now
            first = self.opt.first_sample_s
            if first > 0 and now - self._waiting_since > first:
                if self.error is None:
                    self.stopped_early = "plant_gone"
                self._fail(f"no sensor sample in {first:g} s: is the plant running?")
                return
            give_up = self.cfg.supervision.give_up_s
            if not self._warned_waiting and give_up > 0 and now - self._waiting_since > give_up:
                self._warned_waiting = True
                log.warning("no sensor sample after %.0f s: waiting for the plant", give_up)
            return
        if enc in stale or prs in stale:
            self._note("stale")
        if now - max(self.samples.last_t_s, self._quiet_from, self._turn_from) > \
                self._sample_timeout_s:
            if not self._conditions & FAULT_BITS.NO_COMPLETE_SAMPLE:
                self.counts["sample_timeouts"] += 1
                self._note("stale")
            self._set(FAULT_BITS.NO_COMPLETE_SAMPLE, True)
        if self._conditions & _NO_SAMPLES:
            self._supervise(False)  # (the cycle's state in its Python objects from here)
            give_up = self.cfg.supervision.give_up_s
            if give_up > 0 and now - self.samples.last_t_s > give_up:
                if self.error is None:  # no sensor frame at all, or no sample of them
                    self.stopped_early = "plant_gone" if enc in stale and prs in stale \
                        else "no_sample"
                self._fail(f"no sensor sample for {now - self.samples.last_t_s:.1f} s: stopped")
            # Null commands while no sample comes; not to a lockstep plant whose valve
            # takes any command as the answer to its latest sample: one of them would
            # step it on, and every command after would land one period late.
            answers_only = self.lockstep and not self.codec.command_names_sample
            if self.supervisor.mode == GatewayMode.SAFE and not answers_only and \
                    now - self._last_null_t >= self.period_s:
                self.cycle.applied(0.0)
                self._send_command(CommandMode.NULL, 0.0, self.samples.last_counter or 0)
                self._last_null_t = now
                if now - self._last_status_t >= status_cycle:
                    self._send_status()

    # -- the loop ----------------------------------------------------------------------
    def receive(self, msg: can.Message, now: float) -> None:
        """One frame read from the bus at ``now`` (the clock's time): how long a sample
        waited to be read (a realtime loop's CPU), the frame itself, then health."""
        if msg.arbitration_id == self._pair_ids[0] and not self.lockstep and msg.timestamp:
            self._on_read(now - msg.timestamp, now)
        self.on_message(msg)
        # Judged at the frame's time, not now: a backlog read after a stall is not stale
        # data while fresher frames wait behind it. Not right after the first half of a
        # sample: its other half is due now.
        if not self._first_half(msg):
            self.check_health(msg.timestamp or now)

    def _first_half(self, msg: can.Message) -> bool:
        """Whether ``msg`` is a sensor frame now waiting for the other of its sample."""
        return (self.samples.waiting or self._stash is not None) and \
            msg.arbitration_id in self._pair_ids

    def _claim_address(self, stop: threading.Event) -> None:
        """J1939-81 at start: claim the address, then hear the bus for 250 ms, sending
        nothing else, until the address is usable (a contest may move it) or none is
        left (the run stops)."""
        for f in self.j1939.start(self.clock()):
            self._send(f.frame_id, f.data)
        while not stop.is_set() and self.error is None and not self.j1939.usable(self.clock()):
            try:
                msg = self.bus.recv(timeout=CLAIM_WAIT_S / 10)
            except can.CanOperationError as exc:
                self._fail(f"CAN bus error during the J1939 address claim: {exc}")
                return
            if msg is None:
                continue
            if msg.is_extended_id and self._on_j1939(msg):
                continue
            self.counts["frames_before_start"] += 1
            if self.traffic_log is not None:
                self.traffic_log.on_message_received(msg)

    def _discard_backlog(self) -> None:
        """Frames that arrived before the loop started (while the process started up)
        are logged and counted, never acted on: answering them would only be late (a
        CANopen valve's heartbeats and SDO answers still go to its link)."""
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanOperationError:
                return
            if msg is None:
                return
            self.counts["frames_before_start"] += 1
            if self.traffic_log is not None:
                self.traffic_log.on_message_received(msg)
            if msg.arbitration_id in self._link_ids:
                self.valve_link.notify(msg)  # a heartbeat is news whenever it came

    def _recv_timeout(self) -> float:
        pending = self.samples.pending_since if self._stash is None else self._stash.timestamp
        if pending is None:
            return self.period_s
        # wake up when its pressures are due
        due = max(pending, self._quiet_from) + self._pair_wait_s
        return max(0.0, due - self.clock())

    def _stalled(self, woke_s: float, slept_s: float, timeout_s: float) -> None:
        """Lockstep: this process woke at ``woke_s`` after ``slept_s`` s since it last
        woke, ``timeout_s`` of it asked for. Much later than asked is a stall of this
        process or of the whole machine, which the plant waited through: not silence."""
        if not self.lockstep:
            return
        stall = lockstep_stall_s(slept_s, timeout_s, self.opt.lockstep_timeout_s)
        if stall:
            self.counts["lockstep_stalls"] += 1
            self._stall_max_s = max(self._stall_max_s, stall)
            self._quiet_from = woke_s
            self.monitor.excuse(woke_s)
            log.info("lockstep: this process did not run for %.0f ms: not the plant's "
                     "silence", 1e3 * stall)

    def _poll_from(self, timeout: float) -> float:
        """With ``wake_early_s``: how long to sleep (of ``timeout``) before polling; all
        of it where no frame is due within it."""
        early = self.opt.wake_early_s
        if self._stash is not None or self.samples.waiting:
            return 0.0  # the other half of a sample: due now
        if self._k < 0 or self.lockstep:
            return timeout
        due = self.samples.last_t_s + self.period_s - self.clock()
        if due + early < 0.0:  # late already beyond the window: sleep for it
            return timeout
        return min(timeout, max(0.0, due - early))

    def _poll(self, timeout: float) -> can.Message | None:
        """Poll the bus (never sleeping in the kernel) for up to ``timeout`` s."""
        deadline = time.perf_counter() + timeout
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is not None or time.perf_counter() >= deadline:
                return msg

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            if self.opt.wake_early_s > 0.0:
                sleep = self._poll_from(timeout)
                if sleep > 0.0:
                    msg = self.bus.recv(timeout=sleep)
                    if msg is not None or sleep >= timeout:
                        return msg
                    timeout -= sleep
                # Poll until a frame, for at most 2 * wake_early_s, then sleep again.
                window = min(timeout, 2.0 * self.opt.wake_early_s)
                msg = self._poll(window)
                return msg if msg is not None or window >= timeout else \
                    self.bus.recv(timeout=timeout - window)
            if not self.opt.busy_poll:
                return self.bus.recv(timeout=timeout)
            return self._poll(timeout)
        except can.CanOperationError as exc:
            self.counts["rx_errors"] += 1
            self._events |= FAULT_BITS.BUS_ERROR
            if exc.error_code in BUS_DOWN_ERRNOS:
                self._fail(f"CAN bus went down: {exc}")
            return None

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Run until ``duration_s`` of sample time has passed, ``stop`` is set, or an
        error stops the loop (the report's ``error`` says which)."""
        start = time.perf_counter()
        n_samples = int(round(self.opt.duration_s / self.period_s))
        # Python's cyclic collector at the loop's pace, not at its own: automatic
        # collection is off for the run (a full collection took 50 ms on the build
        # machine, a middle one 1 ms: deadline misses); the young generations are
        # collected right after a command went out, the oldest not until the run ends
        # (what exists now is frozen).
        automatic = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        collected = young = 0
        if self.j1939 is not None:
            self._claim_address(stop)
        self._discard_backlog()
        if self.j1939 is not None and self.error is None:
            # Who is on the bus: the peers answer with their claims (a lockstep
            # emulator starts on it).
            f = self.j1939.request_claims()
            self._send(f.frame_id, f.data)
        woke = self.clock()
        try:
            while not stop.is_set() and self._k < n_samples - 1 and self.error is None \
                    and self.stop_request is None:
                timeout = self._recv_timeout()
                msg = self._recv(timeout)
                now = self.clock()
                self._stalled(now, now - woke, timeout)
                woke = now
                if msg is not None:
                    self.receive(msg, now)
                else:
                    self.idle(now)
                if self.stats.cycles - collected >= GC_YOUNG_EVERY:
                    collected = self.stats.cycles
                    young += 1
                    gc.collect(1 if young % GC_MIDDLE_EVERY == 0 else 0)
        finally:
            self._to_python()
            self._close_watch()
            if automatic:
                gc.enable()
        if stop.is_set() and self.error is None and self.stop_request is None and \
                self._k < n_samples - 1:  # SIGINT or SIGTERM before the duration passed
            self.stopped_early = "interrupted"
            self._note("interrupted")
        self.supervisor.stop()
        self._send_command(CommandMode.STOP, 0.0, self.samples.last_counter or 0)
        self._send_status()
        return self.report(time.perf_counter() - start)

    # -- results -----------------------------------------------------------------------
    def progress(self) -> str:
        """One line on the run so far: sample time, mode, deadline misses, safe states
        (read from another thread while the loop runs: a snapshot, not a lock)."""
        t = max(self._k, 0) * self.period_s
        return (f"t {t:6.1f} / {self.opt.duration_s:g} s  {mode_name(self.supervisor.mode):7s}"
                f"  deadline misses {self.stats.deadline_misses}"
                f"  safe states {self.supervisor.safe_entries}")

    def _rx_drops(self) -> int | None:
        """The kernel's drop counter of the loop's socket (SocketCAN only, else None)."""
        sock = self._can_socket()
        if sock is None:
            return None
        try:
            return kernel_drops(sock)
        except OSError:  # closed, or a kernel without SO_MEMINFO
            return None

    def result(self, wall_s: float) -> RunResult:
        """The run as a :class:`RunResult`, for the same plots as ``gateway simulate``."""
        self._python_state()
        tr = self._trace
        theta = np.array(self._theta_trace, dtype=float).reshape(-1, len(PARAMETER_NAMES))
        truth = None if any(v is None for v in self.truth) else \
            dict(zip(PARAMETER_NAMES, self.truth))
        return RunResult(self.opt.controller, "can", self.opt.duration_s, wall_s, truth,
                         Trace(np.array(tr["t"]), np.array(tr["ref"]), np.array(tr["q"]),
                               np.array(tr["u"]), theta), self.cfg.safety.command_limit_v,
                         changes_detected(self.controller), tuple(self._changes.times_s))

    def report(self, wall_s: float) -> dict[str, Any]:
        res = self.result(wall_s)
        monitor = self.monitor.summary()
        sensors = [monitor[self.codec.encoder.name], monitor[self.codec.pressures.name]]
        c = self.counts
        # The cycles in control (mode run): the trace's angle, NaN out of control.
        in_control = ~np.isnan(np.asarray(self._trace["q"], dtype=float))
        first_in = int(np.argmax(in_control)) if in_control.any() else None
        return {
            "controller": self.opt.controller,
            "profile": self.codec.profile.name,
            "dry_run": self.opt.dry_run,
            "plant_clock": "lockstep" if self.lockstep else "realtime",
            # The run's sample time (the first sample's to the last one's period end),
            # not the one asked for (an interrupted or stopped run is shorter).
            "duration_s": (self._k + 1) * self.period_s,
            "duration_requested_s": self.opt.duration_s,
            "wall_time_s": wall_s,
            "error": self.error,
            "stop_request": self.stop_request,
            "interrupted": self.stopped_early == "interrupted",
            "stopped_early": self.stopped_early,
            "tracking": {
                **res.tracking(),
                "note": "measured angle (DBC resolution) against the reference, in run mode",
            },
            # The reference's moves asked and run (slowed to what the valve can drive).
            "reference": self.cycle.trajectory.summary(),
            "parameters": {
                "names": list(PARAMETER_NAMES),
                "true": self.truth if all(v is not None for v in self.truth) else None,
                "estimate_final": [float(v) for v in self.controller.theta],
                "changes_detected": res.changes_detected,
                "changes_at_s": list(res.changes_at_s),
            },
            "loop": {
                "cycles": self.stats.cycles,
                "period_us": percentiles_us(self.stats.cycle_period_s),
                "latency_us": percentiles_us(self.stats.latency_s),
                # Sensor frame arrived -> read (realtime only): time waiting for a CPU.
                "read_delay_us": percentiles_us(self.stats.read_delay_s),
                "samples_read_late": self.stats.reads_late,
                "compute_us": percentiles_us(self.stats.compute_s),
                "deadline_misses": self.stats.deadline_misses,
                "safe_state_entries": self.supervisor.safe_entries,
                "final_mode": mode_name(self.supervisor.mode),
                # In control (mode run): how many cycles, from when, and at the last one.
                "cycles_in_control": int(in_control.sum()),
                "first_in_control_s": None if first_in is None else
                self._trace["t"][first_in],
                "in_control_at_end": bool(in_control[-1]) if len(in_control) else False,
                # The last sample, on first_events_s' time scale (lockstep: sample time).
                "last_sample_s": None if self._k < 0 else self._k * self.period_s
                if self.lockstep or self.samples.first_t_s is None
                else self.samples.last_t_s - self.samples.first_t_s,
                "stale_events": sum(f["stale_events"] for f in sensors),
                "sample_timeouts": c["sample_timeouts"],
                # Lockstep: wake-ups this late that were not the plant's silence.
                "lockstep_stalls": c["lockstep_stalls"],
                "lockstep_stall_max_s": self._stall_max_s,
                "crc_errors": c["crc_errors"],
                "counter_errors": sum(f["counter_jumps"] + f["counter_repeats"] +
                                      f["out_of_order"] for f in sensors),
                "counter_jumps": sum(f["counter_jumps"] for f in sensors),
                "counter_repeats": sum(f["counter_repeats"] for f in sensors),
                "alive_counter_repeats": c["alive_counter_repeats"],  # SYNC-numbered devices
                "out_of_order": sum(f["out_of_order"] for f in sensors),
                "frames_lost": sum(f["frames_lost"] for f in sensors),
                "samples_lost": c["samples_lost"],
                "incomplete_samples": c["incomplete_samples"],
                "held_pressures": c["held_pressures"],
                "late_samples": c["late_samples"],
                "duplicate_samples": c["duplicate_samples"],
                "implausible_samples": {k: c[f"implausible_{k}"]
                                        for k in ("range", "jump", "stuck")},
                # Chamber pressure readings found stepping (their offsets taken out),
                # and the offsets in force at the end (Pa).
                "sensor_steps": self.cycle.pressure.steps,
                "sensor_drifts": self.cycle.pressure.drifts,  # slow ones, also taken out
                "pressure_offsets_pa": dict(zip(self.cycle.pressure.steps,
                                                self.cycle.pressure.offsets_pa)),
                "supply_low_events": c["supply_low_events"],
                "valve_faults": c["valve_faults"],
                "valve_faults_starved": c["valve_faults_starved"],  # the CPU's, not the valve's
                "valve_lost_events": c["valve_lost_events"],  # CANopen heartbeat or NMT
                # J1939: trouble codes the valve's DM1 reported, the address taken away.
                "valve_dtc_events": c["valve_dtc_events"],
                "address_lost_events": c["address_lost_events"],
                "commands_held_no_address": c["commands_held_no_address"],
                # Frames of no DBC message: read by the loop, or kept off its socket by
                # the kernel's filters and counted by the watch (the second figure).
                "unknown_frames": c["unknown_frames"] + self._foreign_count,
                "unknown_frames_filtered": self._foreign_count,
                # The loop's own frames dropped by the kernel for a full receive queue.
                "rx_dropped_by_kernel": self._rx_drops(),
                "wrong_dlc": c["wrong_dlc"],
                "malformed_frames": c["malformed_frames"],
                "error_frames": c["error_frames"],
                "tx_errors": c["tx_errors"],
                "rx_errors": c["rx_errors"],
                "frames_before_start": c["frames_before_start"],
                "frames_not_sent": c["frames_not_sent"],
                "commands_limited": {k: c[f"limited_{k}"] for k in ("command", "angle", "ramp")},
                # --reference bus: the setpoint source silent for its timeout; setpoint
                # frames heard by a loop that follows another reference.
                "setpoint_lost_events": c["setpoint_lost_events"],
                "setpoints_ignored": c["setpoints_ignored"],
                "first_events_s": dict(sorted(self.first_events_s.items(),
                                              key=lambda kv: kv[1])),
            },
            "frames": monitor,
            **({"j1939": self.j1939.report()} if self.j1939 is not None else {}),
        }
