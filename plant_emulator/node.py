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
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import can

from .codec import (MODE_CONTROL, MODE_STOP, STATE_FOLLOWING, STATE_NULL, TRUTH_NAMES, CommandError,
                    PlantCodec)
from .sensors import SensedPlant

log = logging.getLogger(__name__)
FRAME_LOG_LEVEL = 5  # below DEBUG, as python-can does for per-frame messages


@dataclass(frozen=True)
class EmulatorOptions:
    mode: str = "realtime"  # or "lockstep"
    null_after_periods: int = 10
    lockstep_timeout_s: float = 1.0
    duration_s: float | None = None  # simulated seconds; None runs until stopped


@dataclass
class EmulatorStats:
    periods: int = 0
    commands: int = 0
    missed_periods: int = 0
    late_commands: int = 0
    null_entries: int = 0
    bad_frames: Counter = field(default_factory=Counter)
    send_errors: int = 0
    wall_s: float = 0.0
    final_state: str = "null"

    def as_dict(self) -> dict:
        return {"periods": self.periods, "commands": self.commands,
                "final_state": self.final_state,
                "missed_periods": self.missed_periods, "late_commands": self.late_commands,
                "null_entries": self.null_entries, "bad_frames": dict(self.bad_frames),
                "send_errors": self.send_errors, "wall_s": self.wall_s}


class Emulator:
    """Valve, cylinder and sensors behind one CAN bus."""

    def __init__(self, bus: can.BusABC, codec: PlantCodec, plant: SensedPlant,
                 options: EmulatorOptions, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.codec = codec
        self.plant = plant
        self.opt = options
        self.clock = clock
        self.period_s = codec.cycle_s("Encoder")
        self.status_every = max(1, round(codec.cycle_s("ValveStatus") / self.period_s))
        self.truth_every = max(1, round(codec.cycle_s("PlantTruth") / self.period_s))
        self.stats = EmulatorStats()
        self._truth = [plant.true_parameters()[n] for n in TRUTH_NAMES]
        self._u = 0.0
        self._state = STATE_NULL
        self._since_command = 0
        self._k = 0  # sample index
        self._status_counter = 0
        self._truth_counter = 0
        self._got_command_for_k = False

    # -- I/O wrappers --------------------------------------------------------------
    def _send(self, frame_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False),
                          timeout=self.period_s)
        except can.CanError as exc:  # e.g. ENOBUFS: full tx queue
            self.stats.send_errors += 1
            log.debug("send of 0x%03X failed: %s", frame_id, exc)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            self.stats.bad_frames["error_or_remote"] += 1
            return
        if msg.arbitration_id != self.codec.command.frame_id or msg.is_extended_id:
            return  # not for the valve: other traffic is normal on a shared bus
        log.log(FRAME_LOG_LEVEL, "rx %s", msg)
        try:
            cmd = self.codec.decode_command(bytes(msg.data))
        except CommandError as exc:
            self.stats.bad_frames[exc.kind] += 1
            return
        self.stats.commands += 1
        if cmd.mode == MODE_STOP:  # the gateway is leaving: null now, whatever the sample
            self._u, self._state = 0.0, STATE_NULL
            self._since_command = 0
            self._got_command_for_k = True
            return
        if cmd.source_counter != self._k & 0x0F:
            self.stats.late_commands += 1
            if self.opt.mode == "lockstep":
                return
        self._u = cmd.command_v if cmd.mode == MODE_CONTROL else 0.0
        self._state = STATE_FOLLOWING if cmd.mode == MODE_CONTROL else STATE_NULL
        self._since_command = 0
        self._got_command_for_k = True

    # -- one period ------------------------------------------------------------------
    def _send_samples(self) -> None:
        # Status first, so that a gateway knows the plant's clock before the first sample.
        if self._k % self.status_every == 0:
            self._send(self.codec.valve_status.frame_id, self.codec.encode_valve_status(
                self._status_counter, self._state, self.opt.mode == "lockstep",
                float(self.plant.plant.x[4]) if self.plant.params.valve.spool_dynamics
                else self._u, self.stats.missed_periods, sum(self.stats.bad_frames.values())))
            self._status_counter += 1
        r = self.plant.read()
        k = self._k & 0x0F
        ps = self.plant.params.supply.supply_pressure_pa
        encoder = self.codec.encode_encoder(k, r.angle_rad, r.velocity_rad_s)
        pressures = self.codec.encode_pressures(k, r.pressure_a_pa, r.pressure_b_pa, ps)
        self._send(self.codec.encoder.frame_id, encoder)  # both built first: sent together
        self._send(self.codec.pressures.frame_id, pressures)
        if self._k % self.truth_every == 0:
            i = self._truth_counter % len(TRUTH_NAMES)
            self._send(self.codec.truth.frame_id,
                       self.codec.encode_truth(self._truth_counter, i, self._truth[i]))
            self._truth_counter += 1

    def _advance(self) -> None:
        if not self._got_command_for_k:
            self.stats.missed_periods += 1
            self._since_command += 1
            if self._since_command >= self.opt.null_after_periods and self._state != STATE_NULL:
                self._u = 0.0
                self._state = STATE_NULL
                self.stats.null_entries += 1
                log.info("no valid valve command for %d periods: spool to null",
                         self._since_command)
        self.plant.advance(self._u, self.period_s)
        self._k += 1
        self.stats.periods += 1
        self._got_command_for_k = False

    def _done(self, stop: threading.Event) -> bool:
        d = self.opt.duration_s
        return stop.is_set() or (d is not None and self._k * self.period_s >= d - 1e-12)

    def _drain_until(self, deadline: float, stop: threading.Event,
                     until_command: bool = False) -> None:
        while not stop.is_set():
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                return
            msg = self.bus.recv(timeout=remaining)
            if msg is not None:
                self._handle(msg)
                if until_command and self._got_command_for_k:
                    return

    def _wait_for_gateway(self, stop: threading.Event) -> None:
        """Lockstep: hold at t = 0 until a gateway is on the bus (its status or command)."""
        ids = {self.codec.command.frame_id, self.codec.gateway_status_id}
        while not stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id in ids:
                if msg.arbitration_id == self.codec.command.frame_id:
                    self._handle(msg)
                return

    def run(self, stop: threading.Event) -> EmulatorStats:
        """Run until ``stop`` is set or the duration is reached; return the statistics."""
        start = self.clock()
        if self.opt.mode == "lockstep":
            self._wait_for_gateway(stop)
            while not self._done(stop):
                self._send_samples()
                self._drain_until(self.clock() + self.opt.lockstep_timeout_s, stop,
                                  until_command=True)
                if stop.is_set():
                    break
                self._advance()
        else:
            next_t = start
            while not self._done(stop):
                self._send_samples()
                next_t += self.period_s
                self._drain_until(next_t, stop)
                if stop.is_set():
                    break
                self._advance()
                late = self.clock() - next_t
                if late > self.period_s:  # far behind: do not try to catch up in a burst
                    next_t = self.clock()
        self.stats.wall_s = self.clock() - start
        self.stats.final_state = {STATE_NULL: "null", STATE_FOLLOWING: "following"}.get(
            self._state, "fault")
        return self.stats


def start_in_thread(bus: can.BusABC, mode: str = "realtime", duration_s: float | None = None,
                    sensing: str = "dbc", seed: int = 0, params: str | None = None,
                    dbc: str | None = None) -> tuple[threading.Thread, threading.Event, Emulator]:
    """Run an emulator on ``bus`` in a daemon thread (for an in-process virtual bus).

    Returns the thread, the event that stops it, and the emulator (its ``stats``).
    """
    from .codec import load_dbc
    from .sensors import make_plant

    emulator = Emulator(bus, PlantCodec(load_dbc(dbc)), make_plant(sensing, seed, params),
                        EmulatorOptions(mode=mode, duration_s=duration_s))
    stop = threading.Event()
    thread = threading.Thread(target=emulator.run, args=(stop,), name="plant-emulator",
                              daemon=True)
    thread.start()
    return thread, stop, emulator
