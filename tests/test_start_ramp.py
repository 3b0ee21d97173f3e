"""The reference starts where the boom stands (issue 31): a cycle away from the boom's
start angle is joined along a ramp sized by the valve's flow, not asked of the law at
once. In simulated time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gateway.config import load_config
from gateway.cycle import (RAMP_SPEED_SHARE, START_RAMP_MIN_OFFSET_RAD, ControlCycle,
                           flow_limited_speed_rad_s)
from gateway.measurement import Measurement
from gateway.simulate import simulate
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
