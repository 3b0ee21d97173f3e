"""Bad input, property-based (issue 16): whatever the numbers on the command line and
whatever the bytes of an input file, a command ends with exit 0, 1 or 2, and a failure
says so in exactly one ``error: `` line on stderr, never with a traceback.

In-process (``gateway.cli.main``, ``plant_emulator.cli.main``) on python-can's virtual
bus, with durations of a few periods, a lockstep plant where a run needs one, and the
demo's figure left out: the whole file takes well under a minute.
"""

import itertools
import re
from pathlib import Path
from unittest import mock

import can
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from gateway.cli import main as gateway_main
from hydraulic_hil_dbc import DBC_DIR
from plant_emulator.cli import main as plant_main
from plant_emulator.node import start_in_thread
from plant_emulator.params import PRESET_DIR as PLANT_PRESETS

# Ours (`error: ...`) or argparse's (`gateway run: error: argument ...`, after its usage).
ERROR_LINE = re.compile(r"^(?:[\w-]+(?: [\w-]+)?: )?error: ")
FUZZ = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                  HealthCheck.too_slow])
# A traceback in a thread (the traffic log's writer, the plant's) fails the test too.
pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")

_channels = itertools.count()


def _channel() -> str:
    return f"fuzz-{next(_channels)}"


def _invoke(main, argv, capsys):
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse: a value that is no number at all
        rc = exc.code
    return rc, capsys.readouterr().err


def _assert_clean(rc, err, argv, verdict: bool = False) -> None:
    """Exit 0, 1 or 2; on a failure one error line and no traceback. ``verdict``: a
    command whose exit 1 is its documented verdict (check, monitor --once), printed as
    a table on stdout, with no error line."""
    assert rc in (0, 1, 2), (argv, rc, err)
    assert "Traceback" not in err, (argv, err)
    if rc != 0:
        n = sum(bool(ERROR_LINE.match(line)) for line in err.splitlines())
        assert n == 1 or (verdict and rc == 1 and n == 0), (argv, rc, err)


# -- values -------------------------------------------------------------------------
SPECIAL = ["0", "-0", "-1", "nan", "-nan", "inf", "-inf", "1e400", "-1e400", "1e12",
           "1e300", "1e-300", "5e-324", "", " ", "abc", "1e", "0x10", "1_0", "\u0661"]
# Never a moderate positive number: that would be a valid value (a run of minutes).
NUMBERS = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(min_value=1e7).map(repr),  # huge, inf among them
    st.floats(max_value=0.0, allow_nan=False).map(repr),  # zero and negative
    st.floats(min_value=0.0, max_value=1e-6, exclude_min=True).map(repr),  # tiny
    st.integers(min_value=-10**30, max_value=0).map(str),
    st.integers(min_value=10**7, max_value=10**30).map(str))
INTEGERS = st.one_of(NUMBERS, st.integers(min_value=-10**30, max_value=10**30).map(str))

GATEWAY_NUMBERS = [  # (subcommand, option, an integer option)
    ("simulate", "--duration", False), ("simulate", "--seed", True),
    ("check", "--duration", False), ("check", "--cycle-tolerance", False),
    ("check", "--jitter-limit", False), ("check", "--timeout-cycles", False),
    ("run", "--duration", False), ("run", "--give-up", False),
    ("run", "--preflight", False), ("run", "--timeout-cycles", False),
    ("run", "--cycle-tolerance", False), ("run", "--jitter-limit", False),
    ("demo", "--duration", False), ("demo", "--give-up", False),
    ("demo", "--timeout-cycles", False),
    ("stop", "--reason", True),
    ("analyze", "--jobs", True),
    ("sweep", "--duration", False), ("sweep", "--jobs", True),
    # Not drawn: monitor --duration (it listens for as long as drawn; its bound is in
    # tests/test_config_errors.py), monitor --nice (it would lower this process's
    # priority), run's --realtime and --cpu (they would reschedule this process;
    # tests/test_realtime.py).
    ("monitor", "--speed", False), ("monitor", "--refresh", False),
    ("monitor", "--stale-cycles", False),
]
PLANT_NUMBERS = [("--duration", False), ("--lockstep-timeout", False),
                 ("--null-after", True), ("--seed", True)]

ONE_POINT_SPEC = """[sweep]
duration_s = 0.01
controllers = ["diarc"]
sensing = ["ideal"]
seeds = 1
plant_params = "default"
config = "default"
"""


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    """Inputs shared by the examples: a one-point sweep, a command file, and a short
    log of a real run in each text and binary format."""
    d = tmp_path_factory.mktemp("fuzz")
    (d / "spec.toml").write_text(ONE_POINT_SPEC)
    (d / "u.csv").write_text("t,u\n0,0\n0.01,1\n")
    ch = _channel()
    plant_bus = can.Bus(interface="virtual", channel=ch)
    thread, stop, _ = start_in_thread(plant_bus, mode="lockstep", duration_s=2.0)
    try:
        assert gateway_main(["run", "-i", "virtual", "-c", ch, "--duration", "0.3",
                             "--arm", "--preflight", "0", "--log", str(d / "run.blf")]) == 0
    finally:
        stop.set()
        thread.join(timeout=5)
        plant_bus.shutdown()
    frames = list(can.LogReader(d / "run.blf"))
    for suffix in (".asc", ".log", ".csv"):
        with can.Logger(d / f"run{suffix}") as out:
            for msg in frames:
                out.on_message_received(msg)
    return d


def _gateway_argv(cmd: str, fx: Path, ch: str) -> list[str]:
    return {
        "simulate": ["simulate", "--duration", "0.01"],
        "check": ["check", "-i", "virtual", "-c", ch, "--duration", "0.01"],
        "run": ["run", "-i", "virtual", "-c", ch, "--duration", "0.01", "--arm",
                "--preflight", "0"],
        "demo": ["demo", "--mode", "lockstep", "--duration", "0.01", "--out", str(fx / "demo")],
        "stop": ["stop", "-i", "virtual", "-c", ch],
        "analyze": ["analyze", str(fx / "run.blf")],
        "sweep": ["sweep", str(fx / "spec.toml"), "--quiet"],
        "monitor": ["monitor", "-i", "virtual", "-c", ch, "--once", "--duration", "0.01",
                    "--nice", "0"],
    }[cmd]


@settings(max_examples=120, **FUZZ)
@given(data=st.data())
def test_gateway_numeric_options(fx, capsys, data):
    cmd, option, integer = data.draw(st.sampled_from(GATEWAY_NUMBERS))
    value = data.draw(INTEGERS if integer else NUMBERS)
    ch = _channel()
    argv = _gateway_argv(cmd, fx, ch) + [f"{option}={value}"]
    peer = None
    if cmd == "run":  # a lockstep plant: the run is exact and ends after its samples
        bus = can.Bus(interface="virtual", channel=ch)
        peer = (bus, *start_in_thread(bus, mode="lockstep", duration_s=1.0))
    try:
        with mock.patch("gateway.plots.plot_runs"):  # the demo's figure: seconds each
            rc, err = _invoke(gateway_main, argv, capsys)
    finally:
        if peer is not None:
            bus, thread, stop, _ = peer
            stop.set()
            thread.join(timeout=5)
            bus.shutdown()
    _assert_clean(rc, err, argv, verdict=cmd in ("check", "monitor"))
    if rc == 2 and cmd != "analyze":  # (a valid --jobs: the short log is too short to fit)
        assert option.lstrip("-") in err, (argv, err)  # the error names the option


@settings(max_examples=40, **FUZZ)
@given(option=st.sampled_from(PLANT_NUMBERS), data=st.data())
def test_plant_emulator_numeric_options(capsys, option, data):
    name, integer = option
    value = data.draw(INTEGERS if integer else NUMBERS)
    argv = ["run", "-i", "virtual", "-c", _channel(), "--duration", "0.005",
            f"{name}={value}"]
    rc, err = _invoke(plant_main, argv, capsys)
    _assert_clean(rc, err, argv)
    if rc == 2:
        assert name in err, (argv, err)  # the error names the option


@settings(max_examples=25, **FUZZ)
@given(t=NUMBERS, u=st.one_of(NUMBERS, st.floats().map(repr)), where=st.booleans())
def test_open_loop_command_numbers(fx, capsys, t, u, where):
    rows = f"t,u\n0,{u}\n0.01,0\n" if where else f"t,u\n0,0\n{t},0\n"
    path = fx / "n.csv"
    path.write_text(rows)
    argv = ["open-loop", "--input", str(path), "--output", str(fx / "o.csv")]
    rc, err = _invoke(plant_main, argv, capsys)
    _assert_clean(rc, err, argv)


@settings(max_examples=15, **FUZZ)
@given(fmt=st.one_of(st.sampled_from(["asc", ".ASC", "blf.gz", ".asc.gz", "..", ".", "/x",
                                      ".mf4.gz", ".mf4", ".db"]), st.text(max_size=8)))
@example(fmt=".mf4")  # its writer took the digits ending the bus's name for a channel
@example(fmt=".mf4.gz")  # no binary format is written through gzip
def test_demo_log_formats(fx, capsys, fmt):
    argv = _gateway_argv("demo", fx, "") + [f"--log-format={fmt}"]
    with mock.patch("gateway.plots.plot_runs"):
        rc, err = _invoke(gateway_main, argv, capsys)
    _assert_clean(rc, err, argv)


# -- files --------------------------------------------------------------------------
def _mutations(valid: bytes):
    """Random bytes, or a valid file cut short or with a random splice."""
    n = len(valid)
    return st.one_of(
        st.binary(max_size=400),
        st.integers(0, n).map(lambda i: valid[:i]),
        st.tuples(st.integers(0, n), st.integers(0, 64), st.binary(max_size=64))
          .map(lambda c: valid[:c[0]] + c[2] + valid[c[0] + c[1]:]))


GATEWAY_TOML = (Path(__file__).parent.parent / "gateway" / "presets" / "default.toml")
FILE_TARGETS = [  # (which CLI, argv with {f} the file, the file's suffix, the valid one)
    ("gw", ["simulate", "--config", "{f}", "--duration", "0.01"], ".toml", GATEWAY_TOML),
    ("gw", ["simulate", "--plant-params", "{f}", "--duration", "0.01"], ".toml",
     PLANT_PRESETS / "default.toml"),
    ("gw", ["simulate", "--scenario", "{f}", "--duration", "0.01"], ".toml", None),
    ("gw", ["sweep", "{f}", "--quiet"], ".toml", None),
    ("gw", ["check", "-i", "virtual", "-c", "{ch}", "--duration", "0.01", "--profile", "{f}"],
     ".toml", DBC_DIR / "hydraulic_hil.profile.toml"),
    ("gw", ["check", "-i", "virtual", "-c", "{ch}", "--duration", "0.01", "--dbc", "{f}"],
     ".dbc", DBC_DIR / "hydraulic_hil.dbc"),
    ("gw", ["stop", "-i", "virtual", "-c", "{ch}", "--dbc", "{f}"], ".dbc",
     DBC_DIR / "hydraulic_hil.dbc"),
    ("gw", ["monitor", "-i", "virtual", "-c", "{ch}", "--once", "--duration", "0.01",
            "--nice", "0", "--dbc", "{f}"], ".dbc", DBC_DIR / "hydraulic_hil.dbc"),
    ("gw", ["analyze", "{log}", "--dbc", "{f}"], ".dbc", DBC_DIR / "hydraulic_hil.dbc"),
    ("pe", ["run", "-i", "virtual", "-c", "{ch}", "--duration", "0.005", "--dbc", "{f}"],
     ".dbc", DBC_DIR / "hydraulic_hil.dbc"),
    ("pe", ["run", "-i", "virtual", "-c", "{ch}", "--duration", "0.005", "--params", "{f}"],
     ".toml", PLANT_PRESETS / "default.toml"),
    ("pe", ["run", "-i", "virtual", "-c", "{ch}", "--duration", "0.005", "--faults", "{f}"],
     ".toml", None),
    ("pe", ["open-loop", "--input", "{f}", "--output", "{out}"], ".csv", None),
    ("pe", ["open-loop", "--input", "{csv}", "--output", "{out}", "--params", "{f}"], ".toml",
     PLANT_PRESETS / "default.toml"),
] + [("gw", ["analyze", "{f}"], suffix, "log") for suffix in (".blf", ".asc", ".log", ".csv")]


@settings(max_examples=100, **FUZZ)
@given(data=st.data())
def test_random_input_files(fx, capsys, data):
    cli, template, suffix, valid = data.draw(st.sampled_from(FILE_TARGETS))
    if valid == "log":
        valid = fx / f"run{suffix}"
    content = data.draw(_mutations(valid.read_bytes()) if valid else st.binary(max_size=400))
    path = fx / f"input{suffix}"
    path.write_bytes(content)
    fields = {"f": str(path), "ch": _channel(), "log": str(fx / "run.blf"),
              "csv": str(fx / "u.csv"), "out": str(fx / "o.csv")}
    argv = [a.format(**fields) for a in template]
    rc, err = _invoke(gateway_main if cli == "gw" else plant_main, argv, capsys)
    _assert_clean(rc, err, argv, verdict=argv[0] in ("check", "monitor"))
