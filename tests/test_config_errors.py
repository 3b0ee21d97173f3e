"""Bad configuration and input files: one-line errors naming the problem, exit code 2."""

import subprocess
import sys
import tomllib

import pytest

from gateway.config import ConfigError as GatewayConfigError, PRESET_DIR as GW_PRESETS, \
    config_from_dict
from plant_emulator.params import ConfigError, PRESET_DIR, params_from_dict


def _plant_doc():
    with open(PRESET_DIR / "default.toml", "rb") as fh:
        return tomllib.load(fh)


def _gateway_doc():
    with open(GW_PRESETS / "default.toml", "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["cylinder"].pop("dead_volume_a_m3"), "missing key 'dead_volume_a_m3'"),
    (lambda d: d["cylinder"].update(colour="red"), "unknown key 'colour'"),
    (lambda d: d["cylinder"].update(dead_volume_a_m3=-1e-4), "dead_volume_a_m3 must be > 0"),
    (lambda d: d["supply"].update(supply_pressure_pa=1e5),
     "supply_pressure_pa must exceed tank_pressure_pa"),
    (lambda d: d["valve"].update(spool_dynamics=1), "spool_dynamics must be true or false"),
    (lambda d: d["boom"].update(mass_kg="heavy"), "mass_kg must be a number"),
    (lambda d: d.pop("friction"), "missing section [friction]"),
    (lambda d: d["initial"].update(angle_rad=3.0), "angle_rad must lie between the end stops"),
    (lambda d: d["linkage"].update(stroke_m=0.155), "stroke_m exceeds what the linkage"),
    (lambda d: d["linkage"].update(stroke_m=0.14166), "within 0.05 rad of its dead point"),
    (lambda d: d["linkage"].update(phi0_rad=0.0), "phi0_rad must lie in"),
    (lambda d: d["boom"].update(tip_mass_kg=50.0), "no static equilibrium"),
])
def test_plant_params_errors_name_the_key(edit, message):
    doc = _plant_doc()
    edit(doc)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        params_from_dict(doc, "p.toml")
        from plant_emulator.dynamics import equilibrium

        equilibrium(params_from_dict(doc, "p.toml"))


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["diarc"].pop("k1"), "missing key 'k1'"),
    (lambda d: d["estimator"].update(gamma1=[1.0, 2.0]), "gamma1 must be a list of 5"),
    (lambda d: d["diarc"].update(kq1=-5.0), "kq1 must be > 0"),
    (lambda d: d["estimator"].update(theta_initial=[30.0, 5, 1, 0, 23.5, 6.7e-10, 0, 0]),
     r"theta_initial\[0\] \(I\) must lie within its bounds"),
    (lambda d: d.update(extra={}), "unknown section"),
    (lambda d: d["supervision"].pop("give_up_s"), r"\[supervision\]: missing key 'give_up_s'"),
    (lambda d: d["supervision"].update(angle_max_rad=1.0), "trajectory must lie inside"),
    (lambda d: d["supervision"].update(supply_min_fraction=0.9), "supply_min_fraction <"),
    (lambda d: d["supervision"].update(valve_tolerance_v=0.0), "valve_tolerance_v must be > 0"),
    (lambda d: d["valve"].update(order=3), r"\[valve\] order must be 0 \(instant\), 1 or 2"),
    (lambda d: d["valve"].update(order=2, bandwidth_hz=0.0), "bandwidth_hz must be > 0"),
    (lambda d: d["valve"].update(order=2, bandwidth_hz=80.0, damping=0.7, compensation_hz=40.0),
     "compensation_hz must be 0 \\(none\\) or at least bandwidth_hz"),
    (lambda d: d["valve"].update(order=2, bandwidth_hz=80.0, damping=0.7, compensation_hz=600.0),
     "compensation_hz must be below half the loop rate"),
    (lambda d: d["estimator"].update(change_ratio=-1.0), "change_ratio must be >= 0"),
])
def test_gateway_config_errors_name_the_key(edit, message):
    doc = _gateway_doc()
    edit(doc)
    with pytest.raises(GatewayConfigError, match=message):
        config_from_dict(doc, "g.toml")


def _run(*args):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=120)


def test_open_loop_bad_params_file_exits_2_with_one_line(tmp_path):
    doc = (PRESET_DIR / "default.toml").read_text().replace(
        "dead_volume_b_m3 = 1.0e-4", "dead_volume_b_m3 = -1.0e-4")
    bad = tmp_path / "bad.toml"
    bad.write_text(doc)
    csv = tmp_path / "u.csv"
    csv.write_text("t,u\n0,0\n0.1,0\n")
    r = _run("plant_emulator", "open-loop", "--input", str(csv), "--output",
             str(tmp_path / "o.csv"), "--params", str(bad))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "dead_volume_b_m3 must be > 0" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("content, message", [
    ("t,u\n0,0\n0.1,abc\n", ":3: not a number"),
    ("time,volts\n0,0\n", ":1: header must be 't,u'"),
    ("t,u\n0.5,0\n", "first row must be at t = 0"),
    ("t,u\n0,0\n0.2,1\n0.1,1\n", ":4: t must increase"),
    ("t,u\n0,0,7\n", ":2: expected 2 columns"),
    (b"t,u\n0,\xff\xfe\n", "not a text file"),
    ("t,u\n0,\"" + "1" * 200_000 + "\n", "malformed CSV"),
])
def test_open_loop_malformed_csv_exits_2_naming_the_line(tmp_path, content, message):
    csv = tmp_path / "u.csv"
    if isinstance(content, bytes):
        csv.write_bytes(content)
    else:
        csv.write_text(content)
    r = _run("plant_emulator", "open-loop", "--input", str(csv), "--output",
             str(tmp_path / "o.csv"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: ") and message in r.stderr
    assert "Traceback" not in r.stderr


def test_debug_flag_shows_the_traceback(tmp_path):
    csv = tmp_path / "u.csv"
    csv.write_text("t,u\n0,x\n")
    r = _run("plant_emulator", "--debug", "open-loop", "--input", str(csv), "--output",
             str(tmp_path / "o.csv"))
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_gateway_bad_config_exits_2(tmp_path):
    doc = (GW_PRESETS / "default.toml").read_text().replace("kq1 = 400.0", "kq1 = -1.0")
    bad = tmp_path / "g.toml"
    bad.write_text(doc)
    r = _run("gateway", "simulate", "--config", str(bad), "--duration", "0.1")
    assert r.returncode == 2 and "kq1 must be > 0" in r.stderr and "Traceback" not in r.stderr
    r = _run("gateway", "simulate", "--controller", "pid", "--duration", "0.1")
    assert r.returncode == 2 and "unknown controller 'pid'" in r.stderr
    r = _run("gateway", "simulate", "--sensing", "psychic", "--duration", "0.1")
    assert r.returncode == 2 and "unknown sensing model 'psychic'" in r.stderr


@pytest.mark.parametrize("args, message", [
    (["--duration", "inf"], "duration must be finite"),
    (["--duration", "0.0001"], "at least one period"),
    (["--controller", ","], "names no controller"),
    (["--plant", "math:pi"], "is not a callable factory"),
    (["--plant", "math:sqrt"], "cannot be called as factory"),
    (["--plant", ".foo:bar"], "cannot load plant"),
    (["--plant", "nosuchmodule:make"], "cannot load plant"),
    (["--plant", "nocolon"], "module:factory"),
])
def test_gateway_simulate_bad_arguments_exit_2(args, message):
    r = _run("gateway", "simulate", *args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("cmd", [
    ["gateway", "run", "-i", "socketcan", "-c", "nosuch0", "--duration", "1"],
    ["plant_emulator", "run", "-i", "socketcan", "-c", "nosuch0", "--duration", "1"],
    ["gateway", "run", "--duration", "1"],
])
def test_missing_bus_is_one_line_and_exit_2(cmd, monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    r = _run(*cmd)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: cannot open CAN bus") and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0


def test_gateway_run_rejects_bad_options_before_touching_the_bus(tmp_path):
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--duration", "1",
             "--log", str(tmp_path / "t.unknownsuffix"))
    assert r.returncode == 2 and "cannot log to" in r.stderr
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--duration", "-3")
    assert r.returncode == 2 and "--duration must be a positive" in r.stderr
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--controller", "pid")
    assert r.returncode == 2 and "unknown controller 'pid'" in r.stderr
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--give-up", "-1")
    assert r.returncode == 2 and "--give-up must be >= 0" in r.stderr


def test_plant_run_rejects_a_bad_fault_before_touching_the_bus(tmp_path):
    r = _run("plant_emulator", "run", "-i", "virtual", "-c", "x", "--fault", "drop:Nope")
    assert r.returncode == 2 and "fault drop needs target" in r.stderr
    scenario = tmp_path / "s.toml"
    scenario.write_text("[[fault]]\nkind = 'noise'\ntarget = 'angle'\nvalue = -1.0\n")
    r = _run("plant_emulator", "run", "-i", "virtual", "-c", "x", "--faults", str(scenario))
    assert r.returncode == 2 and "fault[0]: noise needs value = rms > 0" in r.stderr
    assert r.stderr.strip().count("\n") == 0


@pytest.mark.parametrize("option", ["--config", "--plant-params", "--scenario"])
def test_a_binary_file_as_toml_is_one_line_naming_it(tmp_path, capsys, option):
    from gateway.cli import main

    bad = tmp_path / "noise.toml"
    bad.write_bytes(bytes(range(128, 256)) * 3)
    assert main(["simulate", option, str(bad), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {bad}: not a TOML file (not UTF-8 text: byte 0)\n"


def test_simulate_refuses_a_duration_it_cannot_hold_and_an_unknown_figure_format(tmp_path,
                                                                                 capsys):
    from gateway.cli import main

    assert main(["simulate", "--duration", "1e12"]) == 2
    assert "duration must be at most 10000 s at a 1 ms period" in capsys.readouterr().err
    plot = tmp_path / "x.xyz"
    assert main(["simulate", "--duration", "0.1", "--plot", str(plot)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --plot {plot}: unknown figure format 'xyz'")
    assert not plot.exists()  # refused before the run, nothing written
