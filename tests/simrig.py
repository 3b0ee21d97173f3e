"""The two nodes on python-can's in-process virtual bus, stepped in simulated time.

One period: the emulator switches its faults and sends its frames; the gateway receives
every frame (time-stamped on the simulated clock) and answers; it checks health later
in the period; the emulator takes the commands and advances the plant. Nothing sleeps
and no thread runs, so a 20 s run takes seconds and is the same every time.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import can

from gateway.codec import GatewayCodec, load_dbc
from gateway.config import load_config
from gateway.node import GatewayNode, GatewayOptions
from hydraulic_hil_dbc.values import mode_name
from plant_emulator.codec import PlantCodec, ProfileCodec
from plant_emulator.codec import load_dbc as load_plant_dbc
from plant_emulator.faults import Fault, Scenario
from plant_emulator.node import Emulator, EmulatorOptions
from plant_emulator.sensors import make_plant

_channels = itertools.count()
RX_DELAY_S = 50e-6  # when the gateway sees a frame, after the period starts
COMPUTE_S = 20e-6  # time stamps of the gateway's answers, after the frame's
HEALTH_AT_PERIODS = 0.52  # when the gateway checks health: after its pair wait (0.45 T)


class SimClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class Period:
    """What happened in one period, for assertions."""

    k: int
    mode: str
    commands: list = field(default_factory=list)  # (mode, volts, source counter)
    status: tuple[int, int] | None = None  # GatewayStatus (mode, fault flags), if sent


class SimRig:
    def __init__(self, faults: tuple[Fault, ...] = (), sensing: str = "dbc", seed: int = 0,
                 controller: str = "diarc", params: str | None = None,
                 options: GatewayOptions | None = None, config: str = "default",
                 traffic_log: can.Listener | None = None, dbc: str | None = None,
                 profile=None, bridge=None,
                 stalls: tuple[tuple[float, float], ...] = (), compiled: bool = True) -> None:
        """``profile`` (a DeviceProfile) is the gateway's; ``bridge`` translates between
        it and the emulator's frames: ``to_gateway(msg)`` and ``to_plant(msg)``, each a
        list of frames for one frame (no bridge: the emulator speaks the profile's
        frames, :class:`~plant_emulator.codec.ProfileCodec`). ``stalls``: spans of sample time ``(t0, t1)`` in
        which the gateway gets no CPU (a starved machine): it reads nothing, and at the
        end of the span reads what waited, late. ``compiled``: the gateway's codec
        reads and writes the loop's frames in compiled code (False: the Python path)."""
        self.stalls = stalls
        channel = f"simrig-{next(_channels)}"
        self.clock = SimClock()
        self.plant_bus = can.Bus(interface="virtual", channel=channel)
        self.gateway_bus = can.Bus(interface="virtual", channel=channel)
        # A profile without a bridge: the emulator speaks the profile's frames itself.
        plant_codec = ProfileCodec(profile) if profile is not None and bridge is None \
            else PlantCodec(load_plant_dbc(dbc))
        self.emulator = Emulator(self.plant_bus, plant_codec,
                                 make_plant(sensing, seed, params),
                                 EmulatorOptions(mode="realtime"), clock=self.clock,
                                 faults=Scenario(tuple(faults), seed), stamp_clock=self.clock)
        opts = options or GatewayOptions(controller=controller, duration_s=1e9)
        gw_codec = GatewayCodec(profile.db if profile else load_dbc(dbc), profile, compiled)
        self.node = GatewayNode(self.gateway_bus, gw_codec, load_config(config),
                                opts, traffic_log=traffic_log, clock=self.clock)
        self.bridge = bridge
        self.codec = GatewayCodec(load_dbc(dbc))
        self.period_s = self.emulator.period_s
        self.periods: list[Period] = []
        self._waiting: list[can.Message] = []  # in the gateway's socket, not yet read

    def step(self) -> Period:
        k = self.emulator._k
        t0 = k * self.period_s
        self.clock.t = t0
        self.emulator.send_samples()
        answers: list[can.Message] = []
        if any(a <= t0 < b for a, b in self.stalls):
            self._stamp_new(t0 + RX_DELAY_S)  # they wait in the socket, stamped on arrival
        else:
            self._stamp_new(t0 + RX_DELAY_S)
            for msg in self._waiting:
                read_at = max(msg.timestamp, t0 + RX_DELAY_S) + COMPUTE_S
                self.clock.t = read_at  # what the gateway sends comes later
                self.node.receive(msg, read_at)
                self._collect(answers)
            self._waiting = []
            self.clock.t = t0 + HEALTH_AT_PERIODS * self.period_s
            self.node.idle(self.clock.t)
            self._collect(answers)
        period = Period(k, mode_name(self.node.supervisor.mode))
        for msg in answers:
            if msg.arbitration_id == self.codec.command.frame_id:
                c = self.codec.command.decode(bytes(msg.data), decode_choices=False)
                period.commands.append((c["CommandMode"], c["Command"], c["SourceCounter"]))
            elif msg.arbitration_id == self.codec.status.frame_id:
                c = self.codec.status.decode(bytes(msg.data), decode_choices=False)
                period.status = (c["GatewayMode"], c["FaultFlags"])
            self.emulator.on_message(msg)
        self.emulator.advance()
        self.periods.append(period)
        return period

    def _stamp_new(self, t: float) -> None:
        """The emulator's frames of this period reach the gateway's socket at ``t``."""
        while (sent := self.gateway_bus.recv(timeout=0)) is not None:
            for msg in self.bridge.to_gateway(sent) if self.bridge else [sent]:
                msg.timestamp = t
                self._waiting.append(msg)

    def _collect(self, into: list) -> None:
        """The gateway's frames sent just now, time-stamped on the simulated clock."""
        while (msg := self.plant_bus.recv(timeout=0)) is not None:
            for m in self.bridge.to_plant(msg) if self.bridge else [msg]:
                m.timestamp = self.clock.t
                into.append(m)

    def run(self, duration_s: float) -> "SimRig":
        for _ in range(int(round(duration_s / self.period_s))):
            self.step()
            if self.node.error is not None:
                break
        return self

    def report(self) -> dict:
        return self.node.report(0.0)

    def modes(self, t0_s: float, t1_s: float) -> list[str]:
        return [p.mode for p in self.periods if t0_s <= p.k * self.period_s < t1_s]

    def first(self, mode: str, after_s: float) -> float | None:
        """Sample time of the first period at or after ``after_s`` in ``mode``."""
        for p in self.periods:
            if p.k * self.period_s >= after_s - 1e-12 and p.mode == mode:
                return p.k * self.period_s
        return None

    def close(self) -> None:
        self.plant_bus.shutdown()
        self.gateway_bus.shutdown()
