import pathlib


import pytest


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
