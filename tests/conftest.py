import os
import pathlib

import pytest


@pytest.fixture(autouse=True)
def _priority_kept():
    """``gateway monitor`` lowers its own CPU priority (``--nice``, 10 by default), and a
    test that runs it in-process lowers pytest's with it, for good: beside two CPU hogs
    the rest of the suite then ran at nice 19 and timed out. Put back after each test
    where this process may (root, CAP_SYS_NICE); elsewhere it stays as it went."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    yield
    if os.getpriority(os.PRIO_PROCESS, 0) != before:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, before)
        except OSError:
            pass


def _vcan_up() -> bool:
    try:
        return bool(int(pathlib.Path("/sys/class/net/vcan0/flags").read_text(), 16) & 1)
    except (OSError, ValueError):
        return False


def pytest_collection_modifyitems(config, items):
    if _vcan_up():
        return
    skip = pytest.mark.skip(reason="needs vcan0: run tests/vm/run_vcan.sh (boots a VM here)")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)
