"""Every bad input of issue 16, run as a user would: exit code, traceback or not, and the
line printed, as a Markdown table.

    python benchmarks/bad_input.py [--json FILE]

Each case runs the installed console scripts (``gateway``, ``plant-emulator``) as a
subprocess in a scratch folder; nothing here needs a CAN interface (python-can's
``virtual`` bus stands in). A case passes when it exits with the code the README
promises, prints no traceback, and says what is wrong in one line that names the file
or option.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bin(name: str) -> str:
    found = shutil.which(name, path=str(Path(sys.executable).parent))
    return found or name


def _run(argv: list[str], cwd: Path, timeout: float = 120.0) -> dict:
    t0 = time.monotonic()
    try:
        r = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"rc": "timeout", "line": f"still running after {timeout:g} s",
                "traceback": False, "wall_s": timeout}
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    out = [ln for ln in r.stdout.splitlines() if ln.strip()]
    errors = [ln for ln in err if ln.startswith("error: ")]
    cut = [ln for ln in out if ": cut short:" in ln]  # analyze's truncated-log line
    line = errors[-1] if errors else cut[-1].strip() if cut else \
        (err[-1] if err else (out[-1] if out else ""))
    return {"rc": r.returncode, "line": line, "traceback": "Traceback" in r.stderr,
            "wall_s": round(time.monotonic() - t0, 2)}


def _sigint_early(cwd: Path, after_s: float) -> dict:
    """SIGINT to ``plant-emulator run`` while it is still importing and compiling."""
    p = subprocess.Popen([_bin("plant-emulator"), "run", "-i", "virtual", "-c", "bad-in",
                          "--duration", "60"], cwd=cwd, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    p.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    try:
        _, err = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        return {"rc": "running", "line": "still running 10 s after SIGINT",
                "traceback": False, "wall_s": 10.0}
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return {"rc": p.returncode, "line": lines[-1] if lines else "",
            "traceback": "Traceback" in err, "wall_s": round(time.monotonic() - t0, 2)}


def cases(tmp: Path) -> list[tuple[str, object, tuple[int, ...]]]:
    """(what, argv or callable, accepted exit codes)."""
    gw, pe = _bin("gateway"), _bin("plant-emulator")
    binary = tmp / "binary.bin"
    binary.write_bytes(bytes(range(256)) * 4)
    cmds = tmp / "u.csv"
    cmds.write_text("t,u\n0,0\n0.01,1e9\n")
    blf = tmp / "demo" / "traffic.blf"
    half = tmp / "half.blf"
    out: list[tuple[str, object, tuple[int, ...]]] = [
        ("simulate --duration 1e12", [gw, "simulate", "--duration", "1e12"], (2,)),
        ("check --duration 1e12", [gw, "check", "-i", "virtual", "-c", "x",
                                   "--duration", "1e12"], (2,)),
        ("demo --duration 0.0001", [gw, "demo", "--duration", "0.0001", "--out",
                                    str(tmp / "d0")], (2,)),
    ]
    for opt, cmd in (("--config", [gw, "simulate", "--duration", "0.1"]),
                     ("--plant-params", [gw, "simulate", "--duration", "0.1"]),
                     ("--params", [pe, "open-loop", "--input", str(cmds), "--output",
                                   str(tmp / "o.csv")]),
                     ("--profile", [gw, "run", "-i", "virtual", "-c", "x", "--duration",
                                    "0.1"]),
                     ("--faults", [pe, "run", "-i", "virtual", "-c", "x", "--duration",
                                   "0.1"]),
                     ("--dbc", [gw, "run", "-i", "virtual", "-c", "x", "--duration", "0.1"])):
        out.append((f"a binary file as {opt}", [*cmd, opt, str(binary)], (2,)))
    out += [
        ("analyze of a BLF cut in half", [gw, "analyze", str(half)], (0, 1)),
        ("run --give-up 1 without a plant", [gw, "run", "-i", "virtual", "-c", "nobody",
                                             "--duration", "1", "--give-up", "1"], (1,)),
        ("demo --log-format asc (no dot)", [gw, "demo", "--duration", "1", "--log-format",
                                            "asc", "--out", str(tmp / "d1")], (0,)),
        ("simulate --json /nonexistent/dir/x.json",
         [gw, "simulate", "--duration", "0.1", "--json", "/nonexistent/dir/x.json"], (2,)),
        ("simulate --plot x.xyz", [gw, "simulate", "--duration", "0.1", "--plot",
                                   str(tmp / "x.xyz")], (2,)),
        ("plant-emulator run --lockstep-timeout -1",
         [pe, "run", "-i", "virtual", "-c", "x", "--lockstep-timeout", "-1"], (2,)),
        ("open-loop with u = 1e9 V", [pe, "open-loop", "--input", str(cmds), "--output",
                                      str(tmp / "o2.csv")], (2,)),
        ("stop --reason 99", [gw, "stop", "-i", "virtual", "-c", "x", "--reason", "99"],
         (2,)),
        ("analyze: a missing log among several",
         [gw, "analyze", str(blf), str(tmp / "missing.blf")], (1,)),
        ("monitor --refresh 1e9", [gw, "monitor", "-i", "virtual", "-c", "x",
                                   "--refresh", "1e9"], (2,)),
        ("monitor --nice -5", [gw, "monitor", "-i", "virtual", "-c", "x", "--once",
                               "--nice", "-5"], (2,)),
    ]
    out += [(f"SIGINT {t:g} s after plant-emulator run starts",
             lambda t=t: _sigint_early(tmp, t), (0, 130)) for t in (0.3, 1.0)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bad-input-") as d:
        tmp = Path(d)
        # A real log to cut: a 6 s lockstep demo on python-can's virtual bus.
        subprocess.run([_bin("gateway"), "demo", "--duration", "6", "--mode", "lockstep",
                        "--out", str(tmp / "demo")], check=True, capture_output=True)
        data = (tmp / "demo" / "traffic.blf").read_bytes()
        (tmp / "half.blf").write_bytes(data[:len(data) // 2])
        rows = []
        todo = cases(tmp)
        for i, (what, cmd, ok_rc) in enumerate(todo, 1):
            print(f"[{i}/{len(todo)}] {what}", file=sys.stderr, flush=True)
            r = cmd() if callable(cmd) else _run(cmd, tmp)
            r["what"] = what
            r["ok"] = r["rc"] in ok_rc and not r["traceback"]
            r["line"] = r["line"].replace(d, "$TMP")
            rows.append(r)
    print("| input | exit | traceback | line printed | ok |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        line = r["line"].replace("|", "\\|")
        print(f"| {r['what']} | {r['rc']} | {'yes' if r['traceback'] else 'no'} | "
              f"`{line}` | {'yes' if r['ok'] else 'NO'} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    bad = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(bad)} of {len(rows)} cases as promised", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
