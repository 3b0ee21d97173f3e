"""Plant model: equilibrium, physical limits, and the integrator against scipy."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_emulator.dynamics import Plant, dynamics, equilibrium, param_array
from plant_emulator.params import load_params


@pytest.fixture(scope="module")
def params():
    return load_params("default")


def test_default_preset_matches_the_engineering_notes(params):
    assert params.inertia_kg_m2 == pytest.approx(1.387, abs=1e-3)
    assert params.gravity_torque_nm == pytest.approx(23.5, abs=0.1)
    assert params.area_a_m2 == pytest.approx(4.909e-4, rel=1e-3)
    assert params.area_b_m2 == pytest.approx(3.369e-4, rel=1e-3)
    lo, hi = params.angle_limits_rad
    assert lo == 0.0 and hi == pytest.approx(1.93, abs=5e-3)
    truth = params.true_parameters()
    assert list(truth) == ["I", "f", "Bf", "d1n", "G0", "inv_beta", "d21n", "d22n"]
    assert truth["G0"] == pytest.approx(params.gravity_torque_nm)
    assert truth["inv_beta"] == pytest.approx(1e-9)


def test_equilibrium_holds_with_valve_closed(params):
    plant = Plant.at_rest(params)
    x0 = plant.x.copy()
    for _ in range(1000):
        plant.advance(0.0, 1e-3)
    assert abs(plant.angle_rad - x0[0]) < 1e-12
    assert abs(plant.pressure_a_pa - x0[2]) < 1e-3
    # Torque balance of eq. (1) at rest.
    x = equilibrium(params)
    assert dynamics(0.0, x, 0.0, param_array(params))[1] == pytest.approx(0.0, abs=1e-9)


def test_saturated_command_stops_at_end_stop_with_physical_pressures(params):
    plant = Plant.at_rest(params)
    lo, hi = params.angle_limits_rad
    ps, pr = params.supply.supply_pressure_pa, params.supply.tank_pressure_pa
    for u in (10.0, -10.0):
        for _ in range(3000):
            plant.advance(u, 1e-3)
            assert lo <= plant.angle_rad <= hi
            assert pr <= plant.pressure_a_pa <= ps and pr <= plant.pressure_b_pa <= ps
        assert plant.angle_rad == pytest.approx(hi if u > 0 else lo)
        assert plant.velocity_rad_s == 0.0


def test_realistic_preset_has_spool_lag_and_leakage():
    p = load_params("realistic")
    assert p.valve.spool_dynamics and p.cylinder.leakage_m3_s_pa > 0
    plant = Plant.at_rest(p)
    plant.advance(2.0, 2e-3)  # 2 ms is a fraction of the 80 Hz spool's rise time
    assert 0.0 < plant.x[4] < 1.0
    for _ in range(100):
        plant.advance(2.0, 1e-3)
    assert plant.x[4] == pytest.approx(2.0, rel=1e-3)


def _command(t):
    return 1.0 * np.sin(2 * np.pi * 0.25 * t) + 0.3 * np.sin(2 * np.pi * 1.1 * t)


def test_rk4_agrees_with_radau_over_10_s(params):
    """Held input every 20 ms for 10 s: angle within 1e-7 rad, pressures within 1 kPa."""
    hold = 0.02
    times = np.arange(0.0, 10.0 + 1e-9, hold)
    plant = Plant.at_rest(params)
    arr = param_array(params)
    x_ref = plant.x.copy()
    worst_angle = worst_pressure = 0.0
    angles = []
    for t0 in times[:-1]:
        u = float(_command(t0))
        plant.advance(u, hold)
        sol = solve_ivp(lambda t, x: dynamics(t, x, u, arr), (t0, t0 + hold), x_ref,
                        method="Radau", rtol=1e-10, atol=[1e-13, 1e-12, 1e-5, 1e-5, 1e-9, 1e-9])
        assert sol.success
        x_ref = sol.y[:, -1]
        angles.append(x_ref[0])
        worst_angle = max(worst_angle, abs(plant.x[0] - x_ref[0]))
        worst_pressure = max(worst_pressure, abs(plant.x[2] - x_ref[2]),
                             abs(plant.x[3] - x_ref[3]))
    assert np.ptp(angles) > 0.1  # the sequence really moves the boom
    assert worst_angle < 1e-7
    assert worst_pressure < 1e3
