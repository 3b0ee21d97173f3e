"""References the machine can follow (issue 31): the reference starts where the boom
stands (a cycle away from the boom's start angle is joined along a ramp sized by the
valve's flow), and a move asked faster than the valve can drive is slowed to what it
can, and says so. In simulated time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gateway.config import load_config
from gateway.cycle import (MOVE_SPEED_SHARE, RAMP_SPEED_SHARE, START_RAMP_MIN_OFFSET_RAD,
                           ControlCycle, flow_limited_speed_rad_s)
from gateway.measurement import Measurement
from gateway.simulate import simulate
from gateway.config import ConfigError
from gateway.trajectory import (SEPTIC_PEAK_SLOPE, SHAPING_RAD_S, PointToPoint, Recorded, Sine,
                                make_reference, parse_reference, read_setpoints,
                                reference_at, shape)
from plant_emulator.sensors import make_plant


def _fast_moves(cfg):
    """0.8 -> 0.9 rad in 0.3 s, the boom starting at 0.17 rad."""
    return replace(cfg, trajectory=replace(cfg.trajectory, low_rad=0.8, high_rad=0.9,
                                           move_s=0.3))


def test_a_cycle_away_from_the_boom_starts_where_it_stands():
    cfg = _fast_moves(load_config("realistic"))
    run = simulate(cfg, "diarc", make_plant("realistic", 0, "realistic"), 4.0)
    ref, angle = run.trace.reference_rad, run.trace.angle_rad
    assert ref[0] == pytest.approx(angle[0], abs=1e-4)  # not 0.63 rad off
    assert run.tracking()["max_abs_error_rad"] <= 2e-4
    # The ramp is as long as the valve's speed needs: at most RAMP_SPEED_SHARE of it.
    speed = np.abs(np.diff(ref)) / cfg.loop.period_s
    ramp = run.trace.t_s < 2.0
    assert speed[ramp[1:]].max() <= RAMP_SPEED_SHARE * flow_limited_speed_rad_s(cfg) * 1.01
    assert ref[-1] == pytest.approx(0.8, abs=0.11)  # then on the cycle


def test_a_boom_at_the_reference_gets_no_ramp():
    """The benchmark starts at low_rad: the cycle runs from its first sample, as before."""
    cfg = load_config("realistic")
    cycle = ControlCycle(cfg, "diarc")
    start = cfg.trajectory.low_rad + 0.5 * START_RAMP_MIN_OFFSET_RAD
    cycle.step(Measurement(0.0, start, None, 3e6, 2e6))
    assert cycle._resume_from is None
    far = ControlCycle(cfg, "diarc")
    far.step(Measurement(0.0, cfg.trajectory.low_rad + 0.3, None, 3e6, 2e6))
    assert far._resume_from is not None and far._resume_from[3] > cfg.supervision.resume_ramp_s


def test_a_move_asked_too_fast_is_slowed_to_the_valves_speed():
    cfg = load_config()
    asked = replace(cfg.trajectory, move_s=1.0)
    span = asked.high_rad - asked.low_rad
    traj = PointToPoint(asked, 1.0)
    assert traj.move == pytest.approx(SEPTIC_PEAK_SLOPE * span / 1.0)
    assert traj.period == pytest.approx(2.0 * (asked.dwell_s + traj.move))
    peak = max(abs(traj.at(t).velocity_rad_s) for t in np.arange(0.0, traj.period, 1e-3))
    assert peak == pytest.approx(1.0, rel=1e-3)
    assert traj.summary()["extra_s_per_move"] == pytest.approx(traj.move - 1.0)
    slow = PointToPoint(cfg.trajectory, 1.0)  # the benchmark's 4 s move is slower: as asked
    assert slow.move == cfg.trajectory.move_s and slow.stretch == 1.0
    assert PointToPoint(asked).move == 1.0  # no limit: as asked


@pytest.mark.parametrize("move_s", [2.0, 1.0])
def test_the_benchmark_asked_faster_keeps_the_valve_off_its_limit(move_s):
    """The benchmark's moves asked in 2 s and 1 s (the valve cannot: 107 % and 214 % of
    its speed): slowed to MOVE_SPEED_SHARE of it, the command at its limit in under 1 %
    of the samples and the error against the reference run within 1e-4 rad."""
    cfg = load_config("realistic")
    cfg = replace(cfg, trajectory=replace(cfg.trajectory, move_s=move_s))
    run = simulate(cfg, "diarc", make_plant("realistic", 0, "realistic"), 12.0)
    tr = run.tracking()
    assert tr["command_at_limit_share"] < 0.01
    assert tr["max_abs_error_rad"] <= 1e-4
    ref = run.reference
    assert ref["move_asked_s"] == move_s and ref["move_s"] > move_s
    assert ref["speed_peak_rad_s"] == pytest.approx(
        MOVE_SPEED_SHARE * flow_limited_speed_rad_s(cfg), rel=1e-6)


# -- a sine, setpoints from a file (issue 31, item 1) ---------------------------------
def _derivatives_agree(at, t0, t1, dt=1e-4, rtol=2e-3):
    """Each derivative of ``at`` is the central difference of the one before it."""
    ts = np.arange(t0, t1, 0.01)
    for t in ts:
        lo, hi, mid = at(t - dt), at(t + dt), at(t)
        for j in range(3):
            fd = (hi[j] - lo[j]) / (2 * dt)
            assert fd == pytest.approx(mid[j + 1], rel=rtol, abs=1e-6 * (1 + abs(mid[j + 1]))), (t, j)


def test_moves_and_sines_are_slowed_to_the_acceleration_and_jerk_the_cylinder_gives():
    """Issue 31 item 2: the cylinder's force and the valve's flow bound a reference's
    acceleration and jerk as the flow bounds its speed; a move or a sine asking more is
    slowed to the first bound it meets, and says which."""
    from gateway.actuator import Actuator
    from gateway.cycle import MOVE_RESPONSE_SHARE, reference_limits
    from gateway.trajectory import SEPTIC_PEAK_ACCEL, SEPTIC_PEAK_JERK, Limits

    cfg = load_config()
    act, theta = Actuator(cfg.actuator), np.array(cfg.estimator.theta_initial)
    q = 0.9  # at one angle, by hand: the force balance with supply and tank on the sides
    kin = act.kinematics(q)
    ps, pt, s1, s2 = 7.0e6, 0.3e6, act.s1, act.s2
    grav = theta[4] * np.cos(q) - theta[3]
    up = (kin.jx * (ps * s1 - pt * s2) - theta[1] - grav) / theta[0]
    down = (grav - theta[1] - kin.jx * (pt * s1 - ps * s2)) / theta[0]
    accel, jerk = act.response_limits(theta, 10.0, q, q)
    assert accel == pytest.approx(min(up, down))
    assert jerk == pytest.approx(kin.jx * act.kq * 10.0 * np.sqrt(0.5 * ps) / theta[5]
                                 * (s1 / kin.v1 + s2 / kin.v2) / theta[0])
    heavy = theta.copy()
    heavy[4] = 5 * theta[4]  # a heavier load: less acceleration up
    assert 0.0 < act.response_limits(heavy, 10.0, 0.0, 1.9)[0] < \
        act.response_limits(theta, 10.0, 0.0, 1.9)[0]
    heavy[4] = 10 * theta[4]  # one it cannot hold at 0 rad: none feasible, none limited
    assert act.response_limits(heavy, 10.0, 0.0, 1.9)[0] == 0.0
    lim = reference_limits(cfg)
    whole = act.response_limits(theta, cfg.safety.command_limit_v, cfg.safety.angle_min_rad,
                                cfg.safety.angle_max_rad)
    assert (lim.accel_rad_s2, lim.jerk_rad_s3) == pytest.approx(
        tuple(MOVE_RESPONSE_SHARE * v for v in whole))

    asked = replace(cfg.trajectory, low_rad=0.5, high_rad=0.55, move_s=0.05)  # 150 rad/s^2
    for limits, which, move in (
            (Limits(10.0, 20.0), "acceleration", np.sqrt(SEPTIC_PEAK_ACCEL * 0.05 / 20.0)),
            (Limits(10.0, 1e6, 300.0), "jerk", (SEPTIC_PEAK_JERK * 0.05 / 300.0) ** (1 / 3)),
            (Limits(0.5, 20.0, 300.0), "speed", SEPTIC_PEAK_SLOPE * 0.05 / 0.5)):
        traj = PointToPoint(asked, limits)
        assert traj.limited_by == which and traj.move == pytest.approx(move)
        ref = [traj.at(t) for t in np.arange(asked.dwell_s, asked.dwell_s + traj.move, 1e-4)]
        assert max(abs(r.accel_rad_s2) for r in ref) <= limits.accel_rad_s2 * (1 + 1e-3)
        assert max(abs(r.jerk_rad_s3) for r in ref) <= limits.jerk_rad_s3 * (1 + 1e-3)
    assert "acceleration the cylinder can give" in \
        PointToPoint(asked, Limits(10.0, 20.0)).summary()["slowed"]
    assert PointToPoint(asked, Limits(10.0, 0.0)).limited_by is None  # 0: no bound
    sine = Sine(0.8, 0.1, 5.0, Limits(10.0, 20.0))  # asks 99 rad/s^2
    assert sine.limited_by == "acceleration"
    assert sine.omega ** 2 * 0.1 == pytest.approx(20.0)
    assert "sine slowed to the acceleration the cylinder can give" in sine.summary()["slowed"]


def test_a_sine_and_its_derivatives_and_the_compiled_rule():
    sine = Sine(0.8, 0.3, 0.5)
    _derivatives_agree(sine.at, 0.01, 3.0)
    assert sine.at(0.5) == pytest.approx((0.8 + 0.3, 0.0, -0.3 * np.pi ** 2, 0.0), abs=1e-12)
    for t in (0.0, 0.37, 2.2):
        assert reference_at(*sine.params(), t) == pytest.approx(tuple(sine.at(t)), abs=0)
    p2p = PointToPoint(load_config().trajectory)
    for t in (0.5, 2.7, 6.1):
        assert reference_at(*p2p.params(), t) == pytest.approx(tuple(p2p.at(t)), abs=0)
    assert sine.summary()["slowed"] is None


def test_a_sine_asked_too_fast_runs_slower_and_says_by_how_much():
    sine = Sine(0.8, 0.5, 1.0, 1.0)  # asks 3.14 rad/s
    assert sine.frequency_hz == pytest.approx(1.0 / (2 * np.pi * 0.5))
    peak = max(abs(sine.at(t).velocity_rad_s) for t in np.arange(0, 4, 1e-3))
    assert peak == pytest.approx(1.0, rel=1e-4)
    s = sine.summary()
    assert s["frequency_asked_hz"] == 1.0 and "0.318 Hz, not 1" in s["slowed"]


def test_shaping_keeps_to_the_speed_limit_and_is_smooth_to_the_jerk():
    T, v = 1e-3, 0.8
    setpoint = np.r_[np.full(500, 0.2), np.full(4000, 1.0), np.full(3000, 0.6)]  # two steps
    table = shape(setpoint, T, v)
    assert table[0] == pytest.approx((0.2, 0, 0, 0))  # at rest at the first setpoint
    assert np.max(np.abs(table[:, 1])) <= v * (1 + 1e-9)
    assert table[-1, 0] == pytest.approx(0.6, abs=1e-6)  # settled
    assert np.max(np.abs(table[4400, 1:])) < 1e-3
    # The columns are one another's derivatives (the exact discretisation's states) and
    # none of them jumps: the jerk's largest step is that of a 4th-order chain, w^4 T.
    for j in range(3):
        fd = np.diff(table[:, j]) / T
        mid = 0.5 * (table[1:, j + 1] + table[:-1, j + 1])
        assert np.max(np.abs(fd - mid)) <= 1e-3 * np.max(np.abs(table[:, j + 1])) + 1e-9
    assert np.max(np.abs(np.diff(table[:, 3]))) <= SHAPING_RAD_S ** 4 * T * 0.81


def test_setpoints_from_a_file_are_read_and_refused_with_the_row(tmp_path):
    good = tmp_path / "good.csv"
    good.write_text("t_s,angle_rad\n# the operator's setpoints\n0,0.3\n2,0.3\n2,0.9\n")
    t, q = read_setpoints(good)
    assert list(t) == [0, 2, 2] and list(q) == [0.3, 0.3, 0.9]
    commented = tmp_path / "commented.csv"
    commented.write_text("# the operator's setpoints\nt_s,angle_rad\n0,0.3\n")
    assert [list(a) for a in read_setpoints(commented)] == [[0.0], [0.3]]
    for text, why in (("0,0.3\n1\n", "row 2: want two numbers"),
                      ("0,0.3\n2,0.4\n1,0.5\n", "row 3: time 1 s runs back"),
                      ("0,0.3\n1,nan\n", "row 2: not a finite number"),
                      ("t,q\n", "no setpoints"), ("0,0.3,7\n", "row 1: want two numbers")):
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=why):
            read_setpoints(bad)
    cfg = load_config()
    out = tmp_path / "out.csv"
    out.write_text("0,0.3\n5,2.5\n")
    with pytest.raises(ConfigError, match=r"setpoint 2.5 rad at t = 5 s leaves \[safety\]"):
        make_reference(cfg, out, 1.0)
    with pytest.raises(ConfigError, match=r"sine: -0.2 .. 1.8 rad leaves \[safety\]"):
        make_reference(cfg, parse_reference("sine:0.8,1.0,0.1"), 1.0)
    for text in ("sine:0.8,0.3", "sine:a,b,c", "sine:0.8,-1,0.2", "nofile.csv"):
        with pytest.raises(ConfigError, match="--reference"):
            parse_reference(text)
    assert parse_reference("cycle") is None and parse_reference(None) is None
    assert parse_reference("sine:0.8,0.3,0.2") == (0.8, 0.3, 0.2)


def test_a_recorded_reference_holds_before_and_after_and_is_its_table_on_the_grid():
    ref = Recorded([0.0, 1.0, 1.0], [0.3, 0.3, 0.7], 1e-3, 1.0, "steps")
    assert ref.at(-1.0) == (0.3, 0.0, 0.0, 0.0)
    assert tuple(ref.at(0.9)) == pytest.approx(tuple(ref.table[900]))
    assert ref.at(1e6) == pytest.approx((0.7, 0.0, 0.0, 0.0), abs=1e-6)
    s = ref.summary()
    assert s["speed_asked_rad_s"] == np.inf and "asked up to a step" in s["slowed"]
    assert s["max_deviation_at_s"] == pytest.approx(1.0, abs=2e-3)


def test_steps_from_a_file_are_followed_within_their_shaped_reference(tmp_path):
    """An operator's steps (0.3 -> 0.9 -> 0.5 rad), the boom starting at 0.17 rad: the
    loop joins from where the boom stands (after the command's ramp-in) and tracks the
    shaped reference; no sample at the valve's limit. Realistic preset, plant, sensing."""
    path = tmp_path / "steps.csv"
    path.write_text("t_s,angle_rad\n0,0.3\n2,0.3\n2,0.9\n6,0.9\n6,0.5\n")
    cfg = load_config("realistic")
    run = simulate(cfg, "diarc", make_plant("realistic", 0, "realistic"), 10.0,
                   reference=parse_reference(str(path)))
    ref, angle = run.trace.reference_rad, run.trace.angle_rad
    assert ref[0] == pytest.approx(angle[0], abs=1e-4)
    tr = run.tracking()
    assert tr["max_abs_error_rad"] <= 2e-4 and tr["command_at_limit_share"] == 0.0
    assert ref[-1] == pytest.approx(0.5, abs=1e-3)
    assert run.reference["kind"] == "recorded" and run.reference["slowed"]


def test_a_sine_starts_from_rest_where_the_boom_stands():
    cfg = load_config("realistic")
    run = simulate(cfg, "diarc", make_plant("realistic", 0, "realistic"), 6.0,
                   reference=(0.8, 0.4, 0.3))
    ref, angle = run.trace.reference_rad, run.trace.angle_rad
    assert ref[0] == pytest.approx(angle[0], abs=1e-4)
    speed = np.abs(np.diff(ref[:50])) / cfg.loop.period_s
    assert speed.max() < 1e-3  # from rest (and held over the command's ramp-in)
    assert run.tracking()["max_abs_error_rad"] <= 2e-4
    t = run.trace.t_s
    late = t > 5.0  # on the sine by now, half a ramp behind
    assert np.all(np.abs(ref[late] - 0.8) <= 0.4 + 1e-9)
    assert np.ptp(ref[t > 2.5]) == pytest.approx(0.8, abs=0.01)


def test_the_cli_follows_a_sine_asked_too_fast_and_says_so(tmp_path, capsys):
    from gateway.cli import main

    out = tmp_path / "sim.json"
    assert main(["simulate", "--duration", "2", "--reference", "sine:0.9,0.5,1",
                 "--json", str(out)]) == 0
    assert "sine slowed to what the valve can drive: 0.341 Hz, not 1" in capsys.readouterr().out
    import json

    ref = json.loads(out.read_text())["reference"]
    assert ref["kind"] == "sine" and ref["frequency_asked_hz"] == 1.0
    assert main(["simulate", "--duration", "1", "--reference", "sine:0.9,3,1"]) == 2
    assert "error: --reference sine: -2.1 .. 3.9 rad leaves [safety]" in capsys.readouterr().err
