"""The plant emulator on a CAN bus: the one module that wires the plant to I/O.

Each period ``T`` (the Encoder's DBC cycle time) the emulator sends an Encoder and a
Pressures frame with the same alive counter, then advances the plant by ``T`` holding the
latest valid valve command. Two clocks:

``realtime``
    periods start on an absolute-deadline clock; a command that arrives before the next
    period starts is applied from then on. Periods without a valid command are counted as
    missed; a command computed from an older sample (its ``SourceCounter``) as late.
``lockstep``
    the plant advances one period per valve command computed from the latest sample (or
    after ``lockstep_timeout_s`` of wall time), so a run is deterministic whatever the
    speed of the machine. It sends its first sample only once a gateway is on the bus
    (its GatewayStatus, sent from start-up, or a command), so either may start first.

Like a real valve, the spool returns to null after ``null_after_periods`` periods without
a valid command. Bad frames are counted by kind, never raised.

The scenario's ``payload`` and ``load_torque`` entries are handed to the plant
(:meth:`SensedPlant.follow`), which applies them at its sample time; their start and end
are fault events like the others', and the PlantTruth frames announce the parameters in
force from the period they change in.

On a J1939 DBC (``dbc/j1939_machine.dbc``) the emulator is a J1939 machine of three
devices (:mod:`plant_emulator.j1939_devices`): they claim their addresses at boot, answer
Requests for Address Claimed, and one that loses its address goes silent. Each period:
EmulatorClock (every tenth), DM1 (every second, and at once when its trouble codes
change), AVEF0, BoomAngle and BoomPressures, all 29-bit. An AVC (by PGN, from any
source) answers the latest sample. A command timeout blocks the valve (AVEF BLOCKED) with
SPN 1907 FMI 9 active in DM1 until commands come again; a stuck spool is AVEF ERROR and
SPN 1907 FMI 7.
"""

from __future__ import annotations

import errno
import gc
import logging
import threading
import time
from array import array
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import can
import numpy as np

from hydraulic_hil_dbc import j1939
from hydraulic_hil_dbc.e2e import COUNTER_MASK
from hydraulic_hil_dbc.realtime import lockstep_stall_s, wake_early_refusal
from hydraulic_hil_dbc.values import PARAMETER_NAMES, CommandMode, ValveState

from .codec import FMI_STUCK, FMI_UPDATE_RATE, SPN_VALVE_FLOW, CommandError, PlantCodec
from .cia408 import Cia408Valve
from .faults import FaultInjector, ParameterSchedule, Scenario, check_address_claims
from .j1939_devices import DeviceEvent, J1939Devices
from .params import ConfigError, PlantEmulatorError, PlantParams
from .sensors import SensedPlant

log = logging.getLogger(__name__)
#: errno values of a send or receive on an interface that is down or gone.
BUS_DOWN_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO)
FRAME_LOG_LEVEL = 5  # below DEBUG, as python-can does for per-frame messages
GC_YOUNG_EVERY = 16  # periods between collections of the collector's youngest generation
GC_MIDDLE_EVERY = 16  # young collections between collections of the middle generation
#: J1939: the EmulatorClock goes out in every this many periods (the DBC's comment).
CLOCK_EVERY_PERIODS = 10
#: Lockstep on a J1939 machine: after how long (wall s) without a gateway heard the valve
#: starts asking for the bus's address claims (a gateway that started first asked before
#: this process listened; one starting now is heard asking by itself), how often it asks,
#: and how long after a gateway's claim it waits for that gateway's own Request.
ASK_GATEWAY_AFTER_S = 60.0
ASK_GATEWAY_EVERY_S = 1.0
#: NAME 0: the highest priority there is, which the address_claim fault claims with.
TOP_NAME = j1939.Name.from_value(0)


class BusDown(PlantEmulatorError):
    """The CAN interface went down or away while running."""


@dataclass(frozen=True)
class EmulatorOptions:
    mode: str = "realtime"  # or "lockstep"
    null_after_periods: int = 10
    lockstep_timeout_s: float = 1.0
    duration_s: float | None = None  # simulated seconds; None runs until stopped
    # Realtime: sleep until this long (s) before each period's deadline, then poll the
    # bus until it (an idle CPU woken by its timer wakes up late: the frames would).
    wake_early_s: float = 0.0


@dataclass
class EmulatorStats:
    periods: int = 0
    commands: int = 0
    missed_periods: int = 0
    late_commands: int = 0
    null_entries: int = 0
    bad_frames: Counter = field(default_factory=Counter)
    send_errors: int = 0
    receive_errors: int = 0
    commands_ignored: int = 0
    wall_s: float = 0.0
    final_state: str = "null"
    fault_events: list = field(default_factory=list)
    faults_injected: dict = field(default_factory=dict)
    #: Per answered sample: its Encoder frame sent -> the first command naming it (its
    #: SourceCounter) received, in s (the bus's receive time stamp).
    round_trip_s: array = field(default_factory=lambda: array("d"))
    unanswered: int = 0
    period_s: float = 0.0
    #: Realtime mode, per period: how late its sensor frames went out after the
    #: period's deadline (s), the emulator's own timing (a starved emulator shows here).
    send_late_s: array = field(default_factory=lambda: array("d"))
    #: Periods it fell more than one period behind and restarted its clock from now.
    overruns: int = 0
    #: Lockstep: waits for a command that this process woke from much later than asked
    #: (it, or the machine, stopped): started over, not a silent gateway.
    lockstep_stalls: int = 0
    #: Null entries (no command for null_after periods) while its own clock slipped.
    null_entries_own_lateness: int = 0
    #: What ``--realtime`` / ``--cpu`` put in force (hydraulic_hil_dbc.realtime).
    realtime: dict | None = None
    #: J1939: the devices' claim events (claimed, defended, lost, cannot_claim), None
    #: on another DBC; ``address_lost`` counts the devices that lost their address, and
    #: ``frames_silenced`` their frames not sent since.
    address_events: list | None = None
    address_lost: int = 0
    frames_silenced: int = 0

    def round_trip(self) -> dict:
        """The loop's latency as the valve sees it: p50, p99, max (us) and the samples
        whose first answer came later than one period (``late``) or never (``unanswered``,
        counted from the first answer on)."""
        rt = np.asarray(self.round_trip_s) * 1e6
        if not len(rt):
            return {"answered": 0, "p50": None, "p99": None, "max": None, "late": 0,
                    "unanswered": self.unanswered}
        p50, p99 = np.percentile(rt, [50, 99])
        return {"answered": len(rt), "p50": float(p50), "p99": float(p99),
                "max": float(rt.max()), "late": int((rt > self.period_s * 1e6).sum()),
                "unanswered": self.unanswered}

    def own_timing(self) -> dict:
        """The emulator's own clock: its sensor frames' lateness after each period's
        deadline (p50, p99, max in us), the periods sent more than half a period late,
        the overruns (more than a period behind: periods lost), and the null entries
        during which its own clock slipped (its CPU, not the gateway's silence), and
        in lockstep the waits for a command it woke from much too late."""
        late = np.asarray(self.send_late_s) * 1e6
        spread = None if not len(late) else dict(zip(
            ("p50", "p99", "max"), (float(v) for v in (*np.percentile(late, [50, 99]),
                                                       late.max()))))
        return {"send_late_us": spread,
                "late_periods": int((late > 0.5 * self.period_s * 1e6).sum()),
                "overruns": self.overruns,
                "lockstep_stalls": self.lockstep_stalls,
                "null_entries_own_lateness": self.null_entries_own_lateness}

    def as_dict(self) -> dict:
        return {"periods": self.periods, "commands": self.commands,
                "round_trip_us": self.round_trip(),
                "final_state": self.final_state,
                "missed_periods": self.missed_periods, "late_commands": self.late_commands,
                "null_entries": self.null_entries, "bad_frames": dict(self.bad_frames),
                "send_errors": self.send_errors, "receive_errors": self.receive_errors,
                "commands_ignored": self.commands_ignored,
                "wall_s": self.wall_s, "faults_injected": self.faults_injected,
                "fault_events": self.fault_events, "own_timing": self.own_timing(),
                "realtime": self.realtime,
                **({} if self.address_events is None else {
                    "j1939": {"address_events": self.address_events,
                              "address_lost": self.address_lost,
                              "frames_silenced": self.frames_silenced}})}


class Emulator:
    """Valve, cylinder and sensors behind one CAN bus."""

    def __init__(self, bus: can.BusABC, codec: PlantCodec, plant: SensedPlant,
                 options: EmulatorOptions, clock: Callable[[], float] = time.monotonic,
                 faults: Scenario | None = None,
                 stamp_clock: Callable[[], float] = time.time) -> None:
        """``clock`` paces the periods; ``stamp_clock`` is the clock of the bus's receive
        time stamps (``time.time`` for python-can's interfaces), for the round trip."""
        self.bus = bus
        self.stamp_clock = stamp_clock
        self.codec = codec
        self.plant = plant
        self.opt = options
        self.clock = clock
        self.period_s = codec.sample_cycle_s
        why = wake_early_refusal(options.wake_early_s, self.period_s)
        if why is not None:
            raise ConfigError(why)
        self.status_every = max(1, round(codec.status_cycle_s / self.period_s))
        #: With a CiA 408 DBC: the CANopen side of the valve (NMT, SDO, heartbeat).
        self.valve = Cia408Valve(bus) if codec.cia408 else None
        self.truth_every = 0 if codec.truth is None else max(
            1, round(codec.cycle_s("PlantTruth") / self.period_s))
        #: With a J1939 DBC: the valve's, angle sensor's and pressure transmitter's claims.
        self.j1939: J1939Devices | None = None
        if codec.j1939:
            sender = {role: msg.senders[0] for role, msg in (
                ("valve", codec.valve_status), ("angle", codec.encoder),
                ("pressure", codec.pressures))}
            self.j1939 = J1939Devices({role: (node, codec.addresses[node])
                                       for role, node in sender.items()})
            self.dm1_every = max(1, round(codec.cycle_s(codec.dm1.name) / self.period_s))
        self._command_timeout = False  # J1939: commands stopped while following
        self._fail_safe = j1939.FailSafeMode.BLOCK  # J1939: the latest AVC's
        self._dtcs: tuple[tuple[int, int], ...] = ()  # J1939: the active (SPN, FMI)
        self._occurrences: Counter = Counter()  # J1939: per (SPN, FMI), activations
        self.stats = EmulatorStats()
        if codec.j1939:
            self.stats.address_events = []
        self._u = 0.0
        self._state = ValveState.NULL
        self._since_command = 0
        self._k = 0  # sample index
        self._status_counter = 0
        self._truth_counter = 0
        self._got_command_for_k = False
        self._sent_counter = -1  # alive counter of this sample's Encoder frame
        self.stats.period_s = self.period_s
        # When each of the last 16 samples' Encoder frame went out (on stamp_clock) and
        # whether a command has answered it yet.
        self._sent_t = [0.0] * 16
        self._answered = [True] * 16
        self._any_answer = False
        self._ps_nominal = plant.params.supply.supply_pressure_pa
        check_address_claims(faults or Scenario(), codec.addresses)
        # (the fault targets by their role in the project's DBC)
        self.faults = FaultInjector(faults or Scenario(), codec.fault_targets(),
                                    self.codec.protect, counter_of=codec.counter_of)
        schedule = ParameterSchedule.from_scenario(self.faults.scenario)
        if schedule:  # payload and load_torque change the plant: its business
            plant.follow(schedule)
        self._truth: list[float] = []
        self._truth_params: PlantParams | None = None  # what _truth was computed from
        self._update_truth()

    def _update_truth(self) -> bool:
        """Recompute the announced truth (``PARAMETER_NAMES`` order) when the plant's parameters
        changed; return whether they did."""
        params = self.plant.params
        if params is self._truth_params:
            return False
        truth = self.plant.true_parameters()
        self._truth = [float(truth[n]) for n in PARAMETER_NAMES]
        self._truth_params = params
        return True

    # -- I/O wrappers --------------------------------------------------------------
    def _send(self, frame_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data,
                                      is_extended_id=self.codec.is_extended(frame_id)),
                          timeout=self.period_s)
        except can.CanError as exc:  # e.g. ENOBUFS: full tx queue
            self.stats.send_errors += 1
            if getattr(exc, "error_code", None) in BUS_DOWN_ERRNOS:
                raise BusDown(f"CAN bus went down: {exc}") from exc
            log.debug("send of 0x%03X failed: %s", frame_id, exc)

    def on_message(self, msg: can.Message) -> None:
        """Dispatch one received frame: valve commands are used, the rest ignored."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.stats.bad_frames["error_or_remote"] += 1
            return
        if self.valve is not None and msg.arbitration_id in self.valve.ids:
            self.valve.notify(msg)  # NMT command or SDO request: the CANopen stack's
            return
        if self.j1939 is not None:
            if not self._on_j1939(msg):
                return
        elif msg.arbitration_id != self.codec.command.frame_id or \
                msg.is_extended_id != self.codec.is_extended(msg.arbitration_id):
            return  # not for the valve: other traffic is normal on a shared bus
        log.log(FRAME_LOG_LEVEL, "rx %s", msg)
        try:
            cmd = self.codec.decode_command(bytes(msg.data))
        except CommandError as exc:
            self.stats.bad_frames[exc.kind] += 1
            return
        if not self.codec.names_sample:
            # A PDO, an AVC or a profile's command without a source counter names no
            # sample: it answers the latest.
            if self.valve is not None and not self.valve.accept(cmd.mode):
                return
            cmd = replace(cmd, counter=0, source_counter=self._sent_counter & COUNTER_MASK)
        self.stats.commands += 1
        sc = cmd.source_counter
        if not self._answered[sc]:
            self._answered[sc] = self._any_answer = True
            self.stats.round_trip_s.append(msg.timestamp - self._sent_t[sc])
        if self.faults.commands_ignored():
            self.stats.commands_ignored += 1
            return
        if cmd.mode == CommandMode.STOP:  # the gateway is leaving: null now, whatever the sample
            self._any_answer = False  # later samples are not its to answer
            self._u, self._state = 0.0, ValveState.NULL
            self._since_command = 0
            self._got_command_for_k = True
            return
        if cmd.source_counter != self._sent_counter:
            self.stats.late_commands += 1
            if self.opt.mode == "lockstep":
                return
        self._u = cmd.command_v if cmd.mode == CommandMode.CONTROL else 0.0
        self._state = ValveState.FOLLOWING if cmd.mode == CommandMode.CONTROL else ValveState.NULL
        self._since_command = 0
        self._got_command_for_k = True
        self._command_timeout = False
        if cmd.fail_safe is not None:
            self._fail_safe = j1939.FailSafeMode(cmd.fail_safe)

    # -- J1939 ---------------------------------------------------------------------
    def _on_j1939(self, msg: can.Message) -> bool:
        """A received frame on a J1939 DBC: address claims and requests go to the
        devices' claimers; return whether it is an AVC for the valve (which only a
        valve that holds its address takes: one that lost it is off the network)."""
        if not msg.is_extended_id:
            return False
        frames, events = self.j1939.on_frame(msg.arbitration_id, bytes(msg.data),
                                             self._k * self.period_s)
        self._claim_io(frames, events)
        return (j1939.message_key(msg.arbitration_id)[0] == self.codec.avc_pgn
                and self.j1939.holds("valve"))

    def _claim_io(self, frames: list[j1939.Frame], events: list[DeviceEvent]) -> None:
        """Send the claimers' frames, book and log their events."""
        for ev in events:
            self.stats.address_events.append(ev.as_dict())
            e = ev.event
            if e.kind == "lost":
                self.stats.address_lost += 1
                log.warning("J1939: %s lost address 0x%02X to NAME 0x%016X at t = %.3f s: "
                            "Cannot Claim, silent from now on", ev.node, e.address,
                            e.other.value if e.other else 0, e.t)
            elif e.kind == "defended":
                log.info("J1939: %s defended address 0x%02X against NAME 0x%016X",
                         ev.node, e.address, e.other.value if e.other else 0)
            elif e.kind == "claimed":
                log.info("J1939: %s claimed address 0x%02X", ev.node, e.address)
        for f in frames:
            self._send(f.frame_id, f.data)

    def _boot_j1939(self) -> None:
        """Every device claims its address (before the first sample)."""
        self._claim_io(*self.j1939.boot(self._k * self.period_s))

    def _address_claim_faults(self, t_s: float) -> None:
        """The ``address_claim`` faults starting now: a claim with NAME 0 from the
        target node's address, once; the emulator's own devices hear it too."""
        for f in self.faults.started("address_claim"):
            fid, data = self.codec.encode_address_claim(TOP_NAME, self.codec.addresses[f.target])
            log.warning("fault address_claim: Address Claimed from 0x%02X (%s) with NAME 0",
                        fid & 0xFF, f.target)
            self._send(fid, data)
            self._claim_io(*self.j1939.on_frame(fid, data, t_s))

    def _j1939_status_frames(self) -> list[tuple[int, bytes]]:
        """EmulatorClock (every tenth period), DM1 (its cycle, or a change of its trouble
        codes) and AVEF0: the valve's frames before the sample."""
        c = self.codec
        frames = []
        lockstep = self.opt.mode == "lockstep"
        if self._k % CLOCK_EVERY_PERIODS == 0:
            frames.append((c.clock_message.frame_id, c.encode_emulator_clock(lockstep)))
        stuck = self.faults.stuck_spool_v() is not None
        dtcs = tuple(d for d, on in (((SPN_VALVE_FLOW, FMI_STUCK), stuck),
                                     ((SPN_VALVE_FLOW, FMI_UPDATE_RATE),
                                      self._command_timeout)) if on)
        changed = dtcs != self._dtcs
        if changed:
            for d in dtcs:
                if d not in self._dtcs:
                    self._occurrences[d] = min(self._occurrences[d] + 1, 126)
            log.info("J1939 DM1 at sample %d: %s", self._k, ", ".join(
                f"SPN {s} FMI {f}" for s, f in dtcs) or "no active trouble code")
            self._dtcs = dtcs
        if changed or self._k % self.dm1_every == 0:
            frames.append((c.dm1.frame_id, c.encode_dm1(tuple(
                j1939.Dtc(s, f, self._occurrences[(s, f)]) for s, f in dtcs))))
        if self._k % self.status_every == 0:
            state = (j1939.AuxValveState.ERROR if stuck else j1939.AuxValveState.BLOCKED
                     if self._command_timeout else None)
            frames.append((c.valve_status.frame_id,
                           c.encode_avef(self._spool_v(), state, self._fail_safe)))
        return frames

    # -- one period ------------------------------------------------------------------
    def _spool_v(self) -> float:
        stuck = self.faults.stuck_spool_v()
        if stuck is not None:
            return stuck
        return float(self.plant.plant.x[4]) if self.plant.params.valve.spool_dynamics \
            else self._u

    def send_samples(self) -> None:
        """Start period ``k``: switch faults, then send status, sensor and truth frames."""
        t_s = self._k * self.period_s
        if self.j1939 is not None and not self.j1939.booted:
            self._boot_j1939()
        for ev in self.faults.begin_period(self._k, t_s):
            wall = time.time()
            self.stats.fault_events.append({**asdict(ev), "wall_time": wall})
            log.warning("fault %s %s at sample %d (t = %.3f s, counter %d, wall %.6f)",
                        ev.fault, ev.what, ev.sample, ev.t_s, ev.sample & COUNTER_MASK, wall)
        ps = self.faults.supply_pressure_pa(self._ps_nominal)
        if ps != self.plant.plant.supply_pressure_pa:
            self.plant.plant.supply_pressure_pa = ps
        if self._update_truth() and self._k > 0:
            log.info("plant parameters changed at sample %d (t = %.3f s): %s", self._k, t_s,
                     ", ".join(f"{n} = {v:.6g}" for n, v in zip(PARAMETER_NAMES, self._truth)))
        if self.j1939 is not None:
            self._address_claim_faults(t_s)
        frames = []
        # Status first, so that a gateway knows the plant's clock before the first sample.
        if self.j1939 is not None:
            frames += self._j1939_status_frames()
        elif self._k % self.status_every == 0 and self.valve is None and \
                self.codec.valve_status is not None:
            frames.append((self.codec.valve_status.frame_id, self.codec.encode_valve_status(
                self._status_counter, self._state, self.opt.mode == "lockstep",
                self._spool_v(), self.stats.missed_periods, sum(self.stats.bad_frames.values()))))
            self._status_counter += 1
        elif self._k % self.status_every == 0 and self.valve is not None and \
                self.valve.operational:  # TPDO1
            frames.append((self.codec.valve_status.frame_id, self.codec.encode_valve_tpdo(
                self.valve.status_rmhd, self.opt.mode == "lockstep", self._spool_v())))
        sync = self.codec.sync_frame(self._k)  # a profile's SYNC: first, it starts the sample
        if sync is not None:
            frames.insert(0, sync)
        r = self.plant.read()
        k = self._k & COUNTER_MASK
        fault = self.faults.sensor
        vel = None if r.velocity_rad_s is None else fault("velocity", r.velocity_rad_s)
        frames.append((self.codec.encoder.frame_id, self.codec.encode_encoder(
            k, fault("angle", r.angle_rad), vel)))
        frames.append((self.codec.pressures.frame_id, self.codec.encode_pressures(
            k, fault("pressure_a", r.pressure_a_pa), fault("pressure_b", r.pressure_b_pa),
            fault("supply", ps))))
        if self.truth_every and self._k % self.truth_every == 0:
            i = self._truth_counter % len(PARAMETER_NAMES)
            frames.append((self.codec.truth.frame_id,
                           self.codec.encode_truth(self._truth_counter, i, self._truth[i])))
            self._truth_counter += 1
        enc_id = self.codec.encoder.frame_id
        silent = self.j1939.silent_addresses() if self.j1939 is not None else ()
        for fid, data in self.faults.frames(frames):  # all built first: sent back to back
            if silent and (fid & 0xFF) in silent:  # J1939: a device without its address
                self.stats.frames_silenced += 1
                continue
            if fid == enc_id:
                c = self.codec.counter_of(fid, data)
                if self._any_answer and not self._answered[c]:
                    self.stats.unanswered += 1  # 16 samples ago: never answered
                self._sent_t[c], self._answered[c] = self.stamp_clock(), False
            self._send(fid, data)
        self._sent_counter = self.faults.counters.get(enc_id, self._k & COUNTER_MASK)

    def advance(self) -> None:
        """End period ``k``: book a missing command, integrate the plant over one period."""
        if not self._got_command_for_k:
            self.stats.missed_periods += 1
            self._since_command += 1
            if self._since_command >= self.opt.null_after_periods and \
                    self._state != ValveState.NULL:
                self._u = 0.0
                self._state = ValveState.NULL
                self.stats.null_entries += 1
                if self.j1939 is not None:  # fail-safe block, DM1 SPN 1907 FMI 9
                    self._command_timeout = True
                # Its own clock slipping over those periods (a starved emulator) is not
                # the gateway's silence: said, and counted apart.
                own = max(self.stats.send_late_s[-self._since_command:], default=0.0)
                starved = own > 0.5 * self.period_s
                self.stats.null_entries_own_lateness += starved
                log.info("no valid valve command for %d periods: spool to null%s",
                         self._since_command,
                         f" (this emulator itself ran up to {own * 1e3:.1f} ms late: "
                         f"its CPU, not the gateway)" if starved else "")
        stuck = self.faults.stuck_spool_v()
        self.plant.advance(self._u if stuck is None else stuck, self.period_s)
        self._k += 1
        self.stats.periods += 1
        self._got_command_for_k = False

    def _done(self, stop: threading.Event) -> bool:
        d = self.opt.duration_s
        return stop.is_set() or (d is not None and self._k * self.period_s >= d - 1e-12)

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanOperationError as exc:
            self.stats.receive_errors += 1
            if exc.error_code in BUS_DOWN_ERRNOS:
                raise BusDown(f"CAN bus went down: {exc}") from exc
            log.debug("receive failed: %s", exc)
            return None

    def _drain_until(self, deadline: float, stop: threading.Event) -> None:
        early = self.opt.wake_early_s
        while not stop.is_set():
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                return
            # (with wake_early_s: asleep until that long before the deadline, then polling)
            msg = self._recv(0.0 if remaining <= early else remaining - early)
            if msg is not None:
                self.on_message(msg)

    def _await_command(self, stop: threading.Event) -> None:
        """Lockstep: read until the command computed from the sample just sent, or
        ``lockstep_timeout_s`` of wall time without one. A wake-up much later than asked
        (``hydraulic_hil_dbc.realtime.lockstep_stall_s``) is this process's stall, or
        the machine's, that the gateway shared: the wait starts over."""
        timeout = self.opt.lockstep_timeout_s
        woke = self.clock()
        deadline = woke + timeout
        while not stop.is_set():
            wait = deadline - woke
            if wait <= 0.0:
                return
            msg = self._recv(wait)
            now = self.clock()
            if lockstep_stall_s(now - woke, wait, timeout):
                self.stats.lockstep_stalls += 1
                deadline = now + timeout
            woke = now
            if msg is not None:
                self.on_message(msg)
                if self._got_command_for_k:
                    return

    def _wait_for_gateway(self, stop: threading.Event) -> None:
        """Lockstep: hold at t = 0 until a gateway is on the bus (its status or command;
        J1939: its Request for Address Claimed, which it sends once its own claim's
        250 ms are over and it may talk, or an AVC).

        A J1939 gateway that started first has asked before this process listened, and
        waits for samples that will not come: after :data:`ASK_GATEWAY_AFTER_S` of that,
        the valve asks the bus for its claims every :data:`ASK_GATEWAY_EVERY_S`. A claim from an address none of the
        emulator's devices hold is a gateway: one that is starting sends its Request
        ``CLAIM_WAIT_S`` after it, as without the question; one that was up already only
        answers, and the samples start :data:`ASK_GATEWAY_EVERY_S` after its answer."""
        if self.j1939 is not None:
            own = {d.address for d in self.j1939.devices.values()}
            asked = talks_at = None
            waiting_since = self.clock()
            while not stop.is_set():
                now = self.clock()
                if talks_at is not None and now >= talks_at:
                    return
                if talks_at is None and now - waiting_since >= ASK_GATEWAY_AFTER_S and \
                        (asked is None or now - asked >= ASK_GATEWAY_EVERY_S):
                    asked = now
                    f = j1939.request(j1939.PGN_ADDRESS_CLAIMED,
                                      self.j1939.devices["valve"].address)
                    self._send(f.frame_id, f.data)
                msg = self._recv(0.1 if talks_at is None else max(0.0, talks_at - now))
                if msg is None or not msg.is_extended_id:
                    continue
                self.on_message(msg)  # claims answered, an AVC taken
                pid = j1939.parse_id(msg.arbitration_id)
                if pid.pgn == self.codec.avc_pgn or (
                        pid.pgn == j1939.PGN_REQUEST and len(msg.data) >= 3 and
                        int.from_bytes(bytes(msg.data[:3]), "little") == j1939.PGN_ADDRESS_CLAIMED):
                    return
                if pid.pgn == j1939.PGN_ADDRESS_CLAIMED and talks_at is None and \
                        pid.source_address not in own | {j1939.NULL_ADDRESS}:
                    talks_at = self.clock() + ASK_GATEWAY_EVERY_S
            return
        if self.codec.gateway_status_id is None and self.valve is None:
            return  # a machine's gateway speaks only to answer: the loop sends until it does
        ids = {self.codec.command.frame_id, self.codec.gateway_status_id}
        while not stop.is_set():
            msg = self._recv(0.1)
            if msg is not None and msg.arbitration_id in ids:
                if msg.arbitration_id == self.codec.command.frame_id:
                    self.on_message(msg)
                return
            if msg is not None and self.valve is not None:
                self.on_message(msg)  # a CANopen valve is configured before the loop

    def run(self, stop: threading.Event) -> EmulatorStats:
        """Run until ``stop`` is set or the duration is reached; return the statistics.

        Raises
        ------
        BusDown
            When the interface goes away; ``stats`` holds the run up to then.
        """
        if self.valve is not None:
            self.valve.boot()
        if self.j1939 is not None:  # claims first: in lockstep before the gateway is heard
            self._boot_j1939()
        start = self.clock()
        try:
            self._run(stop, start)
        finally:
            if self.valve is not None:
                self.valve.close()
            self.stats.wall_s = self.clock() - start
            self.stats.faults_injected = dict(self.faults.injected)
            self.stats.final_state = "fault" if self._state not in (
                ValveState.NULL, ValveState.FOLLOWING) else ValveState(self._state).name.lower()
        return self.stats

    def _run(self, stop: threading.Event, start: float) -> None:
        # Python's cyclic collector at the emulator's pace: automatic collection off for
        # the run (a full collection stalls the process for tens of ms), the youngest
        # generations collected every GC_YOUNG_EVERY periods right after the sensor
        # frames went out; what exists at the start is frozen, never scanned again.
        automatic = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            # The first deadline from now: the collection above took tens of ms, which
            # period 0 would otherwise have been late by.
            self._periods(stop, self.clock())
        finally:
            if automatic:
                gc.enable()

    def _send_samples(self) -> None:
        self.send_samples()
        n = self.stats.periods
        if n % GC_YOUNG_EVERY == 0:
            gc.collect(1 if n % (GC_YOUNG_EVERY * GC_MIDDLE_EVERY) == 0 else 0)

    def _periods(self, stop: threading.Event, start: float) -> None:
        if self.opt.mode == "lockstep":
            self._wait_for_gateway(stop)
            while not self._done(stop):
                self._send_samples()
                self._await_command(stop)
                if stop.is_set():
                    break
                if not self.stats.commands and self.codec.gateway_status_id is None:
                    continue  # no gateway heard yet on a machine's bus: this sample again
                self.advance()
        else:
            # Absolute deadlines: period k's frames are due at start + k T, whatever
            # the previous period took.
            next_t = start
            while not self._done(stop):
                self.stats.send_late_s.append(max(0.0, self.clock() - next_t))
                self._send_samples()
                next_t += self.period_s
                self._drain_until(next_t, stop)
                if stop.is_set():
                    break
                self.advance()
                late = self.clock() - next_t
                if late > self.period_s:  # far behind: do not try to catch up in a burst
                    self.stats.overruns += 1
                    next_t = self.clock()


def start_in_thread(bus: can.BusABC, mode: str = "realtime", duration_s: float | None = None,
                    sensing: str = "dbc", seed: int = 0, params: str | None = None,
                    dbc: str | None = None, faults: Scenario | None = None,
                    lockstep_timeout_s: float = 1.0,
                    profile: str | None = None) -> tuple[threading.Thread, threading.Event, Emulator]:
    """Run an emulator on ``bus`` in a daemon thread (for an in-process virtual bus);
    ``profile`` (a device profile's file) as ``plant-emulator run --profile``.

    Returns the thread, the event that stops it, and the emulator (its ``stats``).
    """
    from .codec import plant_codec
    from .sensors import make_plant

    emulator = Emulator(bus, plant_codec(dbc, profile),
                        make_plant(sensing, seed, params, scenario=faults),
                        EmulatorOptions(mode=mode, duration_s=duration_s,
                                        lockstep_timeout_s=lockstep_timeout_s), faults=faults)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.run, args=(stop,), name="plant-emulator",
                              daemon=True)
    thread.start()
    return thread, stop, emulator
