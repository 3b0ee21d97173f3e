"""Bad configuration and input files: one-line errors naming the problem, exit code 2."""

import contextlib
import io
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


def _run(prog, *args):
    """``python -m prog args`` in-process (the CLIs' ``main``): exit code, stdout, stderr."""
    from gateway.cli import main as gateway_main
    from plant_emulator.cli import main as plant_main

    main = {"gateway": gateway_main, "plant_emulator": plant_main}[prog]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
    return subprocess.CompletedProcess([prog, *args], code, out.getvalue(), err.getvalue())


def _run_process(*args):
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
    r = _run_process("plant_emulator", "--debug", "open-loop", "--input", str(csv), "--output",
             str(tmp_path / "o.csv"))
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_gateway_bad_config_exits_2(tmp_path):
    doc = (GW_PRESETS / "default.toml").read_text().replace("kq1 = 400.0", "kq1 = -1.0")
    bad = tmp_path / "g.toml"
    bad.write_text(doc)
    r = _run("gateway", "simulate", "--config", str(bad), "--duration", "0.1")
    assert r.returncode == 2 and "kq1 must be > 0" in r.stderr and "Traceback" not in r.stderr
    r = _run("gateway", "simulate", "--controller", "mpc", "--duration", "0.1")
    assert r.returncode == 2 and "unknown controller 'mpc'" in r.stderr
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
    if "socketcan" in cmd:  # (a down interface: tests/test_vcan.py, on a real one)
        assert "no such CAN interface 'nosuch0'" in r.stderr


def test_gateway_run_rejects_bad_options_before_touching_the_bus(tmp_path):
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--duration", "1",
             "--log", str(tmp_path / "t.unknownsuffix"))
    assert r.returncode == 2 and "cannot log to" in r.stderr
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--duration", "-3")
    assert r.returncode == 2 and "--duration must be a positive" in r.stderr
    r = _run("gateway", "run", "-i", "virtual", "-c", "x", "--controller", "mpc")
    assert r.returncode == 2 and "unknown controller 'mpc'" in r.stderr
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


# -- bad input (issue 16): bounded times, known formats, existing folders, no lost signal
def _cli(name):
    from gateway.cli import main as gateway_main
    from plant_emulator.cli import main as plant_main

    return gateway_main if name == "gw" else plant_main


@pytest.mark.parametrize("cli, argv, message", [
    ("gw", ["check", "-i", "virtual", "-c", "b16", "--duration", "1e12"],
     "--duration must be at most 3600 s, got 1e+12"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--duration", "1e12"],
     "--duration must be at most 10000 s at a 1 ms period"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--give-up", "1e12"],
     "--give-up must be at most 1e+06 s, got 1e+12"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--arm", "--preflight", "1e12"],
     "--preflight must be at most 3600 s"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--preflight", "nan"],
     "--preflight must be >= 0 seconds, got nan"),
    ("gw", ["demo", "--duration", "1e12", "--out", "{tmp}/d"],
     "--duration must be at most 10000 s at a 1 ms period"),
    ("gw", ["demo", "--duration", "0.0001", "--out", "{tmp}/d"],
     "--duration must be at least one sample period (0.001 s), got 0.0001"),
    ("gw", ["demo", "--timeout-cycles", "inf", "--out", "{tmp}/d"],
     "--timeout-cycles must be >= 1"),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--duration", "1e12"],
     "--duration must be at most 1e+06 s, got 1e+12"),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--lockstep-timeout", "1e12"],
     "--lockstep-timeout must be at most 1e+06 s"),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--lockstep-timeout", "-1"],
     "--lockstep-timeout must be a positive number of seconds, got -1.0"),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--lockstep-timeout", "0"],
     "--lockstep-timeout must be a positive number of seconds"),
    ("gw", ["monitor", "-i", "virtual", "-c", "b16", "--once", "--duration", "1e12"],
     "--duration must be at most 1e+06 s"),
    ("gw", ["monitor", "-i", "virtual", "-c", "b16", "--refresh", "1e9"],
     "--refresh must be at most 60"),
    ("gw", ["monitor", "-i", "virtual", "-c", "b16", "--once", "--nice", "-5"],
     "--nice must be 0..19"),
    ("gw", ["monitor", "-i", "virtual", "-c", "b16", "--once", "--nice", "40"],
     "--nice must be 0..19"),
])
def test_time_options_are_bounded_before_anything_runs(tmp_path, capsys, cli, argv, message):
    assert _cli(cli)([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "d").exists()  # demo: its folder not even created


@pytest.mark.parametrize("cli, argv", [
    ("gw", ["check", "-i", "virtual", "-c", "b16", "--duration", "0.01"]),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--duration", "0.01"]),
    ("gw", ["stop", "-i", "virtual", "-c", "b16"]),
    ("gw", ["analyze", "{dbc}"]),
    ("gw", ["monitor", "-i", "virtual", "-c", "b16", "--once", "--duration", "0.01",
            "--nice", "0"]),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--duration", "0.01"]),
])
def test_a_binary_file_as_dbc_is_one_line_naming_it(tmp_path, capsys, cli, argv):
    bad = tmp_path / "x.dbc"
    bad.write_bytes(b"\x1b[2J\r\n" + bytes(range(256)) * 2)  # a terminal's clear-screen
    assert _cli(cli)([a.format(dbc=bad) for a in argv] + ["--dbc", str(bad)]) == 2
    assert capsys.readouterr().err == f"error: {bad}: not a DBC file (binary data at byte 0)\n"


@pytest.mark.parametrize("signal", ["Encoder_CRC", "Pressures_Counter", "PressureSupply",
                                    "SourceCounter", "True_G0"])
def test_an_emulator_dbc_without_a_signal_it_uses_is_one_line_naming_it(tmp_path, capsys,
                                                                        signal):
    """A DBC whose message lacks a signal the emulator builds or parses (a renamed CRC
    signal, found by the fuzz test): refused when it is read, never a KeyError in the
    loop's first period."""
    from gateway.codec import DEFAULT_DBC

    text = DEFAULT_DBC.read_text()
    assert f" {signal} " in text
    bad = tmp_path / "x.dbc"
    bad.write_text(text.replace(f" {signal} ", f" X{signal} "))
    assert _cli("pe")(["run", "-i", "virtual", "-c", "b17", "--duration", "0.01",
                       "--dbc", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.endswith(f"has no signal {signal!r}\n") and err.count("\n") == 1, err


def test_an_error_quoting_a_file_is_one_printable_line(tmp_path, capsys):
    from gateway.cli import main

    dbc = tmp_path / "x.dbc"  # named by a profile, so read by the DBC parser itself
    dbc.write_bytes(b'VERSION ""\n\x1b[31mred\x07\n')
    profile = tmp_path / "p.toml"
    profile.write_text((GW_PRESETS.parent.parent / "dbc" / "hydraulic_hil.profile.toml")
                       .read_text().replace('"hydraulic_hil.dbc"', '"x.dbc"'))
    assert main(["check", "-i", "virtual", "-c", "b16", "--profile", str(profile)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "x.dbc" in err
    assert "\x1b" not in err and "\x07" not in err and "\\x1b[31mred\\x07" in err


def test_give_up_stops_a_run_that_never_gets_a_sample(tmp_path, capsys):
    import json

    from gateway.cli import main

    log, report = tmp_path / "t.asc", tmp_path / "r.json"
    assert main(["run", "-i", "virtual", "-c", "b16-give-up", "--duration", "1",
                 "--give-up", "0.3", "--log", str(log), "--report", str(report)]) == 1
    why = "no sensor sample in 0.3 s: is the plant running?"
    assert f"error: {why}" in capsys.readouterr().err.splitlines()
    assert json.loads(report.read_text())["error"] == why
    assert log.read_text().endswith("End TriggerBlock\n")  # flushed and closed


def test_without_give_up_the_gateway_waits_for_a_plant_that_starts_later():
    import can

    from gateway.codec import GatewayCodec, load_dbc
    from gateway.config import load_config
    from gateway.node import GatewayNode, GatewayOptions

    cfg = load_config("default")
    assert cfg.supervision.give_up_s == 5.0  # counts from the last sample, not the first
    bus = can.Bus(interface="virtual", channel="b16-wait")
    try:
        node = GatewayNode(bus, GatewayCodec(load_dbc()), cfg, GatewayOptions())
        node.check_health(100.0)
        node.check_health(160.0)
        assert node.error is None  # still waiting
        node = GatewayNode(bus, GatewayCodec(load_dbc()), cfg,
                           GatewayOptions(first_sample_s=2.0))  # gateway run --give-up 2
        node.check_health(100.0)
        node.check_health(101.9)
        assert node.error is None
        node.check_health(102.1)
        assert node.error == "no sensor sample in 2 s: is the plant running?"
    finally:
        bus.shutdown()


def test_a_log_format_without_its_dot_is_taken_and_an_unknown_one_refused(tmp_path, capsys):
    from unittest import mock

    from gateway.cli import main

    with mock.patch("gateway.plots.plot_runs"):  # the figure is not what is tested
        assert main(["demo", "--mode", "lockstep", "--duration", "0.01",
                     "--out", str(tmp_path / "a"), "--log-format", "asc"]) == 0
    assert (tmp_path / "a" / "traffic.asc").read_text().endswith("End TriggerBlock\n")
    capsys.readouterr()
    assert main(["demo", "--out", str(tmp_path / "b"), "--log-format", "xyz"]) == 2
    assert capsys.readouterr().err.startswith(
        "error: --log-format xyz: unknown log format '.xyz' (python-can writes .asc, .blf")
    assert not (tmp_path / "b").exists()
    log = tmp_path / "traffic"
    assert main(["run", "-i", "virtual", "-c", "b16", "--log", str(log)]) == 2
    assert capsys.readouterr().err.startswith(
        f"error: --log {log}: cannot log to it: unknown log format '(no suffix)'")


@pytest.mark.parametrize("cli, argv, option", [
    ("gw", ["simulate", "--duration", "0.01", "--json", "{m}/x.json"], "--json"),
    ("gw", ["simulate", "--duration", "0.01", "--plot", "{m}/x.png"], "--plot"),
    ("gw", ["check", "-i", "virtual", "-c", "b16", "--duration", "0.01", "--json", "{m}/x.json"],
     "--json"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--report", "{m}/r.json"], "--report"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--log", "{m}/t.blf"], "--log"),
    ("gw", ["run", "-i", "virtual", "-c", "b16", "--plot", "{m}/p.png"], "--plot"),
    ("gw", ["analyze", "{csv}", "--json", "{m}/a.json"], "--json"),
    ("gw", ["analyze", "{csv}", "--report", "{m}/a.md"], "--report"),
    ("gw", ["sweep", "{csv}", "--json", "{m}/s.json"], "--json"),
    ("pe", ["run", "-i", "virtual", "-c", "b16", "--duration", "0.01",
            "--stats-json", "{m}/s.json"], "--stats-json"),
    ("pe", ["open-loop", "--input", "{csv}", "--output", "{m}/o.csv"], "--output"),
])
def test_an_output_in_a_missing_folder_is_refused_before_the_run(tmp_path, capsys, cli, argv,
                                                                 option):
    missing = tmp_path / "no" / "such"
    csv = tmp_path / "u.csv"
    csv.write_text("t,u\n0,0\n0.01,0\n")
    argv = [a.format(m=missing, csv=csv) for a in argv]
    assert _cli(cli)(argv) == 2
    path = argv[argv.index(option) + 1]
    assert capsys.readouterr().err == \
        f"error: {option} {path}: no folder {missing} (create it first)\n"
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("argv", [["run", "-i", "virtual", "-c", "b16"], ["analyze", "{csv}"],
                                  ["sweep", "{csv}"]])
def test_an_unknown_figure_format_is_refused_before_the_run(tmp_path, capsys, argv):
    from gateway.cli import main

    csv = tmp_path / "u.csv"
    csv.write_text("t,u\n")
    plot = tmp_path / "x.xyz"
    assert main([a.format(csv=csv) for a in argv] + ["--plot", str(plot)]) == 2
    assert capsys.readouterr().err.startswith(
        f"error: --plot {plot}: unknown figure format 'xyz' (use one of ")


def test_open_loop_refuses_a_command_beyond_the_dbc_range_and_endless_times(tmp_path, capsys):
    from plant_emulator.cli import main

    csv, out = tmp_path / "u.csv", tmp_path / "o.csv"
    csv.write_text("t,u\n0,0\n0.01,1e9\n0.02,0\n")
    assert main(["open-loop", "--input", str(csv), "--output", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"error: {csv}: u = 1e+09 V at t = 0.01 s is outside the valve command's range, "
        "-10..10 V (the DBC's ValveCommand.Command)\n")
    csv.write_text("t,u\n0,0\n1e12,0\n")
    assert main(["open-loop", "--input", str(csv), "--output", str(out)]) == 2
    assert capsys.readouterr().err == f"error: {csv}: t must be at most 1e+06 s, got 1e+12\n"
    assert not out.exists()


def test_stop_refuses_a_reason_the_dbc_does_not_define(capsys):
    from gateway.cli import main

    for reason in ("99", "300", "-1"):
        assert main(["stop", "-i", "virtual", "-c", "b16", "--reason", reason]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --reason {reason}: ") and "StopRequest.Reason" in err
    assert main(["stop", "-i", "virtual", "-c", "b16", "--reason", "1"]) == 0


def test_analyze_a_missing_log_among_several_is_a_row(tmp_path, capsys):
    from gateway.cli import main

    bad, missing = tmp_path / "bad.blf", tmp_path / "missing.blf"
    bad.write_bytes(b"\0" * 64)
    assert main(["analyze", str(bad), str(missing)]) == 1
    out, err = capsys.readouterr()
    assert f"error: no such log file: {missing}\n" in err
    rows = [line.split()[0] for line in out.splitlines()[1:] if line.strip()]
    assert rows[:2] == ["bad.blf", "missing.blf"]  # both rows, in the order given
    assert main(["analyze", str(missing)]) == 2
    assert capsys.readouterr().err == f"error: no such log file: {missing}\n"


@pytest.mark.parametrize("delay_s, ignored", [(0.3, False), (0.3, True), (1.0, True)])
def test_sigint_while_the_emulator_starts_up_is_not_lost(delay_s, ignored):
    """``ignored``: started as ``plant-emulator run &`` from a script is, with SIGINT
    ignored until the emulator installs its own handler (a signal before it was lost)."""
    import signal
    import time

    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", "run", "-i", "virtual",
                             "-c", "b16-sigint"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
                            if ignored else None)
    time.sleep(delay_s)  # while it imports and compiles
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("the emulator still ran 5 s after SIGINT")
    if "plant emulator: realtime" in err:  # it started within delay_s (a warm, quiet
        assert proc.returncode == 0, err   # machine): then a clean stop, not lost either
        return
    assert proc.returncode == 130, err
    assert err == "error: interrupted (SIGINT) before the start\n" and out == ""


def test_a_configuration_extends_another_key_by_key(tmp_path):
    """``extends``: a preset's name or a file beside this one; its tables with this
    file's keys over them. The shipped presets are written so; a loop of files, a bad
    value and an unknown key still get one line."""
    from gateway.config import config_document, load_config

    base = load_config("default")
    assert load_config("realistic").valve.order == 2.0  # its own [valve] over default's
    assert load_config("realistic").diarc == base.diarc  # the rest is default's
    (tmp_path / "mine.toml").write_text('extends = "realistic"\n[loop]\nperiod_s = 0.002\n')
    (tmp_path / "on_mine.toml").write_text('extends = "mine.toml"\n[valve]\nbandwidth_hz = 60.0\n')
    cfg = load_config(tmp_path / "on_mine.toml")
    assert (cfg.loop.period_s, cfg.valve.order, cfg.valve.bandwidth_hz) == (0.002, 2.0, 60.0)
    assert cfg.loop.tuned_period_s == base.loop.tuned_period_s
    doc, source = config_document(tmp_path / "on_mine.toml")
    assert "extends" not in doc and source == str(tmp_path / "on_mine.toml")
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(GatewayConfigError, match="goes round in a loop"):
        load_config(tmp_path / "a.toml")
    (tmp_path / "bad.toml").write_text('extends = 3\n')
    with pytest.raises(GatewayConfigError, match="extends must name a preset or a file, got 3"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text('extends = "default"\n[valve]\nbandwith_hz = 60.0\n')
    with pytest.raises(GatewayConfigError, match="unknown key 'bandwith_hz'"):
        load_config(tmp_path / "typo.toml")
    with pytest.raises(GatewayConfigError, match="unknown configuration preset 'defualt'.*presets: "
                                          "default, paper, realistic"):
        load_config("defualt")
