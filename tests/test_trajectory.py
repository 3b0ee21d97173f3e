"""Reference trajectory: C3 point-to-point cycle."""

import numpy as np
import pytest

from gateway.config import load_config
from gateway.trajectory import PointToPoint, resume, septic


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


def test_resume_starts_at_rest_where_the_boom_is_and_joins_the_cycle_smoothly():
    traj = PointToPoint(load_config().trajectory)
    ramp, tau0, offset = 0.3, 2.0, 0.004

    def at(t):
        return resume(traj.at, tau0, offset, ramp, t)[0]

    start = at(0.0)
    assert start.angle_rad == pytest.approx(traj.at(tau0).angle_rad + offset)
    assert start.velocity_rad_s == start.accel_rad_s2 == start.jerk_rad_s3 == 0.0
    h = 1e-5
    for t in (0.05, 0.15, 0.29):  # the chain rule, against finite differences
        a, b, c = at(t - h), at(t), at(t + h)
        assert (c.angle_rad - a.angle_rad) / (2 * h) == pytest.approx(b.velocity_rad_s, abs=1e-7)
        assert (c.velocity_rad_s - a.velocity_rad_s) / (2 * h) == pytest.approx(
            b.accel_rad_s2, abs=1e-6)
        assert (c.accel_rad_s2 - a.accel_rad_s2) / (2 * h) == pytest.approx(
            b.jerk_rad_s3, abs=1e-5)
    before, after = at(ramp - 1e-9), at(ramp)
    for field in ("angle_rad", "velocity_rad_s", "accel_rad_s2", "jerk_rad_s3"):
        assert getattr(before, field) == pytest.approx(getattr(after, field), abs=1e-6)
    assert after == traj.at(tau0 + ramp / 2)  # then the cycle, half a ramp late
