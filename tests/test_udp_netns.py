"""Two processes over python-can's udp_multicast, in a network namespace of their own
(``tests/netns/udp_loop.sh``: only loopback there, so no multicast leaves it). Here,
without a CAN kernel, this is the real two-process loop; the bus echoes every frame to
its sender, which the gateway's log then holds twice."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from gateway.analysis import analyze_log

SCRIPT = Path(__file__).resolve().parent / "netns" / "udp_loop.sh"


def _can_unshare() -> bool:
    try:
        return subprocess.run(["unshare", "--net", "true"], capture_output=True,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


pytestmark = pytest.mark.skipif(not _can_unshare(),
                                reason="needs unshare --net (root or user namespaces)")


def test_lockstep_over_udp_multicast_and_its_log_analysed(tmp_path):
    run = subprocess.run(["bash", str(SCRIPT), str(tmp_path), "3", "lockstep"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, (run.stderr, (tmp_path / "gateway.log").read_text())
    report = json.loads((tmp_path / "report.json").read_text())
    loop = report["loop"]
    assert report["plant_clock"] == "lockstep" and loop["cycles"] == 3000
    assert loop["safe_state_entries"] == 0 and loop["crc_errors"] == 0
    plant = json.loads((tmp_path / "plant.json").read_text())
    assert plant["late_commands"] == 0
    # The gateway's own log (with the echoes) and a third listener's view of the bus
    # (python-can's can.logger; the plant answers a command before the gateway's
    # status and estimate frames of that cycle are out, so they interleave otherwise).
    own = analyze_log(str(tmp_path / "traffic.blf"))
    bus = analyze_log(str(tmp_path / "bus.log"))
    assert own.error is None and bus.error is None, (own.error, bus.error)
    s, b = own.analyses[0].summary(), bus.analyses[0].summary()
    assert s["samples"] == 3000 and b["samples"] >= 2990
    assert s["counts"]["repeated_gateway_frames"] > 3000  # the echoes, recognised
    assert s["online"]["reproduced"], s["online"]
    assert b["online"]["reproduced"], b["online"]
