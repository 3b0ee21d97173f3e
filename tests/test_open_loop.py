"""``plant-emulator open-loop``: the plant alone on a command file."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from plant_emulator.cli import read_command_csv, run_open_loop
from plant_emulator.dynamics import Plant, equilibrium
from plant_emulator.params import load_params


def test_cli_writes_state_at_every_input_row(tmp_path):
    t = np.arange(0.0, 2.0, 0.01)
    u = np.where(t < 1.0, 1.5, -1.5)
    src = tmp_path / "u.csv"
    src.write_text("t,u\n" + "".join(f"{a:.3f},{b}\n" for a, b in zip(t, u)))
    out = tmp_path / "states.csv"
    r = subprocess.run([sys.executable, "-m", "plant_emulator", "open-loop", "--input", str(src),
                        "--output", str(out)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    with open(out) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "angle_rad", "velocity_rad_s", "p1_pa", "p2_pa"]
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (len(t), 5)
    np.testing.assert_allclose(data[:, 0], t, atol=1e-9)
    x0 = equilibrium(load_params())
    np.testing.assert_allclose(data[0, 1:], x0[:4], rtol=1e-9)  # first row: initial state
    assert data[0, 1] == pytest.approx(0.17) and data[0, 2] == 0.0
    # Positive command lifts the boom, negative lowers it.
    assert data[100, 1] > data[0, 1] + 0.05
    assert data[-1, 1] < data[100, 1] - 0.05


def test_command_held_until_next_row(tmp_path):
    params = load_params()
    src = tmp_path / "u.csv"
    src.write_text("t,u\n0,2\n0.25,0\n0.5,0\n")
    t, u = read_command_csv(src)
    states = run_open_loop(Plant.at_rest(params), t, u)
    ref = Plant.at_rest(params)
    ref.advance(2.0, 0.25)
    np.testing.assert_allclose(states[1, 1:], ref.x[:4], rtol=1e-12)
