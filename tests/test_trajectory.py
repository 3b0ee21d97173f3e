"""Reference trajectory: C3 point-to-point cycle."""

import numpy as np
import pytest

from gateway.config import load_config
from gateway.trajectory import PointToPoint, septic


@pytest.fixture(scope="module")
def traj():
    return PointToPoint(load_config().trajectory)


def test_septic_boundary_conditions():
    assert septic(0.0) == (0.0, 0.0, 0.0, 0.0)
    s, ds, d2s, d3s = septic(1.0)
    assert s == pytest.approx(1.0) and ds == pytest.approx(0.0, abs=1e-12)
    assert d2s == pytest.approx(0.0, abs=1e-9) and d3s == pytest.approx(0.0, abs=1e-9)


def test_cycle_limits_and_figures_of_the_notes(traj):
    t = np.arange(0.0, 20.0, 1e-3)
    r = [traj.at(x) for x in t]
    q = np.array([x.angle_rad for x in r])
    v = np.array([x.velocity_rad_s for x in r])
    a = np.array([x.accel_rad_s2 for x in r])
    assert q.min() == pytest.approx(0.17) and q.max() == pytest.approx(1.57)
    assert abs(v).max() == pytest.approx(0.77, abs=0.01)
    assert abs(a).max() == pytest.approx(0.66, abs=0.01)
    assert q[int(5.5 / 1e-3)] == pytest.approx(1.57)  # dwell at the top


def test_derivatives_are_consistent_and_continuous(traj):
    h = 1e-5
    for t in np.linspace(0.0, 20.0, 401):
        r, rp, rm = traj.at(t), traj.at(t + h), traj.at(t - h) if t > h else traj.at(t)
        if t <= h:
            continue
        assert (rp.angle_rad - rm.angle_rad) / (2 * h) == pytest.approx(r.velocity_rad_s, abs=1e-6)
        assert (rp.velocity_rad_s - rm.velocity_rad_s) / (2 * h) == pytest.approx(
            r.accel_rad_s2, abs=1e-5)
        assert (rp.accel_rad_s2 - rm.accel_rad_s2) / (2 * h) == pytest.approx(
            r.jerk_rad_s3, abs=1e-3)
    # Jerk is continuous across the joins between dwell and move (C3).
    for t_join in (1.0, 5.0, 6.0, 10.0):
        assert traj.at(t_join - 1e-7).jerk_rad_s3 == pytest.approx(
            traj.at(t_join + 1e-7).jerk_rad_s3, abs=1e-4)
