"""The paper's comparison, reproduced in simulated time (20 s runs, seeded)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gateway.config import load_config
from gateway.simulate import load_plant_factory, simulate

PAPER_DIARC_MAX_ERROR_RAD = 7.11e-5
KEY = ["I", "f", "Bf", "G0", "inv_beta"]


@pytest.fixture(scope="module")
def runs():
    cfg = load_config()
    factory = load_plant_factory("plant_emulator.sensors:make_plant")
    out = {}
    for controller, sensing in [("diarc", "ideal"), ("darc", "ideal"), ("diarc", "realistic")]:
        out[controller, sensing] = simulate(cfg, controller, factory(sensing=sensing, seed=0),
                                            20.0, sensing).summary()
    return out


def _rel_errors(summary, which):
    par = summary["parameters"]
    return {n: abs(e - t) / abs(t)
            for n, t, e in zip(par["names"], par["true"], par[which]) if n in KEY}


def test_diarc_ideal_beats_the_paper_figure(runs):
    assert runs["diarc", "ideal"]["tracking"]["max_abs_error_rad"] <= PAPER_DIARC_MAX_ERROR_RAD


def test_diarc_ideal_estimates_within_2_percent_at_15_s(runs):
    errors = _rel_errors(runs["diarc", "ideal"], "estimate_at_15s")
    assert max(errors.values()) <= 0.02, errors


def test_diarc_beats_darc_on_the_same_run(runs):
    diarc = runs["diarc", "ideal"]["tracking"]["max_abs_error_rad"]
    darc = runs["darc", "ideal"]["tracking"]["max_abs_error_rad"]
    assert diarc < darc
    # DARC adapts from tracking errors: its estimates need not reach the truth.
    assert max(_rel_errors(runs["darc", "ideal"], "estimate_final").values()) > 0.1


def test_diarc_realistic_sensing(runs):
    s = runs["diarc", "realistic"]
    assert s["tracking"]["max_abs_error_rad"] <= 5e-4
    errors = _rel_errors(s, "estimate_final")
    assert max(errors.values()) <= 0.10, errors


def test_realistic_noise_is_seeded_and_reproducible():
    cfg = load_config()
    factory = load_plant_factory("plant_emulator.sensors:make_plant")
    a = simulate(cfg, "diarc", factory(sensing="realistic", seed=3), 0.5, "realistic")
    b = simulate(cfg, "diarc", factory(sensing="realistic", seed=3), 0.5, "realistic")
    c = simulate(cfg, "diarc", factory(sensing="realistic", seed=4), 0.5, "realistic")
    np.testing.assert_array_equal(a.trace.command_v, b.trace.command_v)
    assert not np.array_equal(a.trace.command_v, c.trace.command_v)


def test_simulate_cli_writes_json_and_plot(tmp_path):
    js, png = tmp_path / "out" / "r.json", tmp_path / "out" / "r.png"
    js.parent.mkdir()  # an output's folder must exist (a typo is refused, not created)
    r = subprocess.run([sys.executable, "-m", "gateway", "simulate", "--controller", "diarc,darc",
                        "--sensing", "ideal", "--duration", "2", "--seed", "0", "--json", str(js),
                        "--plot", str(png)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(js.read_text())
    assert [d["controller"] for d in doc] == ["diarc", "darc"]
    for d in doc:
        assert set(d) >= {"controller", "sensing", "duration_s", "tracking", "parameters",
                          "wall_time_s"}
        assert set(d["tracking"]) >= {"max_abs_error_rad", "rms_error_rad"}
        assert set(d["parameters"]) >= {"names", "true", "estimate_at_15s", "estimate_final"}
        assert d["parameters"]["names"] == ["I", "f", "Bf", "d1n", "G0", "inv_beta", "d21n",
                                            "d22n"]
        assert set(d["tracking"]) >= {"max_abs_error_after_startup_rad", "time_of_max_error_s",
                                      "command_at_limit_share", "command_step_std_v"}
        assert d["parameters"]["true"][0] == pytest.approx(1.3867, abs=1e-4)
        assert d["parameters"]["estimate_at_15s"] is None  # a 2 s run has no 15 s sample
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert "diarc" in r.stdout and "darc" in r.stdout
