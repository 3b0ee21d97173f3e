"""The HIL loop over python-can's in-process virtual bus, and the nodes' reactions,
driven frame by frame in simulated time."""

import os
import threading

import can
import cantools
import numpy as np
import pytest

from hydraulic_hil_dbc.values import GatewayMode, ValveState
from gateway.codec import DEFAULT_DBC, GatewayCodec, load_dbc
from gateway.config import load_config
from gateway.node import BackgroundLogger, GatewayNode, GatewayOptions
from gateway.simulate import simulate
from plant_emulator.codec import PlantCodec
from plant_emulator.codec import load_dbc as load_plant_dbc
from plant_emulator.node import Emulator, EmulatorOptions, start_in_thread
from plant_emulator.sensors import make_plant


def run_lockstep(duration_s, channel, traffic_log=None, sensing="dbc", controller="diarc"):
    cfg = load_config()
    plant_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    thread, plant_stop, emulator = start_in_thread(plant_bus, mode="lockstep",
                                                   duration_s=duration_s + 1.0, sensing=sensing)
    node = GatewayNode(bus, GatewayCodec(load_dbc()), cfg,
                       GatewayOptions(controller=controller, duration_s=duration_s), traffic_log)
    try:
        report = node.run(threading.Event())
    finally:
        plant_stop.set()
        thread.join(timeout=10)
        bus.shutdown()
        plant_bus.shutdown()
    return node, report, emulator


def test_lockstep_can_loop_adds_nothing_but_dbc_quantisation():
    duration = 5.0
    node, report, emulator = run_lockstep(duration, "loop-eq")
    sim = simulate(load_config(), "diarc", make_plant("dbc", 0), duration, "dbc")
    can_run = node.result(0.0)
    assert len(can_run.trace.t_s) == len(sim.trace.t_s) == 5000
    # The CAN trace is the encoder's reading (1e-6 rad/bit) of the same true angle.
    assert np.max(np.abs(can_run.trace.angle_rad - sim.trace.angle_rad)) <= 1e-6
    np.testing.assert_array_equal(can_run.trace.command_v, sim.trace.command_v)
    loop = report["loop"]
    assert report["plant_clock"] == "lockstep"
    assert loop["cycles"] == 5000 and loop["safe_state_entries"] == 0
    assert loop["crc_errors"] == loop["counter_errors"] == loop["stale_events"] == 0
    assert report["parameters"]["true"][0] == pytest.approx(1.3867, abs=1e-4)
    assert emulator.stats.missed_periods == 0 and emulator.stats.late_commands == 0


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv"])
def test_traffic_log_reads_back_and_every_frame_decodes(tmp_path, suffix):
    path = tmp_path / f"traffic{suffix}"
    log = BackgroundLogger(can.Logger(str(path)))
    node, report, _ = run_lockstep(0.5, f"loop-log{suffix}", traffic_log=log)
    log.stop()
    db = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
    frames = list(can.LogReader(str(path)))
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x101) == ids.count(0x102) == ids.count(0x080) - 1 == 500
    for m in frames:
        db.decode_message(m.arbitration_id, bytes(m.data))


# -- reactions, frame by frame in simulated time -----------------------------------------

class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


@pytest.fixture
def rig():
    """A gateway node on a virtual bus, a sniffer on the same bus, a plant-side codec."""
    bus = can.Bus(interface="virtual", channel="rig", receive_own_messages=False)
    sniffer = can.Bus(interface="virtual", channel="rig")
    clock = Clock()
    node = GatewayNode(bus, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(timeout_cycles=5, recover_cycles=20), clock=clock)
    yield node, sniffer, PlantCodec(load_plant_dbc()), clock
    bus.shutdown()
    sniffer.shutdown()


def feed_sample(node, plant_codec, clock, k, angle=0.17, corrupt=False):
    p1, p2 = 2283437.0, 2522184.0
    enc = bytearray(plant_codec.encode_encoder(k, angle, 0.0))
    if corrupt:
        enc[4] ^= 0x01
    for fid, data in ((0x101, bytes(enc)),
                      (0x102, plant_codec.encode_pressures(k, p1, p2, 7e6))):
        node.on_message(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                                    timestamp=clock.t))
    node.check_health(clock.t)


def commands(sniffer):
    out = []
    while (m := sniffer.recv(timeout=0)) is not None:
        if m.arbitration_id == 0x080:
            out.append(GatewayCodec(load_dbc()).command.decode(bytes(m.data), decode_choices=False))
    return out


def test_stale_sensors_send_null_and_recover_with_hysteresis(rig):
    node, sniffer, pc, clock = rig
    for k in range(30):
        feed_sample(node, pc, clock, k & 15)
        clock.t += 1e-3
    assert node.supervisor.mode == GatewayMode.RUN
    assert all(c["CommandMode"] == 1 for c in commands(sniffer))
    clock.t += 5.5e-3  # sensors silent for more than 5 cycle times
    node.check_health(clock.t)
    assert node.supervisor.mode == GatewayMode.SAFE
    sent = commands(sniffer)
    assert sent and sent[-1]["CommandMode"] == 0 and sent[-1]["Command"] == 0.0
    for k in range(30, 49):  # 19 healthy samples: still safe (counter jump books once)
        feed_sample(node, pc, clock, k & 15)
        clock.t += 1e-3
    assert node.supervisor.mode == GatewayMode.SAFE
    assert {c["CommandMode"] for c in commands(sniffer)} == {0}
    for k in range(49, 52):
        feed_sample(node, pc, clock, k & 15)
        clock.t += 1e-3
    assert node.supervisor.mode == GatewayMode.RUN
    report = node.report(0.0)
    assert report["loop"]["stale_events"] == 2  # encoder and pressures went stale once
    assert report["loop"]["safe_state_entries"] == 1


def test_crc_error_is_counted_and_never_controls(rig):
    node, sniffer, pc, clock = rig
    for k in range(25):
        feed_sample(node, pc, clock, k & 15)
        clock.t += 1e-3
    commands(sniffer)
    feed_sample(node, pc, clock, 25 & 15, corrupt=True)
    assert node.report(0.0)["loop"]["crc_errors"] == 1
    assert commands(sniffer) == []  # no command from a sample that failed its check
    clock.t += 1e-3
    feed_sample(node, pc, clock, 26 & 15)
    loop = node.report(0.0)["loop"]
    assert loop["incomplete_samples"] == 1 and loop["samples_lost"] == 1
    assert loop["counter_jumps"] == 0  # the gap is the discarded frame, not a loss
    assert node.supervisor.mode == GatewayMode.RUN and len(commands(sniffer)) == 1


def test_emulator_returns_spool_to_null_without_commands():
    bus = can.Bus(interface="virtual", channel="emu-null")
    emulator = Emulator(bus, PlantCodec(load_plant_dbc()), make_plant("dbc", 0),
                        EmulatorOptions(mode="lockstep", null_after_periods=10))
    emulator._u, emulator._state = 1.5, ValveState.FOLLOWING
    for _ in range(9):
        emulator.send_samples()
        emulator.advance()
    assert emulator._state == ValveState.FOLLOWING and emulator._u == 1.5
    emulator.send_samples()
    emulator.advance()
    assert emulator._state == ValveState.NULL and emulator._u == 0.0
    assert emulator.stats.missed_periods == 10 and emulator.stats.null_entries == 1
    bus.shutdown()


def test_lockstep_emulator_waits_for_a_late_gateway():
    """The plant sends nothing until a gateway is on the bus, so the loop is the same
    whichever process starts first."""
    channel = "late-gateway"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    gateway_bus = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(plant_bus, PlantCodec(load_plant_dbc()), make_plant("dbc", 0),
                        EmulatorOptions(mode="lockstep", lockstep_timeout_s=0.05, duration_s=1))
    stop = threading.Event()
    thread = threading.Thread(target=emulator.run, args=(stop,), daemon=True)
    thread.start()
    assert gateway_bus.recv(timeout=0.3) is None  # no gateway yet: silence
    status = GatewayCodec(load_dbc()).encode_status(0, 0, 0, 0, 0, 0.0)
    gateway_bus.send(can.Message(arbitration_id=0x202, data=status, is_extended_id=False))
    first = [gateway_bus.recv(timeout=5) for _ in range(3)]
    stop.set()
    thread.join(timeout=5)
    encoder = [m for m in first if m.arbitration_id == 0x101]
    assert encoder and encoder[0].data[1] & 0x0F == 0  # it starts at sample 0
    plant_bus.shutdown()
    gateway_bus.shutdown()


class LockstepStepper:
    """The gateway's bus, with a lockstep plant that runs inside the gateway's reads,
    in simulated time: a read finds the plant's frames if any wait, else lets the plant
    take the commands and, once it has one for its sample, advance and send the next;
    else the read's timeout passes. The plant sends its first sample once the gateway
    is on the bus (its status), as the emulator's lockstep mode does. ``stall_at`` (sample index) is where the whole
    machine stops for ``stall_s``, as a virtual machine under emulation does now and
    then: the clock jumps as the plant sends that sample. ``slow_at`` is a sample the
    plant takes ``slow_s`` to step on from the command (the gateway's reads time out
    meanwhile, one at a time)."""

    def __init__(self, clock, channel, stall_at=None, stall_s=0.0, slow_at=None, slow_s=0.0):
        self.clock, self.stall_at, self.stall_s = clock, stall_at, stall_s
        self.slow_at, self.slow_s, self._slow_until = slow_at, slow_s, None
        self.gateway_bus = can.Bus(interface="virtual", channel=channel)
        self.plant_bus = can.Bus(interface="virtual", channel=channel)
        self.emulator = Emulator(self.plant_bus, PlantCodec(load_plant_dbc()),
                                 make_plant("dbc", 0), EmulatorOptions(mode="lockstep"),
                                 clock=clock, stamp_clock=clock)
        self.started = False

    def recv(self, timeout=None):
        msg = self.gateway_bus.recv(timeout=0)
        if msg is None:
            while (cmd := self.plant_bus.recv(timeout=0)) is not None:
                self.emulator.on_message(cmd)
                if not self.started and cmd.arbitration_id == 0x202:  # GatewayStatus
                    self.started = True
                    self.emulator.send_samples()
            slow = self.emulator._got_command_for_k and self.emulator._k == self.slow_at
            if slow and self._slow_until is None:
                self._slow_until = self.clock.t + self.slow_s
            if self.emulator._got_command_for_k and not (slow and self.clock.t < self._slow_until):
                self.emulator.advance()
                if self.emulator._k == self.stall_at:
                    self.clock.t += self.stall_s
                self.emulator.send_samples()
                msg = self.gateway_bus.recv(timeout=0)
            else:
                self.clock.t += timeout
        if msg is not None:
            msg.timestamp = self.clock.t
        return msg

    def __getattr__(self, name):
        return getattr(self.gateway_bus, name)

    def close(self):
        self.gateway_bus.shutdown()
        self.plant_bus.shutdown()


@pytest.mark.parametrize("stall_s", [0.0, 0.8, 3.0])
def test_lockstep_stall_of_the_machine_is_not_the_plants_silence(stall_s):
    """Under emulation a virtual machine stops now and then, both processes with it:
    however long (here longer than the 0.5 s lockstep timeout), the gateway's wake-up
    that late is its own stall, not a silent plant. The run is the same as without."""
    clock = Clock()
    rig = LockstepStepper(clock, f"stall-{stall_s}", stall_at=300, stall_s=stall_s)
    node = GatewayNode(rig, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(duration_s=0.6), clock=clock)
    report = node.run(threading.Event())
    rig.close()
    loop = report["loop"]
    assert loop["cycles"] == 600 and report["plant_clock"] == "lockstep"
    assert loop["safe_state_entries"] == loop["stale_events"] == loop["sample_timeouts"] == 0
    assert loop["lockstep_stalls"] == (stall_s > 0)
    assert loop["lockstep_stall_max_s"] == pytest.approx(stall_s, abs=2e-3)  # less a read's wait
    sim = simulate(load_config(), "diarc", make_plant("dbc", 0), 0.6, "dbc")
    assert np.max(np.abs(node.result(0.0).trace.angle_rad - sim.trace.angle_rad)) <= 1e-6


def test_lockstep_silence_counts_from_the_command():
    """A lockstep plant steps on the gateway's command: its silence counts from the
    command, not from its last frames. A gateway cycle of 80 ms (too short to be a
    stall) and then 450 ms of the plant's are 530 ms since the frames, beyond the
    0.5 s lockstep timeout, but 450 ms since the command: no stale frame, no safe
    state (a first cycle that loaded the compiled code did this under TCG in CI)."""
    clock = Clock()
    rig = LockstepStepper(clock, "slow-cycle", slow_at=100, slow_s=0.45)
    node = GatewayNode(rig, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(duration_s=0.3), clock=clock)
    cycle = node._cycle

    def slow_cycle(sample):
        if sample.k == 100:
            clock.t += 0.08
        cycle(sample)

    node._cycle = slow_cycle
    loop = node.run(threading.Event())["loop"]
    rig.close()
    assert loop["cycles"] == 300 and loop["lockstep_stalls"] == 0
    assert loop["safe_state_entries"] == loop["stale_events"] == loop["sample_timeouts"] == 0
    assert loop["period_us"]["max"] >= 0.5e6  # (the 80 ms and the 450 ms did pass)


def test_lockstep_plant_that_goes_silent_is_still_stale():
    """A plant that stops answering (no stall of the gateway's: its reads time out one
    period at a time) is stale after the lockstep timeout: a safe state, then the loop
    gives up."""
    clock = Clock()
    rig = LockstepStepper(clock, "silent-plant")
    node = GatewayNode(rig, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(duration_s=1.0), clock=clock)
    rig.emulator.on_message = lambda msg: None  # it hangs: sample 0, then nothing
    noted, note = {}, node._note
    node._note = lambda kind: (noted.setdefault(kind, clock.t), note(kind))
    loop = node.run(threading.Event())["loop"]
    rig.close()
    assert node.error.startswith("no sensor sample for")
    assert loop["cycles"] == 1 and loop["lockstep_stalls"] == 0
    assert loop["safe_state_entries"] == 1 and loop["sample_timeouts"] == 1
    assert noted["stale"] - 1000.0 == pytest.approx(0.5, abs=5e-3)  # wall time
    assert loop["first_events_s"]["stale"] == 0.0  # the plant's time: it stopped at 0


def test_lockstep_emulator_waits_through_its_own_stall():
    """The lockstep plant's wait for a command, woken much later than it asked (its
    machine stopped): started over, so the command that comes next is not missed."""
    clock = Clock()
    bus = can.Bus(interface="virtual", channel="plant-stall")
    gateway_bus = can.Bus(interface="virtual", channel="plant-stall")
    emulator = Emulator(bus, PlantCodec(load_plant_dbc()), make_plant("dbc", 0),
                        EmulatorOptions(mode="lockstep", lockstep_timeout_s=1.0),
                        clock=clock, stamp_clock=clock)
    emulator.send_samples()
    command = GatewayCodec(load_dbc())
    reads = []
    read = bus.recv

    def recv(timeout=None):
        reads.append(timeout)
        if len(reads) == 1:  # asked for 1 s, woke 2.5 s later: a stall
            clock.t += 2.5
            return None
        clock.t += 0.3  # the gateway's command, 0.3 s after the wake-up
        gateway_bus.send(can.Message(arbitration_id=0x080, is_extended_id=False,
                                     data=command.encode_command(0, 1, 0.5, 0)))
        return read(timeout=0)

    emulator.bus.recv = recv
    emulator._await_command(threading.Event())
    assert emulator._got_command_for_k and emulator._u == 0.5
    assert reads[0] == pytest.approx(1.0) and emulator.stats.lockstep_stalls == 1
    bus.shutdown()
    gateway_bus.shutdown()


def test_repeated_sample_is_not_acted_on(rig):
    node, sniffer, pc, clock = rig
    for k in range(25):
        feed_sample(node, pc, clock, k & 15)
        clock.t += 1e-3
    commands(sniffer)
    feed_sample(node, pc, clock, 24 & 15)  # the same sample again
    assert node.report(0.0)["loop"]["counter_repeats"] == 2 and node._k == 24
    assert commands(sniffer) == []


def test_foreign_and_broken_frames_are_counted_not_fatal(rig):
    node, sniffer, pc, clock = rig
    feed_sample(node, pc, clock, 0)
    bad = [
        can.Message(arbitration_id=0x555, data=b"\x01\x02", is_extended_id=False),  # unknown
        can.Message(arbitration_id=0x101, data=b"\x00" * 5, is_extended_id=False),  # DLC 5
        can.Message(arbitration_id=0x18FF0001, data=b"\x00" * 8, is_extended_id=True),
        can.Message(is_error_frame=True, arbitration_id=0x0, data=b""),
    ]
    for m in bad:
        m.timestamp = clock.t
        node.on_message(m)
    loop = node.report(0.0)["loop"]
    assert (loop["unknown_frames"], loop["wrong_dlc"], loop["error_frames"]) == (2, 1, 1)
    clock.t += 1e-3
    feed_sample(node, pc, clock, 1)
    assert node.stats.cycles == 2  # the loop went on


class FullQueueBus(can.BusABC):
    """A bus whose transmit queue is full for the first ``n`` sends (ENOBUFS)."""

    def __init__(self, n):
        super().__init__(channel="full", bitrate=None)
        self.fail = n
        self.sent = []

    def send(self, msg, timeout=None):
        if self.fail > 0:
            self.fail -= 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space "
                                        "available", error_code=105)
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_full_tx_queue_is_retried_with_a_bound_and_counted():
    clock = Clock()
    pc = PlantCodec(load_plant_dbc())
    bus = FullQueueBus(2)
    node = GatewayNode(bus, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(send_retries=2), clock=clock)
    feed_sample(node, pc, clock, 0)
    assert node.counts["tx_errors"] == 2 and 0x080 in [m.arbitration_id for m in bus.sent]
    bus.fail = 10  # full for longer than the retries: the command is dropped, counted
    clock.t += 1e-3
    feed_sample(node, pc, clock, 1)
    assert node.counts["tx_errors"] == 5 and node.stats.cycles == 1
    bus.shutdown()


def test_the_2khz_contract_runs_the_loop_at_half_the_period():
    """dbc/hydraulic_hil_2khz.dbc: the same frames at 0.5 ms. Both nodes take the period
    from it (the gateway's controller and estimator too, whatever the config says)."""
    from simrig import SimRig

    from gateway.codec import DEFAULT_DBC
    rig = SimRig(dbc=str(DEFAULT_DBC.with_name("hydraulic_hil_2khz.dbc"))).run(6.0)
    rig.close()
    report = rig.report()
    assert rig.period_s == rig.node.period_s == rig.node.cfg.loop.period_s == 5e-4
    assert rig.node.controller.estimator.period_s == 5e-4
    assert report["loop"]["cycles"] == 12000 and report["loop"]["safe_state_entries"] == 0
    # As good as at 1 kHz (1.30e-5 rad over 20 s there).
    assert report["tracking"]["max_abs_error_rad"] < 2.6e-5


def test_emulator_measures_the_round_trip_of_each_sample():
    """Sensor frame sent -> the command naming its sample received, as the valve sees
    it: in simulated time exactly the rig's receive delay plus the gateway's compute."""
    from simrig import COMPUTE_S, RX_DELAY_S, SimRig

    rig = SimRig().run(1.0)
    rig.close()
    rt = rig.emulator.stats.round_trip()
    assert rt["answered"] == 1000 and rt["late"] == 0 and rt["unanswered"] == 0
    assert rt["p50"] == pytest.approx((RX_DELAY_S + COMPUTE_S) * 1e6, abs=1e-3)
    assert rt["max"] == pytest.approx(rt["p50"], abs=1e-3)


def test_emulator_books_late_and_unanswered_samples():
    t = [0.0]
    bus = can.Bus(interface="virtual", channel="emu-rt")
    emulator = Emulator(bus, PlantCodec(load_plant_dbc()), make_plant("dbc", 0),
                        EmulatorOptions(mode="realtime"), clock=lambda: t[0],
                        stamp_clock=lambda: t[0])
    codec = GatewayCodec(load_dbc())

    def answer(source_counter, at_s):
        data = codec.encode_command(0, 1, 0.5, source_counter)
        emulator.on_message(can.Message(arbitration_id=codec.command.frame_id, data=data,
                                        is_extended_id=False, timestamp=at_s))

    for k in range(40):
        t[0] = k * 1e-3
        emulator.send_samples()
        if k == 0:
            answer(0, t[0] + 2e-4)  # in time
        elif k == 2:
            answer(1, t[0] + 3e-4)  # sample 1's answer, a period and more after it
            answer(1, t[0] + 4e-4)  # a second answer to the same sample is not booked
        emulator.advance()
    rt = emulator.stats.round_trip()
    assert rt["answered"] == 2 and rt["late"] == 1
    assert rt["max"] == pytest.approx(1300.0)
    # Samples 2..23 went unanswered; counted when their counter came round again.
    assert rt["unanswered"] == 22
    bus.shutdown()


def test_busy_polling_is_refused_on_the_in_process_virtual_bus():
    from gateway.config import ConfigError

    bus = can.Bus(interface="virtual", channel="busy")
    for options in (GatewayOptions(busy_poll=True), GatewayOptions(wake_early_s=2e-4)):
        with pytest.raises(ConfigError, match="another process"):
            GatewayNode(bus, GatewayCodec(load_dbc()), load_config(), options)
    bus.shutdown()


def test_waking_early_sleeps_until_the_next_sample_is_nearly_due_then_polls():
    """``wake_early_s``: before the first sample, and beyond the window after a sample
    was due, the node sleeps the whole timeout; otherwise until ``wake_early_s`` before
    the next Encoder frame is due (the last sample's time + T), and not at all while
    half a sample waits. A value of half the period or more is refused."""
    from gateway.config import ConfigError

    class Quiet(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="quiet")

        def send(self, msg, timeout=None) -> None:
            pass

        def _recv_internal(self, timeout):
            return None, False

    now = [10.0]
    codec = GatewayCodec(load_dbc())
    node = GatewayNode(Quiet(), codec, load_config(), GatewayOptions(wake_early_s=2e-4),
                       clock=lambda: now[0])
    assert node._poll_from(1e-3) == 1e-3  # no sample yet
    plant = PlantCodec(load_plant_dbc())
    # At the reference's start (no ramp onto it): the kernel takes the loop at once.
    frames = [(codec.encoder.frame_id, plant.encode_encoder(0, 0.17, None)),
              (codec.pressures.frame_id, plant.encode_pressures(0, 3e6, 2e6, 7e6))]
    for fid, data in frames:
        node.on_message(can.Message(timestamp=now[0], arbitration_id=fid, data=data,
                                    is_extended_id=False))
    assert node._k == 0 and not node.samples.waiting
    now[0] += 3e-4  # 0.7 ms before the next is due: sleep 0.5 ms of a 1 ms timeout
    assert node._poll_from(1e-3) == pytest.approx(5e-4)
    assert node._poll_from(2e-4) == 2e-4
    now[0] += 6e-4  # 0.1 ms before: poll now
    assert node._poll_from(1e-3) == 0.0
    now[0] += 5e-4  # 0.4 ms late, past the 0.2 ms window: sleep for it
    assert node._poll_from(1e-3) == 1e-3
    enc = next(d for fid, d in frames if fid == codec.encoder.frame_id)
    node.on_message(can.Message(timestamp=now[0], arbitration_id=codec.encoder.frame_id,
                                data=enc, is_extended_id=False))
    assert node._poll_from(1e-3) == 0.0  # its pressures: due now
    node.bus.shutdown()
    for bad in (-1e-6, 5e-4):
        bus = Quiet()
        with pytest.raises(ConfigError, match="wake-early"):
            GatewayNode(bus, codec, load_config(), GatewayOptions(wake_early_s=bad))
        bus.shutdown()


def test_frames_from_before_the_loop_are_logged_not_answered():
    """A backlog queued while the process started is stale: counted and logged, never
    answered; the collector is back on after the run."""
    import gc

    channel = "backlog"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(plant_bus, PlantCodec(load_plant_dbc()), make_plant("dbc", 0),
                        EmulatorOptions(mode="realtime"))
    for _ in range(5):
        emulator.send_samples()
        emulator.advance()
    kept = []

    class Keep(can.Listener):
        def on_message_received(self, msg):
            kept.append(msg)

    node = GatewayNode(bus, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(duration_s=0.05, timeout_cycles=1e6), Keep())
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    report = node.run(stop)
    # 5 x (Encoder, Pressures), and sample 0's ValveStatus and PlantTruth
    assert report["loop"]["frames_before_start"] == 12
    assert report["loop"]["cycles"] == 0
    assert len([m for m in kept if m.is_rx]) == 12
    codec = GatewayCodec(load_dbc())
    sent = iter(lambda: plant_bus.recv(timeout=0), None)
    modes = [codec.command.decode(bytes(m.data))["CommandMode"] for m in sent
             if m.arbitration_id == codec.command.frame_id]
    assert modes == ["Stop"]  # the stop at the end: nothing answered the backlog
    assert gc.isenabled()
    bus.shutdown()
    plant_bus.shutdown()


def test_a_run_is_a_library_call_with_its_files_and_verdict(tmp_path):
    """``gateway demo``'s wiring without the command line (gateway.session): a lockstep
    run on the in-process virtual bus returns the report and the node; the traffic log
    is closed and parses to the last command, the report and the plot are written."""
    import json

    from gateway.codec import open_codec
    from gateway.recording import read_runs
    from gateway.session import RunSettings, run_demo

    said, warned = [], []
    settings = RunSettings(GatewayOptions(duration_s=0.5), log=str(tmp_path / "t.blf"),
                           report=str(tmp_path / "r.json"), plot=str(tmp_path / "p.png"))
    cpus = os.sched_getaffinity(0)
    earlier = set(threading.enumerate()) - {threading.current_thread()}
    threads_on: dict[str, set[int]] = {}

    def progress(_node):  # called once the plant runs: where each thread of the run is
        threads_on.update({t.name: os.sched_getaffinity(t.native_id)
                           for t in set(threading.enumerate()) - earlier})
        return None

    report, node = run_demo(open_codec(), settings, threading.Event(), mode="lockstep",
                            channel="no-such-can0", say=said.append, warn=warned.append,
                            progress=progress)
    assert report["error"] is None and report["verdict"]["cause"] == "healthy", report["verdict"]
    assert report["loop"]["cycles"] == node.samples.k + 1 == 500
    assert said == ["no-such-can0 is not up: running both on python-can's in-process "
                    f"virtual bus, on CPU {max(cpus)}"] and warned == []
    # One interpreter: every thread of the run on that one CPU (the gateway's, the
    # plant's, the traffic log's writer), the caller's CPUs given back after it.
    me = threading.current_thread().name
    assert threads_on[me] == threads_on["plant-emulator"] == {max(cpus)}
    assert len(threads_on) >= 3 and set(map(frozenset, threads_on.values())) == {
        frozenset({max(cpus)})}, threads_on
    assert report["realtime"]["cpus"] == [max(cpus)] and os.sched_getaffinity(0) == cpus
    assert json.loads((tmp_path / "r.json").read_text())["loop"]["cycles"] == 500
    assert (tmp_path / "p.png").stat().st_size > 0
    (run,) = read_runs(tmp_path / "t.blf", open_codec(), load_config("default"))
    assert len(run) == 500 and run.counts["unanswered_samples"] == 0


def test_an_emulator_waking_early_sleeps_to_just_before_the_deadline_then_polls():
    """``EmulatorOptions.wake_early_s``: in a period it sleeps until that long before the
    deadline, then polls the bus (timeout 0) until the deadline; without it, it sleeps
    to the deadline. A value of half the period or more is refused."""
    from plant_emulator.params import ConfigError

    now = [0.0]
    waits: list[float] = []

    class Clocked(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="clocked")

        def send(self, msg, timeout=None) -> None:
            pass

        def recv(self, timeout=None):  # (python-can's own loop times on the wall clock)
            waits.append(timeout)
            now[0] += timeout if timeout else 50e-6  # a poll takes 50 us here
            return None

        def _recv_internal(self, timeout):
            return None, False

    codec = PlantCodec(load_plant_dbc())
    for early, want in ((2e-4, [pytest.approx(8e-4)] + [0.0] * 4), (0.0, [pytest.approx(1e-3)])):
        now[0], waits[:] = 0.0, []
        emulator = Emulator(Clocked(), codec, make_plant("dbc", 0),
                            EmulatorOptions(wake_early_s=early), clock=lambda: now[0])
        emulator._drain_until(1e-3, threading.Event())
        assert waits == want and now[0] >= 1e-3
        emulator.bus.shutdown()
    bus = Clocked()
    with pytest.raises(ConfigError, match="wake-early"):
        Emulator(bus, codec, make_plant("dbc", 0), EmulatorOptions(wake_early_s=5e-4))
    bus.shutdown()
