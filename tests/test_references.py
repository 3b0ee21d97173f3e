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
from gateway.trajectory import SEPTIC_PEAK_SLOPE, PointToPoint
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
