"""Setpoints from the bus (``gateway run --reference bus``, ``gateway setpoint``): the
shaped reference, a silent source that holds, the frames, the node, the closed loop, all
in simulated time."""

import sys
import threading
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from hydraulic_hil_dbc.profile import ProfileError, load_profile
from hydraulic_hil_dbc.values import FaultFlag
from gateway.cli import main
from gateway.commands import send_setpoints
from gateway.codec import DEFAULT_DBC, CounterError, CrcError, GatewayCodec, LengthError, load_dbc
from gateway.config import ConfigError, load_config
from gateway.node import GatewayNode, GatewayOptions
from gateway.simulate import simulate
from gateway.trajectory import (SHAPING_RAD_S, StreamSpec, Streamed, parse_reference,
                                setpoint_source)
from plant_emulator.sensors import make_plant

sys.path.insert(0, str(Path(__file__).parent))
from test_can_loop import Clock, LockstepStepper  # noqa: E402

T = 0.001
SPEED = 1.0  # rad/s


def stream(velocity=False, timeout=0.2):
    return Streamed(StreamSpec(velocity, timeout, "test"), T, SPEED, 0.0, 1.4)


def run(s, setpoints, n, t0=0.0):
    """``n`` samples from ``t0``: the setpoints due (sample index -> value) heard, the
    loss checked, the reference read; an (n, 4) array."""
    rows = []
    for k in range(n):
        t = t0 + k * T
        if k in setpoints:
            s.on_setpoint(t, setpoints[k])
        s.check(t)
        rows.append(s.at(t))
    return np.array(rows)


def test_a_setpoint_step_starts_where_the_boom_stands_and_is_shaped_c3():
    s = stream()
    s.begin(0.5, 0.0)
    assert s.at(0.0) == (0.5, 0.0, 0.0, 0.0)
    ref = run(s, {k: 0.9 for k in range(0, 3000, 20)}, 3000)
    assert ref[0, 0] == pytest.approx(0.5, abs=1e-6)
    assert np.max(ref[:, 1]) <= SPEED + 1e-9 and np.min(ref[:, 1]) >= -1e-9
    assert ref[-1, 0] == pytest.approx(0.9, abs=1e-6)
    for i in range(3):  # each derivative is the next one's integral
        fd = np.gradient(ref[:, i], T)[5:-5]
        assert np.max(np.abs(fd - ref[5:-5, i + 1])) <= 2e-3 * np.max(np.abs(ref[:, i + 1]))
    summary = s.summary()
    assert summary["setpoints"] == 150 and summary["losses"] == [] and summary["clipped"] == 0
    assert summary["slowed"] is None  # a constant setpoint asks for no speed


def test_a_silent_source_holds_without_jumping_or_turning_back():
    s = stream()
    s.begin(0.2, 0.0)
    heard = {k: 1.2 for k in range(0, 1000, 20)}  # then silent from 0.98 s
    ref = run(s, heard, 3000)
    v_lost = ref[1180, 1]
    assert 0.5 * SPEED < v_lost <= SPEED  # moving at speed when it was lost
    assert s.lost and len(s.summary()["losses"]) == 1
    loss = s.summary()["losses"][0]
    assert loss["lost_at_s"] == pytest.approx(0.98 + 0.2 + T, abs=1.5 * T)
    after = ref[1181:]
    assert np.min(after[:, 1]) >= -1e-9  # comes to rest, never back
    assert abs(after[-1, 1]) <= 1e-3 and after[-1, 0] < 1.2
    assert after[-1, 0] - ref[1181, 0] <= 3 * v_lost / SPEED / SHAPING_RAD_S * SPEED + 1e-6
    assert np.max(np.abs(np.diff(ref[:, 0]))) <= SPEED * T + 1e-9  # no jump
    s.on_setpoint(3.0, 0.4)  # back: from where it came to rest
    assert not s.lost
    loss = s.summary()["losses"][0]
    assert loss["resumed_at_s"] == 3.0 and loss["moved_rad"] == pytest.approx(
        after[-1, 0] - ref[1180, 0], abs=2e-3)
    back = run(s, {k: 0.4 for k in range(0, 3000, 20)}, 3000, 3.0)
    assert back[-1, 0] == pytest.approx(0.4, abs=1e-5)


def test_no_setpoint_at_all_is_lost_after_the_timeout_and_holds_the_boom():
    s = stream()
    s.begin(0.7, 0.0)
    ref = run(s, {}, 500)
    assert s.lost and s.summary()["losses"][0]["lost_at_s"] == pytest.approx(0.201, abs=T)
    assert np.max(np.abs(ref[:, 0] - 0.7)) <= 1e-12 and np.max(np.abs(ref[:, 1])) <= 1e-9


def test_a_velocity_demand_moves_and_stops_at_the_soft_limit():
    s = stream(velocity=True)
    s.begin(0.5, 0.0)
    ref = run(s, {k: 0.5 for k in range(0, 1000, 20)} | {k: 0.0 for k in range(1000, 3000, 20)},
              3000)
    assert ref[-1, 0] == pytest.approx(1.0, abs=2e-3)  # 0.5 rad/s for 1 s
    assert abs(ref[-1, 1]) <= 1e-4
    fast = stream(velocity=True)
    fast.begin(1.0, 0.0)
    ref = run(fast, {k: 3.0 for k in range(0, 3000, 20)}, 3000)  # beyond the limit
    assert np.max(ref[:, 1]) <= SPEED + 1e-9
    assert np.max(ref[:, 0]) <= 1.4 + 1e-9 and ref[-1, 0] == pytest.approx(1.4, abs=1e-4)
    summary = fast.summary()
    assert summary["clipped"] == 150 and summary["speed_asked_rad_s"] == 3.0
    assert summary["slowed"].startswith("setpoints shaped to what the valve can drive")


def test_an_angle_beyond_the_soft_limits_is_clipped_and_counted():
    s = stream()
    s.begin(1.0, 0.0)
    ref = run(s, {0: 2.0, 20: -1.0}, 10)
    assert s.summary()["clipped"] == 1 and s._target == 1.4
    s.on_setpoint(0.03, -1.0)
    assert s.summary()["clipped"] == 2 and s._target == 0.0
    assert np.all(ref[:, 0] >= 1.0)


def test_parse_reference_and_setpoint_sources(tmp_path):
    assert parse_reference("bus") == StreamSpec()
    assert setpoint_source("0.75")[0](12.0) == 0.75
    f, length = setpoint_source("sine:0.8,0.1,0.5")
    assert length is None and f(0.5) == pytest.approx(0.9)
    path = tmp_path / "sp.csv"
    path.write_text("t_s,angle_rad\n0,0.6\n1,0.6\n1,0.8\n2,0.8\n")
    f, length = setpoint_source(str(path))
    assert length == 2.0 and f(0.5) == 0.6 and f(1.5) == 0.8 and f(9.0) == 0.8
    for bad in ("bus", "cycle", "nan", "sine:1,2", str(tmp_path / "none.csv")):
        with pytest.raises(ConfigError):
            setpoint_source(bad)


# -- the frames -----------------------------------------------------------------------
def test_the_setpoint_frame_encodes_as_cantools_and_is_checked():
    codec = GatewayCodec(load_dbc())
    db = cantools.database.load_file(str(DEFAULT_DBC))
    fid = codec.setpoint.frame_id
    data = codec.encode_setpoint(5, 0.812345)
    assert db.decode_message(fid, data)["SetpointAngle"] == pytest.approx(0.812345, abs=1e-6)
    assert data == db.encode_message(fid, {"Setpoint_CRC": data[0], "Setpoint_Counter": 5,
                                           "SetpointAngle": 0.812345, "SetpointVelocity": 0})
    frame = codec.decode(fid, data)
    assert frame.counter == 5 and frame.value == pytest.approx(0.812345, abs=1e-6)
    with pytest.raises(CounterError):  # the same counter again: no news
        codec.decode(fid, data)
    bad = bytearray(codec.encode_setpoint(6, 0.5))
    bad[4] ^= 1
    with pytest.raises(CrcError):
        codec.decode(fid, bytes(bad))
    with pytest.raises(LengthError):
        codec.decode(fid, data[:7])
    assert codec.decode(fid, codec.encode_setpoint(7, 99.0)).value == pytest.approx(8.388607)


def profile_with(tmp_path, inputs_extra, message="Setpoint"):
    text = (Path(DEFAULT_DBC).with_name("hydraulic_hil.profile.toml").read_text()
            .replace('dbc = "hydraulic_hil.dbc"', f'dbc = "{DEFAULT_DBC}"'))
    text = text.replace('setpoint_angle = { message = "Setpoint", signal = "SetpointAngle", '
                        'unit = "rad" }', inputs_extra)
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


def test_a_profile_maps_one_setpoint_in_a_message_of_its_own(tmp_path):
    both = ('setpoint_angle = { message = "Setpoint", signal = "SetpointAngle", unit = "rad" }\n'
            'setpoint_velocity = { message = "Setpoint", signal = "SetpointVelocity", '
            'unit = "rad/s" }')
    with pytest.raises(ProfileError, match="setpoint_angle or setpoint_velocity, not both"):
        load_profile(profile_with(tmp_path, both))
    inside = 'setpoint_angle = { message = "Encoder", signal = "Velocity", unit = "rad" }'
    with pytest.raises(ProfileError, match="unit|message of its own"):
        load_profile(profile_with(tmp_path, inside))
    velocity = 'setpoint_velocity = { message = "Setpoint", signal = "SetpointVelocity", ' \
               'unit = "deg/s" }'
    with pytest.raises(ProfileError, match="the DBC gives Setpoint.SetpointVelocity in 'rad/s'"):
        load_profile(profile_with(tmp_path, velocity))
    p = load_profile(profile_with(tmp_path, velocity.replace("deg/s", "rad/s")))
    codec = GatewayCodec(p.db, p)
    assert codec.setpoint_map.quantity == "setpoint_velocity"
    none = load_profile(profile_with(tmp_path, ""))
    with pytest.raises(ConfigError, match="maps no setpoint"):
        GatewayNode(can.Bus(interface="virtual", channel="no-setpoint"),
                    GatewayCodec(none.db, none), load_config(),
                    GatewayOptions(reference=StreamSpec()))


def test_send_setpoints_on_deadlines_with_counters(tmp_path):
    codec = GatewayCodec(load_dbc())
    tx = can.Bus(interface="virtual", channel="sender")
    rx = can.Bus(interface="virtual", channel="sender")
    clock = Clock()
    stop = threading.Event()
    waits = []
    stop.wait = lambda s: (waits.append(s), setattr(clock, "t", clock.t + s))  # noqa: B023
    sent, failed = send_setpoints(tx, codec, lambda t: 0.5 + t, 0.1, stop, clock)
    frames = []
    while (m := rx.recv(timeout=0)) is not None:
        frames.append(m)
    tx.shutdown()
    rx.shutdown()
    assert sent == len(frames) == 6 and failed == 0  # 0, 20, ... 100 ms
    assert waits == pytest.approx([0.02] * 6)
    rx_codec = GatewayCodec(load_dbc())
    got = [rx_codec.decode(m.arbitration_id, bytes(m.data)) for m in frames]
    assert [g.counter for g in got] == list(range(6))
    assert [g.value for g in got] == pytest.approx([0.5 + 0.02 * k for k in range(6)], abs=1e-6)


def test_gateway_setpoint_cli_errors(tmp_path, capsys):
    assert main(["setpoint", "-i", "virtual", "-c", "cli", "bus"]) == 2
    assert "a number, sine:" in capsys.readouterr().err
    none = profile_with(tmp_path, "")
    assert main(["setpoint", "-i", "virtual", "-c", "cli", "--profile", str(none), "0.5"]) == 2
    assert "maps no setpoint" in capsys.readouterr().err
    assert main(["simulate", "--reference", "bus", "--duration", "1"]) == 2
    assert "needs a bus" in capsys.readouterr().err
    assert main(["setpoint", "-i", "virtual", "-c", "cli", "0.5", "--duration", "0.04"]) == 0
    assert "sent 3 setpoints" in capsys.readouterr().out


# -- the node and the closed loop ------------------------------------------------------
class SetpointRig(LockstepStepper):
    """The lockstep rig with an operator's panel on the bus: before the plant's sample
    ``k`` goes out, the setpoint ``setpoints[k]`` does (where there is one)."""

    def __init__(self, clock, channel, setpoints):
        super().__init__(clock, channel)
        self.setpoints, self._done_k, self._n = setpoints, None, 0
        self.panel = GatewayCodec(load_dbc())

    def recv(self, timeout=None):
        k = self.emulator._k
        if k in self.setpoints and k != self._done_k:
            self._done_k = k
            self.plant_bus.send(can.Message(arbitration_id=0x180, is_extended_id=False,
                                            data=self.panel.encode_setpoint(
                                                self._n, self.setpoints[k])))
            self._n += 1
        return super().recv(timeout)


def test_a_gateway_follows_the_bus_holds_through_its_loss_and_resumes():
    """Setpoints every 20 ms, silent for 0.6 s, then another target: the reference is
    tracked, held (FaultFlags' setpoint-lost bit on GatewayStatus, no safe state), and
    resumed; the report names the loss."""
    heard = {k: 0.3 for k in range(0, 1000, 20)} | {k: 0.25 for k in range(1600, 3000, 20)}
    clock = Clock()
    rig = SetpointRig(clock, "bus-setpoint", heard)
    log = can.BufferedReader()
    node = GatewayNode(rig, GatewayCodec(load_dbc()), load_config(),
                       GatewayOptions(duration_s=3.0, reference=StreamSpec()), log, clock=clock)
    report = node.run(threading.Event())
    rig.close()
    loop, ref = report["loop"], report["reference"]
    assert loop["cycles"] == 3000 and loop["safe_state_entries"] == 0
    assert loop["setpoint_lost_events"] == 1 and loop["alive_counter_repeats"] == 0
    # (the first went out before the gateway listened: the backlog of its start)
    assert ref["kind"] == "bus" and len(heard) - 1 <= ref["setpoints"] <= len(heard)
    (loss,) = ref["losses"]
    assert loss["lost_at_s"] == pytest.approx(0.98 + 0.2, abs=3e-3)
    assert loss["resumed_at_s"] == pytest.approx(1.6, abs=2e-3)
    assert report["tracking"]["max_abs_error_rad"] <= 1e-3
    res = node.result(0.0)
    r, t = res.trace.reference_rad, res.trace.t_s
    assert np.max(np.abs(np.diff(r))) <= 1.2 * ref["speed_limit_rad_s"] * T  # never a jump
    held = r[(t > loss["lost_at_s"]) & (t < 1.6)]  # (lost on the way to 0.3)
    assert np.all(np.diff(held) >= -1e-9) and held[-1] < 0.3  # comes to rest, not back
    speed = lambda a, b: np.mean(np.diff(r[(t > a) & (t < b)])) / T  # noqa: E731
    assert speed(1.55, 1.6) <= 0.25 * speed(1.18, 1.2)  # slowing down
    assert r[-1] == pytest.approx(0.25, abs=1e-4)
    flags = []
    while (m := log.get_message(0)) is not None:
        if m.arbitration_id == 0x202:
            flags.append(GatewayCodec(load_dbc()).decode_own(0x202, bytes(m.data)).fault_flags)
    lost = [bool(f & FaultFlag.SETPOINT_LOST) for f in flags]
    assert True in lost and not lost[-1]  # set during the loss, clear after
    assert lost.index(True) >= 100 and False in lost[lost.index(True):]


def test_closed_loop_on_the_realistic_machine_through_a_loss():
    """The realistic preset, plant and sensing, an operator's setpoints every 20 ms (a
    step, then a 0.25 Hz sine), lost for 1 s: tracked within the file reference's
    figures, held through the loss."""
    def value(t):
        return 0.6 if t < 2 else 0.9 if t < 6 else 0.75 + 0.1 * np.sin(np.pi / 2 * (t - 6))

    heard = [(k * 0.02, value(k * 0.02)) for k in range(1000) if not 500 <= k < 550]
    run_ = simulate(load_config("realistic"), "diarc", make_plant("realistic", 0, "realistic"),
                    20.0, "realistic", reference=StreamSpec(False, 0.2, "test"),
                    setpoints=heard)
    e = np.abs(run_.error_rad)
    assert np.nanmax(e) <= 1.5e-4
    assert np.nanmax(e[run_.trace.t_s > 2.0]) <= 1e-4
    (loss,) = run_.reference["losses"]
    assert loss["lost_at_s"] == pytest.approx(9.98 + 0.2, abs=2e-3) and loss["resumed_at_s"] == 11.0
    t, r = run_.trace.t_s, run_.trace.reference_rad
    held = np.diff(r[(t > 10.181) & (t < 11.0)])
    assert np.all(held >= -1e-9) or np.all(held <= 1e-9)  # coming to rest, never back
    assert np.ptp(r[(t > 10.8) & (t < 11.0)]) <= 5e-4
