"""The industrial baseline (gateway.pid): its tuning rule, its anti-windup, and the closed
loop through the same cycle, simulate and command line as DIARC and DARC."""

import math

import numpy as np
import pytest

from gateway.actuator import Actuator
from gateway.config import CONTROLLERS, load_config
from gateway.controller import StateEstimate
from gateway.cycle import ControlCycle, controller_class
from gateway.pid import (CROSSOVER_SHARES, Pid, column_frequency_rad_s, pid_gains)
from gateway.simulate import DEFAULT_PLANT, load_plant_factory, make_plant, simulate
from gateway.trajectory import Reference


def test_the_registry_names_every_controller_and_builds_each():
    cfg = load_config("default")
    assert set(CONTROLLERS) == {"diarc", "darc", "pid"}
    for name in CONTROLLERS:
        ctrl = controller_class(name)(cfg, Actuator(cfg.actuator))
        assert ctrl.name == name and ctrl.theta.shape == (8,)


def test_gains_follow_the_rule_from_the_told_model():
    cfg = load_config("default")
    g = pid_gains(cfg)
    act, theta = Actuator(cfg.actuator), np.asarray(cfg.estimator.theta_initial)
    wh = min(column_frequency_rad_s(act, theta, q) for q in
             np.linspace(cfg.safety.angle_min_rad, cfg.safety.angle_max_rad, 41))
    # the default valve is instant and 1 ms fast: the oil column sets the crossover
    assert g.limited_by == "column" and g.kp_1_s == pytest.approx(CROSSOVER_SHARES[0] * wh)
    assert g.ki_1_s2 == pytest.approx(g.kp_1_s ** 2 / 4)
    # the column's frequency by hand at one angle: Jx sqrt(f1 / ((1/beta) I))
    k = act.kinematics(0.5)
    f1 = act.s1 ** 2 / k.v1 + act.s2 ** 2 / k.v2
    assert column_frequency_rad_s(act, theta, 0.5) == pytest.approx(
        k.jx * math.sqrt(f1 / (theta[5] * theta[0])))
    # a 10 ms loop, or an 80 Hz valve, takes the crossover down
    slow = load_config("realistic")
    slow = type(slow)(**{**slow.__dict__, "loop": type(slow.loop)(
        **{**slow.loop.__dict__, "period_s": 0.01})})
    g10 = pid_gains(slow)
    assert g10.limited_by == "period" and g10.kp_1_s == pytest.approx(CROSSOVER_SHARES[2] / 0.01)


def test_the_integrator_holds_while_the_command_is_at_its_limit():
    cfg = load_config("default")
    ctrl = Pid(cfg, Actuator(cfg.actuator))
    x = StateEstimate(0.3, 0.0, 5e6, 4e6)
    ctrl.step(Reference(0.3, 0.0, 0.0, 0.0), x)  # the tare
    far = Reference(1.5, 0.0, 0.0, 0.0)  # 1.2 rad off: the command saturates
    outs = [ctrl.step(far, x) for _ in range(50)]
    assert all(abs(o.command_v) == pytest.approx(cfg.safety.command_limit_v) for o in outs)
    assert ctrl._integral == 0.0
    near = Reference(0.3005, 0.0, 0.0, 0.0)  # a small error: it integrates, bounded
    for _ in range(20_000):
        ctrl.step(near, x)
    assert 0.0 < ctrl._integral <= ctrl._integral_max


def test_it_tracks_the_benchmark_in_simulated_time():
    cfg = load_config("default")
    plant = make_plant(load_plant_factory(DEFAULT_PLANT), "ideal", 0, None)
    run = simulate(cfg, "pid", plant, 8.0, "ideal")
    tr = run.summary()["tracking"]
    # a tenth of a degree on the benchmark's first moves; never at the command's limit
    assert tr["max_abs_error_rad"] < 2e-3 and tr["command_at_limit_share"] == 0.0
    assert run.summary()["controller"] == "pid"


def test_the_cycle_runs_it_on_the_python_path():
    from gateway.kernel import unavailable  # the compiled kernel serves DIARC alone

    cfg = load_config("default")
    cycle = ControlCycle(cfg, "pid")
    assert isinstance(cycle.controller, Pid)
    codec = type("Codec", (), {"_cmd_packed": object()})()
    assert unavailable(cycle, codec) == "controller pid"


def test_gateway_simulate_controller_pid(capsys):
    from gateway.cli import main

    assert main(["simulate", "--controller", "pid,diarc", "--duration", "2"]) == 0
    out = capsys.readouterr().out
    assert "pid    ideal     max |e|" in out and "diarc  ideal     max |e|" in out
