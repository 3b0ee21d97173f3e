"""Inputs that crashed or misled (issue 28), each the example of a class: a DBC whose
cycle time, signal or E2E layout no codec can use, a file that is no DBC, a log that
contradicts its DBC or runs backwards in time, a fault without the key it needs, an
output nobody can write, Ctrl-C while a command line still imports. Each is one
``error: ...`` line naming the file and the key, exit 2 (130 for Ctrl-C), never a
traceback, never an exit 0 with a nonsense fit.
"""

import itertools
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from gateway.cli import main as gateway_main
from gateway.codec import GatewayCodec, load_dbc
from gateway.config import ConfigError
from hydraulic_hil_dbc import DBC_DIR, MAX_DBC_BYTES
from plant_emulator.cli import main as plant_main
from plant_emulator.codec import PlantCodec, load_dbc as plant_load_dbc
from plant_emulator.params import ConfigError as PlantConfigError
from plant_emulator.node import start_in_thread

DBC = (DBC_DIR / "hydraulic_hil.dbc").read_text()
ERROR = re.compile(r"^error: ")
_channels = itertools.count()


def _channel() -> str:
    return f"bad-{next(_channels)}"


def _invoke(main, argv, capsys):
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def _assert_refused(rc, err, *names):
    """Exit 2, exactly one line on stderr, ``error: ...``, naming each of ``names``."""
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and ERROR.match(lines[0]), err
    for name in names:
        assert str(name) in lines[0], (name, err)


def _edit(old: str, new: str, text: str = DBC) -> str:
    assert old in text, old
    return text.replace(old, new)


# -- DBCs: one check where the file is read serves analyze, run and the emulator -----
BAD_DBCS = {  # name -> (the DBC's text, what the error names besides the file)
    "negative_cycle": (_edit('BO_ 257 1;', 'BO_ 257 -1;'), ("GenMsgCycleTime", "Encoder")),
    "fraction_cycle": (_edit('BO_ 257 1;', 'BO_ 257 0.5;'), ("GenMsgCycleTime", "0.5")),
    "zero_cycle": (_edit('BO_ 257 1;', 'BO_ 257 0;'), ("GenMsgCycleTime", "Encoder")),
    "word_cycle": (_edit('BO_ 257 1;', 'BO_ 257 "fast";'), ("GenMsgCycleTime", "fast")),
    "zero_factor": (_edit("Angle : 16|24@1- (1e-06,0)", "Angle : 16|24@1- (0,0)"),
                    ("Encoder", "Angle", "factor")),
    "float_24_bits": (DBC + "\nSIG_VALTYPE_ 257 Angle : 1;\n", ("Angle", "SIG_VALTYPE_")),
    "crc_4_bits": (_edit("Encoder_CRC : 0|8@1+", "Encoder_CRC : 0|4@1+"),
                   ("Encoder_CRC", "8 bits")),
    "counter_2_bits": (_edit("Encoder_Counter : 8|4@1+", "Encoder_Counter : 8|2@1+"),
                       ("Encoder_Counter", "4 bits")),
    "one_frame_id": (_edit("BO_ 258 Pressures", "BO_ 257 Pressures"),
                     ("Encoder", "Pressures", "frame ID 0x101")),
    "not_a_dbc": ("(1,0) foo | BO_ x\n" * 50, ("not a DBC", "line 1")),
}
NO_E2E_TALK = ("one_frame_id",)  # two messages on one ID: not an E2E data ID matter


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A short lockstep run's traffic log (BLF) and folder for the bad files."""
    d = tmp_path_factory.mktemp("bad")
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    thread, stop, _ = start_in_thread(bus, mode="lockstep", duration_s=4.0)
    try:
        assert gateway_main(["run", "-i", "virtual", "-c", ch, "--duration", "2.0", "--arm",
                             "--preflight", "0", "--log", str(d / "run.blf")]) == 0
    finally:
        stop.set()
        thread.join(timeout=10)
        bus.shutdown()
    return d / "run.blf"


@pytest.mark.parametrize("case", sorted(BAD_DBCS))
@pytest.mark.parametrize("cli", ["analyze", "run", "plant"])
def test_a_bad_dbc_is_one_line_naming_the_file_and_the_key(log, capsys, tmp_path, case, cli):
    text, names = BAD_DBCS[case]
    path = tmp_path / f"{case}.dbc"
    path.write_text(text)
    ch = _channel()
    argv, main = {
        "analyze": (["analyze", log, "--dbc", path], gateway_main),
        "run": (["run", "-i", "virtual", "-c", ch, "--duration", "0.01", "--arm",
                 "--preflight", "0", "--dbc", path], gateway_main),
        "plant": (["run", "-i", "virtual", "-c", ch, "--duration", "0.005", "--dbc", path],
                  plant_main),
    }[cli]
    rc, err = _invoke(main, argv, capsys)
    _assert_refused(rc, err, path, *names)
    if case in NO_E2E_TALK:
        assert "E2E" not in err
    if case == "zero_cycle":  # not "has none": it has 0, not cyclic
        assert "GenMsgCycleTime 0 (not cyclic)" in err


def test_a_dbc_with_a_byte_order_mark_is_read(tmp_path, capsys, log):
    path = tmp_path / "bom.dbc"
    path.write_bytes(b"\xef\xbb\xbf" + DBC.encode())
    assert load_dbc(path).get_message_by_name("Encoder").frame_id == 0x101
    bad = tmp_path / "bom_bad.dbc"
    bad.write_bytes(b"\xef\xbb\xbf" + _edit("BO_ 257 1;", "BO_ 257 -1;").encode())
    rc, err = _invoke(gateway_main, ["analyze", log, "--dbc", bad], capsys)
    _assert_refused(rc, err, bad, "GenMsgCycleTime")
    assert "\u00ef" not in err and "VERSION" not in err  # no BOM read as cp1252 text


def test_a_huge_garbage_dbc_is_refused_at_once(tmp_path, capsys, log):
    """Megabytes of text that is no DBC: refused from its first line, not after the
    parser has tokenised all of it (tens of seconds); beyond MAX_DBC_BYTES by its size."""
    path = tmp_path / "garbage.dbc"
    line = "(1,0) foo | BO_ 12 x: @1+ \"s\" (1,0) 12 x: |\n"
    path.write_text(line * (20_000_000 // len(line)))
    start = time.process_time()
    rc, err = _invoke(gateway_main, ["analyze", log, "--dbc", path], capsys)
    _assert_refused(rc, err, path, "not a DBC", "line 1")
    assert time.process_time() - start < 10.0  # the parser alone: 30 s and more
    with open(path, "ab") as f:
        f.truncate(MAX_DBC_BYTES + 1)
    rc, err = _invoke(gateway_main, ["analyze", log, "--dbc", path], capsys)
    _assert_refused(rc, err, path, "MiB")


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(cycle=st.one_of(st.integers(-10**12, 10**12).map(str),
                       st.floats(allow_nan=False, allow_infinity=False).map(repr),
                       st.sampled_from(['"fast"', "fast", "1e3", "0x10", "", "nan", "-0"])),
       factor=st.one_of(st.sampled_from(["0", "-0", "1e-300", "1e300", "-1e-06", "1e-06",
                                         "0.0", "1e400", "nan"]),
                        st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr)),
       length=st.integers(0, 65), as_float=st.booleans())
@example(cycle="-1", factor="1e-06", length=24, as_float=False)
@example(cycle="1", factor="0", length=24, as_float=False)
@example(cycle="1", factor="1e-06", length=24, as_float=True)
@example(cycle="1", factor="1e-06", length=32, as_float=True)
@example(cycle="0.5", factor="1e-06", length=24, as_float=False)
def test_dbc_attributes_give_a_clean_error_or_a_valid_codec(tmp_path, cycle, factor, length,
                                                           as_float):
    """Whatever the Encoder's GenMsgCycleTime and its Angle signal's factor, length and
    type: a ConfigError naming the file, or codecs on both sides that decode a frame
    and give a positive cycle time."""
    text = _edit("BO_ 257 1;", f"BO_ 257 {cycle};")
    text = _edit("Angle : 16|24@1- (1e-06,0)", f"Angle : 16|{length}@1- ({factor},0)", text)
    if as_float:
        text += "\nSIG_VALTYPE_ 257 Angle : 1;\n"
    path = tmp_path / "fuzz.dbc"
    path.write_text(text)
    try:
        db = load_dbc(path)
        codec = GatewayCodec(db)
        plant = PlantCodec(plant_load_dbc(path))
    except (ConfigError, PlantConfigError) as exc:
        assert str(path) in str(exc) and "\n" not in str(exc), str(exc)
        return
    period = codec.cycle_s(codec.encoder.frame_id)
    assert 0 < period <= 3600 and plant.sample_cycle_s == period
    for angle in (0.0, 1.2, -50.0, 1e9):  # beyond a narrow signal: held, never wrapped
        frame = plant.encode_encoder(1, angle, 0.0)  # the plant's frame, the gateway's reading
        decoded = codec.decode(codec.encoder.frame_id, frame)
        assert decoded.counter == 1
        if math.isfinite(decoded.angle_rad) and angle > 0:
            assert decoded.angle_rad >= 0.0  # the sign kept


# -- logs -----------------------------------------------------------------------------
def _rewrite(src: Path, dst: Path, stamp=None, keep=None) -> None:
    frames = list(can.LogReader(src))
    with can.Logger(dst) as out:
        for i, m in enumerate(frames):
            if keep is not None and not keep(i, m):
                continue
            t = m.timestamp if stamp is None else stamp(i, m.timestamp)
            out.on_message_received(can.Message(
                timestamp=t, arbitration_id=m.arbitration_id, data=m.data,
                is_extended_id=m.is_extended_id, channel=m.channel))


def test_a_cycle_time_the_log_contradicts_is_refused(log, tmp_path, capsys):
    """60 s in the DBC against a log of 1 ms samples: refused, not a fit of 120,000 s."""
    path = tmp_path / "slow.dbc"
    path.write_text(_edit("BO_ 258 1;", "BO_ 258 60000;", _edit("BO_ 257 1;", "BO_ 257 60000;")))
    rc, err = _invoke(gateway_main, ["analyze", log, "--dbc", path], capsys)
    _assert_refused(rc, err, log, "Encoder", "60000 ms", "contradicts")
    rc, err = _invoke(gateway_main, ["analyze", log], capsys)  # its own DBC: fitted
    assert rc == 0, err


def test_a_log_whose_time_runs_backwards_is_refused(log, tmp_path, capsys):
    back = tmp_path / "back.blf"
    n = len(list(can.LogReader(log)))
    _rewrite(log, back, stamp=lambda i, t: t - 0.5 if i > n // 2 else t)
    rc, err = _invoke(gateway_main, ["analyze", back], capsys)
    _assert_refused(rc, err, back, "time runs backwards", "frame")


def test_a_dbc_declaring_the_encoder_extended_names_the_11_bit_frames(log, tmp_path, capsys):
    path = tmp_path / "extended.dbc"
    path.write_text(DBC.replace(" 257 ", f" {0x80000101} "))
    assert load_dbc(path).get_message_by_name("Encoder").is_extended_frame
    rc, err = _invoke(gateway_main, ["analyze", log, "--dbc", path], capsys)
    _assert_refused(rc, err, log, "11-bit frames at 0x101", "Encoder", "29-bit")


def test_a_blf_cut_within_its_header_says_truncated(log, tmp_path, capsys):
    cut = tmp_path / "cut.blf"
    cut.write_bytes(log.read_bytes()[:100])
    rc, err = _invoke(gateway_main, ["analyze", cut], capsys)
    _assert_refused(rc, err, cut, "truncated", "no frames")


def test_a_garbage_line_in_an_asc_log_is_named(log, tmp_path, capsys):
    asc = tmp_path / "run.asc"
    _rewrite(log, asc)
    lines = asc.read_text().splitlines(keepends=True)
    for i in range(20, len(lines), 50):  # 2 %: a frame line with a byte no hex number
        lines[i] = re.sub(r"( [0-9A-F]{2})( [0-9A-F]{2})$", r"\1 9Z", lines[i].rstrip("\n")) \
            + "\n"
    bad = tmp_path / "garbage.asc"
    bad.write_text("".join(lines))
    rc, err = _invoke(gateway_main, ["analyze", bad], capsys)
    _assert_refused(rc, err, bad, "line 21", "9Z")


def test_an_output_nobody_can_write_names_the_option(log, tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    if os.access(folder, os.W_OK):  # root writes through permissions: a read-only fs
        folder = Path("/sys")
    rc, err = _invoke(gateway_main, ["analyze", log, "--json", folder / "a.json"], capsys)
    _assert_refused(rc, err, "--json", folder / "a.json", "cannot write")
    assert "[Errno" not in err


def test_an_unknown_frame_fault_needs_its_frame_id(tmp_path, capsys):
    path = tmp_path / "faults.toml"
    path.write_text('[[fault]]\nkind = "unknown_frame"\nstart_s = 0.1\n')
    argv = ["run", "-i", "virtual", "-c", _channel(), "--duration", "0.005", "--faults", path]
    rc, err = _invoke(plant_main, argv, capsys)
    _assert_refused(rc, err, path, "frame_id", "unknown_frame")
    rc, err = _invoke(plant_main, argv[:-2] + ["--fault", "unknown_frame@0,frame_id=0x101"],
                      capsys)
    _assert_refused(rc, err, "frame_id", "0x101", "Encoder")
    path.write_text('[[fault]]\nkind = "drop"\ntarget = "Encoder"\nframe_id = 0x555\n')
    rc, err = _invoke(plant_main, argv, capsys)
    _assert_refused(rc, err, path, "frame_id")


# -- Ctrl-C while the command line imports -------------------------------------------
def _importing(pid: int) -> bool:
    """Whether the process has begun importing the heavy modules (numpy mapped)."""
    try:
        return "numpy" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
@pytest.mark.parametrize("cli, argv", [
    ("gateway", ["simulate", "--duration", "30"]),
    ("plant_emulator", ["open-loop", "--input", "{csv}", "--output", "{out}"]),
])
def test_ctrl_c_while_importing_is_one_line_and_exit_130(tmp_path, cli, argv):
    csv = tmp_path / "u.csv"
    csv.write_text("t,u\n0,0\n100000,1\n")
    argv = [a.format(csv=csv, out=tmp_path / "o.csv") for a in argv]
    code = f"import sys; from {cli}.cli import main; sys.exit(main())"
    proc = subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not _importing(proc.pid) and proc.poll() is None:
            assert time.monotonic() < deadline, "the child never began its imports"
            time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert err.splitlines()[-1].startswith("error: interrupted"), err
    assert len(err.splitlines()) == 1, err
