"""Controller pieces: the valve map inverse, the estimator identity, the architecture."""

import ast
import pathlib
from dataclasses import replace

import numpy as np
import pytest

from hydraulic_hil_dbc.values import PARAMETER_NAMES
from gateway.actuator import Actuator, SpoolModel
from gateway.config import load_config
from gateway.controller import Diarc, StateEstimate, backstepping_law
from gateway.estimator import Estimator
from gateway.trajectory import Reference
from plant_emulator.dynamics import Plant
from plant_emulator.params import load_params

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_valve_map_inverse_round_trip():
    act = Actuator(load_config().actuator)
    kin = act.kinematics(0.8)
    for u in (-9.0, -2.5, -0.01, 0.0, 0.01, 3.0, 9.5):
        q_l = act.load_flow(u, 3.0e6, 2.0e6, kin.v1, kin.v2)
        assert act.command_for_flow(q_l, 3.0e6, 2.0e6, kin.v1, kin.v2) == pytest.approx(u, abs=1e-12)
    assert act.command_for_flow(1.0, 3.0e6, 2.0e6, kin.v1, kin.v2) == act.u_max  # saturates


def test_jacobian_matches_finite_difference_of_the_linkage():
    act = Actuator(load_config().actuator)
    h = 1e-6
    for q in (0.2, 0.9, 1.5):
        k = act.kinematics(q)
        dv1 = (act.kinematics(q + h).v1 - act.kinematics(q - h).v1) / (2 * h)
        assert dv1 == pytest.approx(act.s1 * k.jx, rel=1e-6)
        djx = (act.kinematics(q + h).jx - act.kinematics(q - h).jx) / (2 * h)
        assert djx == pytest.approx(k.djx, rel=1e-5)


def test_filtered_regression_holds_for_the_true_parameters():
    """Noise-free: tau_f - phi_f^T theta_true is tiny against tau_f itself (notes, sec. 3)."""
    cfg = load_config()
    params = load_params()
    theta_true = np.array(list(params.true_parameters().values()))
    est = Estimator(cfg.estimator, Actuator(cfg.actuator), cfg.loop.period_s)
    plant = Plant.at_rest(params)
    res1, res2, sig1, sig2 = [], [], [], []
    u_prev = 0.0  # the command held over the period that ends at each sample
    for k in range(3000):
        t = k * 1e-3
        u = 2.0 * np.sin(2 * np.pi * 0.5 * t) * min(1.0, t)
        x = plant.x
        est.update(x[0], x[1], x[2], x[3], u_prev)
        r1, r2 = est.residuals(theta_true)
        res1.append(r1)
        res2.append(r2)
        sig1.append(est.phi1[0] * theta_true[0])  # inertia torque, N m
        sig2.append(est.phi2[0] * theta_true[5])  # compressibility flow, m^2/s
        plant.advance(u, 1e-3)
        u_prev = u
    res1, res2 = np.abs(res1[200:]), np.abs(res2[200:])
    assert res1.max() < 0.01 * np.abs(sig1).max()
    assert res2.max() < 0.01 * np.abs(sig2).max()


def test_diarc_first_command_is_bumpless_at_rest():
    cfg = load_config()
    params = load_params()
    plant = Plant.at_rest(params)
    ctrl = Diarc(cfg, Actuator(cfg.actuator))
    x = StateEstimate(*plant.x[:2], *plant.x[2:4])
    out = ctrl.step(Reference(plant.x[0], 0.0, 0.0, 0.0), x)
    assert abs(out.command_v) < 1e-6
    assert ctrl.theta[3] == pytest.approx(params.disturbance.torque_nm, rel=1e-5)


def _imports(package):
    names = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
    return names


def test_gateway_and_plant_never_import_each_other():
    assert "plant_emulator" not in _imports("gateway")
    assert "gateway" not in _imports("plant_emulator")


def test_observer_has_no_velocity_bias_for_a_constant_model_error():
    from gateway.measurement import Measurement, StateObserver

    obs = StateObserver(40.0, 1e-3)
    q = v = 0.0
    true_accel = 1.0  # the model says 0: a 1 rad/s^2 model error
    for k in range(3000):
        est = obs.update(Measurement(k * 1e-3, q, None, 0.0, 0.0), 0.0)
        v_now = v
        q += v * 1e-3 + 0.5e-6 * true_accel
        v += 1e-3 * true_accel
    assert abs(est.velocity_rad_s - v_now) < 1e-9


def test_observer_velocity_noise_from_a_20_bit_encoder_is_small():
    from gateway.measurement import Measurement, StateObserver

    quantum = 2 * np.pi / 2**20
    obs = StateObserver(40.0, 1e-3)
    errors = []
    for k in range(4000):
        t = k * 1e-3
        q, v, a = 0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t)
        est = obs.update(Measurement(t, round(q / quantum) * quantum, None, 0.0, 0.0), a)
        errors.append(est.velocity_rad_s - v)
    # Well below the friction smoothing velocity (5e-3 rad/s).
    assert np.std(errors[500:]) < 5e-4
    # A sensed velocity is passed through unchanged.
    assert obs.update(Measurement(5.0, 0.1, 0.25, 0.0, 0.0), 0.0).velocity_rad_s == 0.25


@pytest.mark.parametrize("period_s", [1e-3, 1e-2])
def test_observer_with_the_models_friction_stays_at_rest_at_slow_loops(period_s):
    """A boom at rest, pressures noisy, velocity observed from a 20-bit encoder: the
    observer predicts with the law's model, whose smoothed friction is a damping rate
    ``f / (I eps)`` of 250 /s at 10 ms. The velocity estimate stays at rest; predicted
    with the explicit acceleration instead it swings across the friction band each
    sample (in closed loop the valve then chattered at +-10 V in the first second of a
    10 ms run)."""
    from gateway.controller import model_accel
    from gateway.measurement import Measurement, StateObserver

    cfg = load_config()
    cfg = replace(cfg, loop=replace(cfg.loop, period_s=period_s))
    ctrl = Diarc(cfg, Actuator(cfg.actuator))
    law = ctrl.law
    theta = np.array(cfg.estimator.theta_initial, dtype=float)
    q = round(0.17 / (2 * np.pi / 2**20)) * (2 * np.pi / 2**20)
    law.tare_static_load(StateEstimate(q, 0.0, 3.0e6, 1.0e6), theta)  # balance at rest
    rng = np.random.default_rng(0)

    def velocities(exact: bool) -> np.ndarray:
        obs = StateObserver(min(40.0, 0.1 / period_s), period_s)
        accel, out = 0.0, []
        for k in range(int(1.0 / period_s)):
            p1, p2 = 3.0e6 + rng.normal(0, 1e4), 1.0e6 + rng.normal(0, 1e4)
            x = obs.update(Measurement(k * period_s, q, None, p1, p2), accel)
            if exact:
                accel = law.model_accel(x, theta)
            else:
                kin = law.act.kinematics(q)
                accel = model_accel(kin.jx, np.cos(q), p1 * law.act.s1 - p2 * law.act.s2,
                                    np.tanh(x.velocity_rad_s / law.eps), x.velocity_rad_s,
                                    theta)
            out.append(x.velocity_rad_s)
        return np.abs(np.array(out))

    assert velocities(exact=True).max() < 0.25 * law.eps
    if period_s == 1e-2:
        # a limit cycle across the friction smoothing band (eps = 0.02 rad/s)
        assert np.median(velocities(exact=False)[50:]) > 0.5 * law.eps


def test_compiled_control_law_equals_its_plain_python():
    """The law runs compiled; its source run as plain Python gives the same numbers."""
    cfg = load_config()
    ctrl = Diarc(cfg, Actuator(cfg.actuator))
    law, act = ctrl.law, ctrl.law.act
    rng = np.random.default_rng(3)
    theta = np.array(cfg.estimator.theta_initial, dtype=float)
    for _ in range(200):
        args = (act.constants, law._gains, *rng.uniform(-1, 1, 4) + (0.8, 0, 0, 0),
                0.8 + 0.3 * rng.uniform(-1, 1), 0.2 * rng.uniform(-1, 1),
                *rng.uniform(0.5e6, 8e6, 2), theta * rng.uniform(0.5, 1.5, len(theta)),
                rng.uniform(-5, 5), rng.uniform(-1e-5, 1e-5), 10e6)
        psi_c, psi_p = np.zeros(len(theta)), np.zeros(len(theta))
        fast = backstepping_law(*args, psi_c)
        plain = backstepping_law.py_func(*args, psi_p)
        np.testing.assert_allclose(fast, plain, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(psi_c, psi_p, rtol=1e-12)
        assert -act.u_max <= fast[0] <= act.u_max


def test_compiled_estimator_step_equals_the_numpy_statement():
    cfg = load_config()
    act = Actuator(cfg.actuator)
    fast = Estimator(cfg.estimator, act, cfg.loop.period_s, compiled=True)
    plain = Estimator(cfg.estimator, act, cfg.loop.period_s, compiled=False)
    params = load_params()
    plant = Plant.at_rest(params)
    for k in range(3500):
        if k == 2700:  # a 10 N m load step, after the detector's 2 s warm-up: the
            # change detector's path runs in both
            plant.set_params(replace(params, disturbance=replace(params.disturbance,
                                                                 torque_nm=15.0)))
        u = 3.0 * np.sin(2 * np.pi * 0.7 * k * 1e-3)
        x = plant.x
        a = fast.update(x[0], x[1], x[2], x[3], u).copy()
        b = plain.update(x[0], x[1], x[2], x[3], u)
        plant.advance(u, 1e-3)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(fast.p1, plain.p1, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(fast.p2, plain.p2, rtol=1e-12)
    assert not np.allclose(a, np.array(cfg.estimator.theta_initial))  # it did adapt
    assert fast.changes == plain.changes >= 1  # the step was seen, by both


def test_spool_model_matches_the_plant_spool_and_compensation_speeds_it_up():
    """The controller's sampled spool model (exact under a held command) against the
    emulator's 80 Hz spool integrated by RK4; and with compensation at 200 Hz the
    modelled spool reaches 90 % of a step wanted in under half the bare spool's time."""
    cfg = load_config("realistic")
    act = Actuator(cfg.actuator)
    params = load_params("realistic")
    plant = Plant.at_rest(params)
    bare = SpoolModel(replace(cfg.valve, compensation_hz=0.0), 1e-3, act.u_max)
    rng = np.random.default_rng(1)
    for _ in range(300):
        u = float(rng.uniform(-4, 4))
        start, end = bare.advance(u)
        assert start == pytest.approx(float(plant.x[4]), abs=1e-6)
        plant.advance(u, 1e-3)
        assert end == pytest.approx(float(plant.x[4]), abs=1e-6)

    def rise_samples(model: SpoolModel) -> int:
        model.settle(0.0)
        for k in range(200):
            model.advance(model.command(1.0))
            if model.position_v >= 0.9:
                return k + 1
        return 200

    fast = SpoolModel(cfg.valve, 1e-3, act.u_max)
    assert fast.command(1.0) > 1.0  # the command leads the spool
    assert 2 * rise_samples(fast) <= rise_samples(bare)
    instant = SpoolModel(load_config().valve, 1e-3, act.u_max)
    assert instant.command(1.5) == 1.5 and instant.advance(1.5) == (1.5, 1.5)


def _simulate(cfg_name: str, plant_name: str, sensing: str = "ideal", **plant_kw):
    from gateway.simulate import simulate
    from plant_emulator.sensors import make_plant

    return simulate(load_config(cfg_name), "diarc", make_plant(sensing, 0, plant_name, **plant_kw),
                    20.0, sensing)


@pytest.mark.slow
def test_diarc_holds_the_realistic_plant_when_it_knows_its_valve():
    """80 Hz spool and leakage: the realistic preset's valve model and compensation."""
    tr = _simulate("realistic", "realistic").tracking()
    assert tr["max_abs_error_rad"] <= 1e-4
    assert tr["command_at_limit_share_after_startup"] < 0.01


@pytest.mark.slow
def test_an_unknown_payload_is_estimated():
    """Tip mass 0.5 -> 1.58 kg, not told: I and G0 within 5 % at 20 s, error <= 1e-4 rad."""
    res = _simulate("default", "default", overrides={"boom.tip_mass_kg": 1.58})
    assert res.tracking()["max_abs_error_rad"] <= 1e-4
    for name in ("I", "G0"):
        i = PARAMETER_NAMES.index(name)
        assert res.trace.theta[-1, i] == pytest.approx(res.true_theta[name], rel=0.05)


@pytest.mark.slow
def test_a_payload_set_down_at_the_top_is_learnt_again_without_chatter():
    """The realistic machine carrying 1.58 kg from the start, set down at 14 s near the
    top (where its gravity torque is about nil, so nothing shows it until the boom moves
    down): max |e| <= 1.5e-4 rad, no command at +-10 V after start-up, the change seen
    on the way down, G0 and I within 10 % of the truth without the payload at 20 s.
    (Before per-parameter forgetting: I fell to a fifth of its truth, 1.4e-2 rad, a
    limit cycle at +-10 V.)"""
    res = _simulate("realistic", "realistic", "realistic", scenario=["payload@0-14,value=1.58"])
    tr = res.tracking()
    assert tr["max_abs_error_rad"] <= 1.5e-4
    assert tr["command_at_limit_share_after_startup"] == 0.0
    assert any(t > 14.0 for t in res.changes_at_s)
    for name in ("I", "G0"):
        i = PARAMETER_NAMES.index(name)
        assert res.trace.theta[-1, i] == pytest.approx(res.true_theta[name], rel=0.10)


def test_per_parameter_forgetting_keeps_the_payload_one_parameter():
    """One rate for all is the plain forgetting ``exp(-l T)``; with rates per parameter,
    a payload at the arm (``delta theta1 = m [a^2, 0, 0, 0, g a]``) is forgotten at
    ``G0``'s rate and dropped by a change, and the information on the boom's own
    ``I - (a/g) G0`` at its own rate and kept by a change."""
    from gateway.estimator import STANDARD_GRAVITY_M_S2 as G, forgetting_matrices

    t = 1e-3
    b, change, c_w = forgetting_matrices([2.0] * 5, 0.8, t)
    np.testing.assert_allclose(b, np.exp(-t) * np.eye(5), rtol=1e-12)  # B = sqrt(e^-lT)
    np.testing.assert_allclose(c_w, np.exp(-2.0 * t) * np.eye(5), rtol=1e-12)
    rates = [0.3, 0.1, 0.1, 1.0, 4.0]
    b, change, c_w = forgetting_matrices(rates, 0.8, t)
    payload = np.array([0.8 ** 2, 0.0, 0.0, 0.0, G * 0.8])
    np.testing.assert_allclose(b @ payload, np.exp(-4.0 * t / 2) * payload, rtol=1e-12)
    np.testing.assert_allclose(change @ payload, 0.0, atol=1e-15)
    boom = np.array([1.0, 0.0, 0.0, 0.0, -0.8 / G])  # the functional I - (a/g) G0
    np.testing.assert_allclose(b.T @ boom, np.exp(-0.3 * t / 2) * boom, rtol=1e-12)
    np.testing.assert_allclose(change.T @ boom, np.exp(-0.3 * t / 2) * boom, rtol=1e-12)
    np.testing.assert_allclose(c_w, (b @ b).T)
    b0, _, _ = forgetting_matrices(rates, 0.0, t)  # no arm: diagonal
    np.testing.assert_allclose(b0, np.diag(np.exp(-np.array(rates) * t / 2)), rtol=1e-12)


@pytest.mark.slow
def test_a_load_step_mid_move_is_followed_without_bounds_or_chatter(tmp_path):
    """d1 5 -> 15 N m at 7 s: max |e| <= 1e-3 rad, back below 1e-4 within 1 s, no
    estimate at a bound, no command at +-10 V."""
    scenario = tmp_path / "step.toml"
    scenario.write_text('[[fault]]\nkind = "load_torque"\nstart_s = 7.0\nvalue = 15.0\n')
    res = _simulate("default", "default", scenario=str(scenario))
    cfg = load_config()
    t, e = res.trace.t_s, np.abs(res.error_rad)
    after = t >= 7.0
    assert e[after].max() <= 1e-3
    assert t[after & (e > 1e-4)].max() <= 8.0
    th = res.trace.theta[after]
    lo, hi = np.array(cfg.estimator.theta_min), np.array(cfg.estimator.theta_max)
    assert ((th > lo) & (th < hi)).all()
    assert not (np.abs(res.trace.command_v) >= 9.99).any()
    assert res.trace.theta[-1, PARAMETER_NAMES.index("d1n")] == pytest.approx(15.0, rel=0.05)


def test_the_gains_follow_the_loop_period_by_the_documented_rule():
    from gateway.config import (DC_STEP_WEIGHT, FILTER_PERIODS, FRICTION_SMOOTHING_RATE,
                                OBSERVER_RATE_FRACTION, PERIOD_EXPONENTS, PERIOD_KNEE, tuning)

    cfg = load_config()
    g = cfg.diarc
    for period in (0.0005, 0.001, 0.002):  # up to the knee: the tuned gains
        t = tuning(cfg, period)
        assert (t.k1, t.kf1, t.kq1, t.gamma_dc1, t.gamma_dc2) == (
            g.k1, g.kf1, g.kq1, g.gamma_dc1, g.gamma_dc2)
        assert t.observer_hz == cfg.observer.bandwidth_hz
        assert t.friction_smoothing_rad_s == cfg.actuator.friction_smoothing_rad_s
        assert t.dc_step_weight == 0.0  # forward Euler: the 1 ms law as tuned
    t = tuning(cfg, 0.01)
    assert t.dc_step_weight == DC_STEP_WEIGHT
    r = PERIOD_KNEE * cfg.loop.tuned_period_s / 0.01
    assert t.k1 == pytest.approx(g.k1 * r ** PERIOD_EXPONENTS["k1"])
    assert t.k1 > g.k1  # the position gain rises as the inner loops slow
    assert t.kf1 == pytest.approx(g.kf1 * r ** PERIOD_EXPONENTS["kf1"])
    assert t.kq1 == pytest.approx(g.kq1 * r ** PERIOD_EXPONENTS["kq1"])
    assert t.gamma_dc1 == pytest.approx(g.gamma_dc1 * r ** PERIOD_EXPONENTS["gamma_dc1"])
    assert t.gamma_dc2 == pytest.approx(g.gamma_dc2 * r ** PERIOD_EXPONENTS["gamma_dc2"])
    assert t.observer_hz == pytest.approx(OBSERVER_RATE_FRACTION / 0.01)
    assert t.friction_smoothing_rad_s == pytest.approx(FRICTION_SMOOTHING_RATE * 0.01)
    est = Estimator(cfg.estimator, Actuator(cfg.actuator), 0.01)
    assert est.k == pytest.approx(FILTER_PERIODS * 0.01)


@pytest.mark.parametrize("period_s", [0.001, 0.005, 0.01])
def test_fast_compensation_steps_by_its_weight(period_s):
    """The command of sample k uses dc_k = dc_k-1 + T gamma ((1 - w) z_k-1 + w z_k): w = 0
    (forward Euler) up to the knee, the trapezoidal rule past it; samples lost on the bus
    add whole forward steps."""
    from gateway.config import tuning

    cfg = load_config()
    cfg = replace(cfg, loop=replace(cfg.loop, period_s=period_s),  # bounds out of reach
                  diarc=replace(cfg.diarc, dc1_max_nm=1e9, dc2_max_m2_s=1e9))
    ctrl = Diarc(cfg, Actuator(cfg.actuator))
    w = tuning(cfg).dc_step_weight
    assert w == (0.0 if period_s <= 0.002 else 0.5)
    t = period_s
    g1, g2 = ctrl.gamma_dc1 * t, ctrl.gamma_dc2 * t
    rng = np.random.default_rng(5)
    used = prev = None
    for k in range(40):
        ref = Reference(0.8, 0.1, 0.0, 0.0)
        x = StateEstimate(0.8 + 1e-4 * rng.standard_normal(), 0.1 + 0.01 * rng.standard_normal(),
                          3.0e6 + 1e4 * rng.standard_normal(), 2.0e6 + 1e4 * rng.standard_normal())
        periods = 2 if k == 20 else 1
        state = (ctrl.dc1, ctrl.dc2)
        out = ctrl.step(ref, x, periods)
        used = ctrl.law.dc_used
        assert used[0] == pytest.approx(state[0] + w * g1 * out.z2_rad_s, rel=1e-12, abs=1e-300)
        assert used[1] == pytest.approx(state[1] + w * g2 * out.z3_n, rel=1e-12, abs=1e-300)
        if prev is not None and k != 21:  # the trapezoidal rule between the commands
            assert used[1] - prev[0] == pytest.approx(
                g2 * ((1 - w) * prev[1] + w * out.z3_n), rel=1e-9, abs=1e-20)
        assert ctrl.dc2 == pytest.approx(state[1] + periods * g2 * out.z3_n, rel=1e-12)
        prev = (used[1], out.z3_n)


@pytest.mark.slow
@pytest.mark.parametrize("period_s, limit_rad", [(0.002, 1e-4), (0.005, 5e-4), (0.01, 1e-3)])
def test_slower_loops_hold_the_benchmark(period_s, limit_rad):
    """Default plant, realistic sensing, seed 0, 20 s, at a 2, 5 and 10 ms loop."""
    from gateway.simulate import simulate
    from plant_emulator.sensors import make_plant

    cfg = load_config()
    cfg = replace(cfg, loop=replace(cfg.loop, period_s=period_s))
    res = simulate(cfg, "diarc", make_plant("realistic", 0), 20.0, "realistic")
    tr = res.tracking()
    assert tr["max_abs_error_rad"] <= limit_rad
    assert tr["command_at_limit_share_after_startup"] == 0.0
