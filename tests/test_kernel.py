"""The compiled sample kernel (gateway.kernel) against the Python cycle it stands in for:
the same frames on the bus, byte for byte, over closed-loop runs with faults that take
the loop out of its steady state and back, on the project's profile and a machine's."""

from __future__ import annotations

import math
from dataclasses import replace

import can
import numpy as np
import pytest
from simrig import SimRig

from gateway.codec import GatewayCodec, load_dbc
from gateway.config import load_config
from gateway.cycle import ControlCycle
from gateway.kernel import O_U, REFUSED, SampleKernel, address_table, unavailable
from gateway.node import GatewayOptions
from gateway.profile import DBC_DIR, load_profile
from gateway.trajectory import ReferenceKind
from plant_emulator.faults import Fault

CODEC = GatewayCodec(load_dbc())
FAULTS = (Fault("bad_crc", "Encoder", 0.5, 0.7, rate=0.2),
          Fault("corrupt", "Pressures", 0.8, 0.9, rate=0.2),
          Fault("drop", "sensors", 1.0, 1.2, rate=0.3),
          Fault("out_of_range", "angle", 1.4, 1.45),
          Fault("stuck", "pressure_a", 1.8, 2.3),
          Fault("supply_drop", "", 2.5, 2.7, value=0.5),
          Fault("payload", "", 2.0, value=150.0))


def _frames(compiled: bool, seconds: float, **rig) -> tuple[list, SimRig]:
    """Every frame the gateway sent over a closed-loop run; a status frame's compute
    time (the wall clock's) set to 0."""
    sent: list[tuple[int, object]] = []
    status_id = CODEC.status.frame_id

    class Keep(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            if msg.is_rx:
                return
            data = bytes(msg.data)
            if msg.arbitration_id == status_id:
                data = replace(CODEC.decode_own(status_id, data), compute_time_max_s=0.0)
            sent.append((msg.arbitration_id, data))

    options = rig.pop("options", GatewayOptions(duration_s=1e9))
    r = SimRig(traffic_log=Keep(), options=replace(options, compiled_cycle=compiled), **rig)
    r.run(seconds)
    r.close()
    return sent, r


def _same_run(seconds: float, **rig) -> SimRig:
    """The kernel's run against the Python cycle's: the same frames, the same report;
    the kernel's rig."""
    ours, rig_k = _frames(True, seconds, **dict(rig))
    theirs, rig_p = _frames(False, seconds, **dict(rig))
    assert rig_p.node.kernel is None
    assert len(ours) == len(theirs) > 0
    for j, (a, b) in enumerate(zip(ours, theirs)):
        assert a == b, f"frame {j} of {len(ours)} differs: {a} against {b}"
    rep_k, rep_p = rig_k.report(), rig_p.report()
    for key in ("compute_us",):
        rep_k["loop"].pop(key), rep_p["loop"].pop(key)
    rep_k.pop("wall_s", None), rep_p.pop("wall_s", None)
    assert rep_k["loop"] == rep_p["loop"] and rep_k["tracking"] == rep_p["tracking"]
    assert rep_k["parameters"] == rep_p["parameters"]
    return rig_k


def test_a_clean_run_is_all_kernel_and_the_same_bytes():
    rig = _same_run(3.0)
    k = rig.node.kernel
    assert k.takes == 1 and k.cycles >= 3000 - 5  # from the second sample in control
    assert k.pairs >= k.cycles - 2  # from the frames' bytes, but the first after a take


#: What the pair path (a sample from its two frames' bytes) leaves to the Python path
#: and how: a late Pressures frame (a stale pair), a lost one (the Encoder frame waits,
#: then the assembler holds the last pressures in: decoded late), lost Encoder frames,
#: repeats, swapped samples, a CRC error on the second frame of a pair (the first
#: replayed), a frozen and a skipping counter, a foreign frame between the two halves.
PAIR_FAULTS = (Fault("delay", "Pressures", 0.4, 0.45, rate=0.3, value=1),
               Fault("drop", "Pressures", 0.6, 0.8, rate=0.2),
               Fault("drop", "Encoder", 0.9, 1.0, rate=0.2),
               Fault("duplicate", "sensors", 1.1, 1.2, rate=0.3),
               Fault("reorder", "Encoder", 1.3, 1.35, rate=0.5),
               Fault("bad_crc", "Pressures", 1.5, 1.6, rate=0.3),
               Fault("freeze_counter", "Pressures", 1.7, 1.72),
               Fault("skip_counter", "Encoder", 1.9, 1.93),
               Fault("unknown_frame", "", 2.1, 2.2, frame_id=0x123))


def test_frame_faults_around_the_pair_path_give_the_same_bytes():
    rig = _same_run(2.6, faults=PAIR_FAULTS)
    k, counts = rig.node.kernel, rig.node.counts
    assert k.pairs > 1200 and k.takes >= 5 and k.cycles - k.pairs > 20
    for key in ("held_pressures", "late_samples", "crc_errors", "samples_lost",
                "incomplete_samples"):
        assert counts[key] > 0, key
    tracks = rig.node.monitor.tracks.values()
    assert sum(t.repeats for t in tracks) > 0 and sum(t.out_of_order for t in tracks) > 0


def test_faults_in_and_out_of_the_steady_state_give_the_same_bytes():
    """CRC errors, corrupted and lost frames, an out-of-range angle (a safe state and
    back along the resume ramp), a stuck pressure, a supply drop and a payload change."""
    rig = _same_run(3.5, faults=FAULTS)
    k, loop = rig.node.kernel, rig.report()["loop"]
    assert loop["safe_state_entries"] >= 1 and loop["crc_errors"] > 0
    assert loop["supply_low_events"] >= 1 and loop["samples_lost"] > 0
    assert k.takes >= 10 and 1000 < k.cycles < 3000


def test_pressure_offsets_taken_out_give_the_same_bytes():
    """A pressure reading that steps (an offset on A, then one on B): the kernel leaves
    each step's sample to the Python path and takes the offsets out as it does."""
    faults = (Fault("offset", "pressure_a", 1.0, 1.6, value=4e5),
              Fault("offset", "pressure_b", 2.0, 2.4, value=-3e5))
    rig = _same_run(2.8, faults=faults)
    steps = rig.report()["loop"]["sensor_steps"]
    assert steps == {"pressure_a": 2, "pressure_b": 2}
    assert rig.node.kernel.takes >= 5 and rig.node.kernel.cycles > 2700


@pytest.mark.parametrize("setup", ["realistic", "first_order", "ideal_sensing", "2khz"])
def test_valve_models_sensing_and_rates_give_the_same_bytes(setup, tmp_path):
    """A compensated second-order spool (realistic), a first-order one, an encoder that
    reports velocity (the observer passes it through), a 2 kHz loop."""
    rig: dict = {}
    if setup == "realistic":
        rig = {"config": "realistic", "params": "realistic"}
    elif setup == "first_order":
        text = (load_config.__globals__["PRESET_DIR"] / "realistic.toml").read_text()
        text = text.replace("order = 2 ", "order = 1 ").replace("damping = 0.7", "damping = 0.0")
        path = tmp_path / "first_order.toml"
        path.write_text(text)
        assert load_config(path).valve.order == 1
        rig = {"config": str(path), "params": "realistic"}
    elif setup == "ideal_sensing":
        rig = {"sensing": "ideal"}
    else:
        rig = {"dbc": str(DBC_DIR / "hydraulic_hil_2khz.dbc")}
    rig = _same_run(1.5, faults=FAULTS[:4], **rig)
    assert rig.node.kernel.cycles > 1000


def test_a_machine_profile_with_a_counter_of_its_own_gives_the_same_bytes():
    """The example machine (a SYNC, a setpoint with a 2-bit counter of its own)."""
    from test_profile import MACHINE, MachineBridge

    profile = load_profile(MACHINE)
    ours, rig = _frames(True, 2.0, profile=profile, bridge=MachineBridge())
    theirs, _ = _frames(False, 2.0, profile=profile, bridge=MachineBridge())
    assert ours == theirs and rig.node.kernel.cycles > 1500


def test_a_sample_the_kernel_refuses_changes_nothing():
    """An implausible sample (an angle jump) and a low supply: REFUSED, and the state,
    the estimator and the ring of commands as they were."""
    cfg = load_config()
    cycle = ControlCycle(cfg, "diarc", as_sent=CODEC.command_as_sent)
    kernel = SampleKernel(cycle, CODEC)
    from gateway.measurement import Measurement

    for j in range(300):  # in control, past the ramp-in
        cycle.step(Measurement(j * 1e-3, 0.17, None, 3.0e6, 1.5e6, 7.0e6))
    assert kernel.steady()
    kernel.take(5)
    before = (kernel.f.copy(), kernel.i.copy(), cycle.controller.estimator._st.copy(),
              cycle.checks._commands.copy())
    for sample in ((0.3, 0.27, 3.0e6, 1.5e6, 7.0e6),  # a jump
                   (0.3, 0.17, 3.0e6, 1.5e6, 2.0e6),  # a low supply
                   (0.3, math.nan, 3.0e6, 1.5e6, 7.0e6)):
        t, q, p1, p2, ps = sample
        assert kernel.step(t, q, None, p1, p2, ps, 3) == REFUSED
    after = (kernel.f, kernel.i, cycle.controller.estimator._st, cycle.checks._commands)
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    assert kernel.step(0.3, 0.17, None, 3.0e6, 1.5e6, 7.0e6, 3) != REFUSED
    assert kernel.release() == 6  # the command's counter stepped once


def test_the_kernel_calls_see_its_arrays_where_they_are():
    """The compiled calls take the arrays by address (:func:`address_table`): the
    table holds each array's address and shape, a write through the kernel lands in the
    Python objects' own arrays (the estimator's state, the valve check's ring), and an
    array of the wrong dtype, shape or layout is refused, not read as another."""
    from gateway.measurement import Measurement

    cycle = ControlCycle(load_config(), "diarc", as_sent=CODEC.command_as_sent)
    kernel = SampleKernel(cycle, CODEC)
    table = kernel._table.reshape(-1, 3)
    assert [tuple(row) for row in table] == [
        (a.ctypes.data, a.shape[0], a.shape[1] if a.ndim == 2 else 1) for a in kernel._args]
    assert table[4, 0] == cycle.controller.estimator._st.ctypes.data
    assert table[3, 0] == cycle.checks._commands.ctypes.data
    for j in range(300):  # in control, past the ramp-in
        cycle.step(Measurement(j * 1e-3, 0.17, None, 3.0e6, 1.5e6, 7.0e6))
    kernel.take(0)
    st, ring = cycle.controller.estimator._st, cycle.checks._commands
    before = st.copy()
    # (no pressure step: 0.1 MPa in a period at rest is judged by the pressure step check
    # on which side of zero a 1e-13 V spool lies, a coin toss between builds)
    assert kernel.step(0.3, 0.1705, None, 3.0e6, 1.5e6, 7.0e6, 12) != REFUSED
    assert not np.array_equal(st, before)  # the estimator's own array, updated
    assert kernel.out[O_U] in ring  # the command sent, in the valve check's own ring
    args = list(kernel._args)
    for n, bad in ((0, np.zeros(3, dtype=np.float32)), (1, np.zeros(3)),
                   (10, np.zeros(4, dtype=np.int64)), (2, np.zeros(8)[::2])):
        wrong = args.copy()
        wrong[n] = bad
        with pytest.raises(TypeError, match=f"kernel array {n}"):
            address_table(tuple(wrong))


def test_what_the_kernel_does_not_serve_is_said():
    cfg = load_config()
    assert unavailable(ControlCycle(cfg, "darc", as_sent=CODEC.command_as_sent),
                       CODEC) == "controller darc"
    with pytest.raises(ValueError, match="controller darc"):
        SampleKernel(ControlCycle(cfg, "darc", as_sent=CODEC.command_as_sent), CODEC)
    rig = SimRig(options=GatewayOptions(duration_s=1e9, dry_run=True))
    assert rig.node.kernel is None
    rig.close()


def test_a_late_pressures_frame_and_a_silence_on_the_pair_path_as_on_the_python_path():
    """Frames of a clean run fed to two nodes straight (no health checks between, as a
    node reads a backlog): one Pressures frame 0.6 periods after its Encoder frame (a
    stale pair), then 16 samples missing: the next one's counter one more than the last
    one's, but after a silence in which it may have wrapped (the clock numbers it). The same frames sent, the same counts."""
    from gateway.node import GatewayNode

    recorded: list[can.Message] = []

    class Keep(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            if msg.arbitration_id in (CODEC.encoder.frame_id, CODEC.pressures.frame_id):
                recorded.append(msg)

    SimRig(traffic_log=Keep()).run(2.5).close()
    T = 1e-3
    feed, late = [], None
    for msg in recorded:
        k = round(msg.timestamp / T)
        if 1200 <= k < 1216:  # (the boom slow: the angle moves less than a jump)
            continue  # the silence
        if k == 900 and msg.arbitration_id == CODEC.pressures.frame_id:
            msg = can.Message(timestamp=msg.timestamp + 0.6 * T, arbitration_id=msg.arbitration_id,
                              data=msg.data, is_extended_id=False)
            late = msg
        feed.append(msg)
    assert late is not None

    class Sent(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="sent")
            self.frames: list = []

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.frames.append((msg.arbitration_id, bytes(msg.data)))

        def _recv_internal(self, timeout):
            return None, False

    runs = {}
    for compiled in (True, False):
        now = [0.0]
        node = GatewayNode(Sent(), GatewayCodec(load_dbc()), load_config(),
                           GatewayOptions(duration_s=1e9, compiled_cycle=compiled),
                           clock=lambda: now[0])
        for msg in feed:
            now[0] = msg.timestamp
            node.on_message(msg)
        runs[compiled] = node
    ours, theirs = runs[True], runs[False]
    status_id = CODEC.status.frame_id
    a, b = ([(f, d) for f, d in n.bus.frames if f != status_id] for n in (ours, theirs))
    assert a == b and len(a) > 2000
    assert ours.counts == theirs.counts and ours.counts["late_samples"] == 1
    assert ours.samples.k == theirs.samples.k and ours.counts["samples_lost"] == 17  # (and the stale pair)
    assert ours.kernel.pairs > 2000


def test_a_sine_reference_gives_the_same_bytes():
    """A sine (the compiled reference rule's other kind), joined from rest at the start
    as the Python cycle joins it."""
    options = GatewayOptions(duration_s=1e9, reference=(0.6, 0.3, 0.5))
    rig = _same_run(3.5, options=options)
    assert rig.node.cycle.trajectory.kind == ReferenceKind.SINE
    assert rig.node.kernel.cycles > 1500  # from the end of the ramp onto the sine


def test_a_reference_from_a_file_runs_on_the_python_path(tmp_path):
    path = tmp_path / "setpoints.csv"
    path.write_text("0,0.17\n1,0.5\n")
    cycle = ControlCycle(load_config(), "diarc", as_sent=CODEC.command_as_sent,
                         reference=path)
    assert unavailable(cycle, CODEC) == "a reference from a file"
