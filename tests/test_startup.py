"""Start-up: ``--help`` imports nothing heavy, compiling is announced, and a loop finds
all its compiled code ready before its first sample (a compile in the loop stalled a
realtime run by 0.8 s, which the valve check took for a fault)."""

import json
import subprocess
import sys
import textwrap

import pytest

HEAVY = ("numba", "scipy", "matplotlib", "numpy", "cantools", "asammdf", "pandas")


def _modules_after(code: str) -> set[str]:
    """The top-level modules imported once ``code`` ran (in a fresh interpreter)."""
    script = textwrap.dedent(f"""
        import contextlib, io, json, sys
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                {code}
            except SystemExit:
                pass
        print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}})))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True).stdout
    return set(json.loads(out.splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["simulate", "--help"],
                                  ["demo", "--help"], ["analyze", "--help"],
                                  ["sweep", "--help"]])
def test_gateway_help_imports_no_numerics(argv):
    loaded = _modules_after(f"from gateway.cli import main; main({argv!r})")
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


@pytest.mark.parametrize("argv", [["run", "--help"], ["check", "--help"],
                                  ["monitor", "--help"]])
def test_a_bus_commands_help_imports_python_can_only(argv):
    loaded = _modules_after(f"from gateway.cli import main; main({argv!r})")
    assert "can" in loaded  # its own bus arguments
    assert not loaded & {"numba", "scipy", "matplotlib", "cantools"}


@pytest.mark.parametrize("argv", [["--help"], ["open-loop", "--help"]])
def test_plant_emulator_help_imports_no_numerics(argv):
    loaded = _modules_after(f"from plant_emulator.cli import main; main({argv!r})")
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_the_help_of_every_command_has_examples(capsys):
    from gateway.cli import COMMANDS, build_parser

    for name in COMMANDS:
        with pytest.raises(SystemExit):
            build_parser(name).parse_args([name, "--help"])
        out = capsys.readouterr().out
        assert "examples:\n  gateway " + name in out, name


def test_a_compile_is_announced_once_and_its_end_too(tmp_path):
    script = textwrap.dedent("""
        import threading
        from numba import njit
        from hydraulic_hil_dbc import announce_compiles

        lines, changed = [], threading.Condition()

        def say(line):
            with changed:
                lines.append(line)
                changed.notify_all()

        announce_compiles(say)
        announce_compiles(say)  # once per process
        f = njit(lambda x: x + 1)
        g = njit(lambda x: 2 * x)
        f(1), g(1.0)
        with changed:
            changed.wait_for(lambda: len(lines) >= 2, timeout=600)
        print("\\n".join(lines))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, env={"NUMBA_CACHE_DIR": str(tmp_path),
                                          "PATH": "/usr/bin:/bin"}).stdout.splitlines()
    assert len(out) == 2, out
    assert out[0].startswith("compiling the control code with numba, once")
    assert out[1].startswith("compiled in ")


#: Runs gateway demo in-process and lists what numba compiled or loaded from its cache
#: while the gateway's loop ran (GatewayNode.run), by module and function.
IN_LOOP = textwrap.dedent("""
    import json, sys
    from numba.core import dispatcher
    import gateway.node

    window, seen = [False], []
    add = dispatcher.Dispatcher.add_overload

    def add_overload(self, cres):
        if window[0]:
            seen.append(f"{self.py_func.__module__}.{self.py_func.__qualname__}")
        return add(self, cres)

    dispatcher.Dispatcher.add_overload = add_overload
    run = gateway.node.GatewayNode.run

    def watched(self, stop):
        window[0] = True
        try:
            return run(self, stop)
        finally:
            window[0] = False

    gateway.node.GatewayNode.run = watched
    from gateway.cli import main

    found = {}
    for argv in json.loads(sys.argv[1]):
        seen.clear()
        rc = main(argv)
        found[" ".join(argv)] = (rc, list(seen))
    print(json.dumps(found))
""")


def test_nothing_is_compiled_or_loaded_while_the_loop_runs(tmp_path):
    out = str(tmp_path / "demo")
    runs = [["demo", "--mode", "lockstep", "--duration", "1", "--out", out],
            ["demo", "--mode", "lockstep", "--duration", "1", "--out", out,
             "--controller", "darc"],
            ["demo", "--mode", "lockstep", "--duration", "1", "--out", out,
             "--config", "realistic", "--sensing", "realistic",
             "--reference", "sine:0.5,0.1,0.5"]]
    done = subprocess.run([sys.executable, "-c", IN_LOOP, json.dumps(runs)],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    found = json.loads(done.stdout.splitlines()[-1])
    assert len(found) == len(runs)
    for argv, (rc, seen) in found.items():
        assert rc == 0 and seen == [], (argv, seen)


def test_progress_off_a_terminal_is_lines_for_long_work_only(capsys, monkeypatch):
    from gateway.cli import Progress

    now = [0.0]
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    short = Progress("short", clock=lambda: now[0])
    short(0.5), short(1.0), short.done()
    assert capsys.readouterr().err == ""
    long = Progress("sweep 40 points", clock=lambda: now[0])
    for k in range(1, 101):
        now[0] = 0.5 * k  # 50 s in all
        long(k / 100)
    long.done()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "sweep 40 points: 20 % (10 s)"
    assert lines[-1] == "sweep 40 points: 100 % (50 s)" and len(lines) == 9


def test_every_example_parses():
    import shlex

    from gateway.cli import COMMANDS, build_parser

    for name, command in COMMANDS.items():
        for example in command.examples:
            argv = shlex.split(example)
            assert argv[:2] == ["gateway", name], example
            args = build_parser(name).parse_args(argv[1:])
            assert args.handler == command.handler, example


def test_the_deadline_probe_counts_cycles_started_a_period_late():
    """probe_deadlines on an injected clock: every tenth sleep wakes 1.5 periods late (a
    late cycle each; the next one, no longer a period behind, is on time), or 2.5 late
    (then the next is a period behind too, as a loop's next deadline would be)."""
    from hydraulic_hil_dbc.realtime import PROBE_LATE_SHARE, probe_deadlines

    def probe(late_by_s):
        now, sleeps, late = [0.0], [0], [0]

        def clock():
            now[0] += 1e-6  # each reading takes a microsecond
            return now[0]

        def sleep(s):
            sleeps[0] += 1
            now[0] += s
            if late_by_s and sleeps[0] % 10 == 0:
                now[0] += late_by_s
                late[0] += 1

        return probe_deadlines(1e-3, 1.0, 1e-4, clock=clock, sleep=sleep), late[0]

    p, woke_late = probe(1.5e-3)
    assert p.cycles == 1000 and woke_late > 80 and p.late == woke_late
    assert p.latest_s == pytest.approx(1.5e-3, abs=2e-5) and not p.holds
    p, woke_late = probe(2.5e-3)
    assert woke_late > 80 and p.late == 2 * woke_late
    quiet, _ = probe(0.0)
    assert quiet.late == 0 and quiet.holds and PROBE_LATE_SHARE > 0


def test_demo_auto_runs_lockstep_where_the_probe_finds_the_machine_busy(monkeypatch, capsys):
    from argparse import Namespace

    from gateway import commands
    from hydraulic_hil_dbc.realtime import DeadlineProbe

    codec = commands.codec_for(Namespace(profile=None, dbc=None))
    monkeypatch.setattr(commands.realtime, "probe_deadlines",
                        lambda *a, **k: DeadlineProbe(1000, 300, 0.012))
    assert commands._demo_mode(Namespace(cpu=None), codec) == "lockstep"
    assert "30 % of a 1 ms loop's cycles started late" in capsys.readouterr().out
    monkeypatch.setattr(commands.realtime, "probe_deadlines",
                        lambda *a, **k: DeadlineProbe(1000, 3, 0.002))
    assert commands._demo_mode(Namespace(cpu=None), codec) == "realtime"
    assert capsys.readouterr().out == ""
