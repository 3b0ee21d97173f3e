"""The loop's design from its period and its valve (issue 30): the realistic preset at
the periods a bus needs, with the spool compensation and the gains derived, not hand-set."""

import numpy as np
import pytest

from gateway.config import (COMPENSATION_RATE_FRACTION, PERIOD_KNEE, VALVE_LAG_WEIGHT,
                            config_document, config_from_dict, load_config, loop_delay_s,
                            tuning, valve_lag_s)
from gateway.simulate import load_plant_factory, simulate


def realistic(period_s: float, **valve) -> "object":
    data, _ = config_document("realistic")
    data["loop"]["period_s"] = period_s
    data["valve"].update(valve)
    return config_from_dict(data)


@pytest.mark.parametrize("period_s, hz", [(0.001, 400.0), (0.002, 200.0), (0.005, 0.0),
                                          (0.01, 0.0)])
def test_auto_compensation_follows_the_period(period_s, hz):
    """A fraction of the loop rate where faster than the spool (80 Hz), else none: the
    config check (below half the rate) never refuses it."""
    cfg = realistic(period_s)
    assert cfg.valve.compensation_hz == pytest.approx(hz)
    assert cfg.valve.compensation_hz <= COMPENSATION_RATE_FRACTION / period_s + 1e-9


def test_the_gains_follow_the_delay_of_hold_and_valve():
    """r = PERIOD_KNEE T0 / (2 delay), delay = T/2 + VALVE_LAG_WEIGHT x the shaped spool's
    lag; an instant valve keeps the period's rule, the tuned gains hold at 1 ms."""
    default = load_config()
    assert valve_lag_s(default.valve) == 0.0
    assert loop_delay_s(default, 0.004) == pytest.approx(0.002)
    cfg = realistic(0.002)
    lag = 2.0 / (2.0 * np.pi * 200.0)  # critically damped, compensated to 200 Hz
    assert valve_lag_s(cfg.valve) == pytest.approx(lag)
    delay = 0.001 + VALVE_LAG_WEIGHT * lag
    r = PERIOD_KNEE * cfg.loop.tuned_period_s / (2.0 * delay)
    t = tuning(cfg)
    assert t.kq1 == pytest.approx(cfg.diarc.kq1 * r ** 0.7)
    assert t.dc_step_weight > 0.0
    one = tuning(realistic(0.001))
    assert (one.kf1, one.kq1, one.dc_step_weight) == (cfg.diarc.kf1, cfg.diarc.kq1, 0.0)
    bare = realistic(0.002, compensation_hz=0.0)  # the bare spool: 2 zeta / wn
    assert valve_lag_s(bare.valve) == pytest.approx(2 * 0.7 / (2 * np.pi * 80.0))
    assert tuning(bare).kq1 < t.kq1


@pytest.mark.slow
@pytest.mark.parametrize("period_s, bound", [(0.002, 2.5e-4), (0.005, 7e-4)])
def test_realistic_preset_holds_at_slower_periods(period_s, bound):
    """No limit cycle at 2 and 5 ms (the 1 ms gains and a 200 Hz compensation rang at
    60-70 Hz, 2.7e-3 rad at 2 ms, with the command at its limit)."""
    cfg = realistic(period_s)
    plant = load_plant_factory("plant_emulator.sensors:make_plant")(
        sensing="realistic", seed=0, params="realistic")
    t = simulate(cfg, "diarc", plant, 20.0, "realistic").tracking()
    assert t["command_at_limit_share"] == 0.0
    assert t["max_abs_error_rad"] < bound
    assert t["command_step_std_v"] < 1.5  # no ringing of the force loop
