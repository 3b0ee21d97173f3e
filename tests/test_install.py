"""The installed packages: their data found as package data, and a read-only install."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_contract_files_are_package_data():
    import hydraulic_hil_dbc
    from gateway import codec, profile
    from plant_emulator import cia408
    from plant_emulator import codec as plant_codec

    for path in (codec.DEFAULT_DBC, profile.DEFAULT_PROFILE, plant_codec.DEFAULT_DBC,
                 cia408.DEFAULT_EDS):
        assert path.parent == hydraulic_hil_dbc.DBC_DIR and path.is_file()
    text = (ROOT / "pyproject.toml").read_text()
    assert 'hydraulic_hil_dbc = ["*.dbc", "*.toml", "*.eds"]' in text


def test_a_read_only_install_compiles_without_its_cache(tmp_path):
    """The packages on a read-only file system with a read-only home (a container): numba
    cannot cache next to them, so its cache goes to a temporary folder, with a warning,
    and the closed loop runs."""
    if shutil.which("unshare") is None or os.geteuid() != 0:
        pytest.skip("needs root and unshare for a read-only bind mount")
    site = tmp_path / "site"
    for name, src in (("gateway", "gateway"), ("plant_emulator", "plant_emulator"),
                      ("hydraulic_hil_dbc", "dbc")):
        shutil.copytree(ROOT / src, site / name, ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "numba-cache"
    code = ("import warnings, sys; from gateway.cli import main; "
            "sys.exit(main(['simulate', '--duration', '0.5']))")
    script = (f"mount --bind {site} {site} && mount -o remount,ro,bind {site} && "
              f"cd {site} && {sys.executable} -c \"{code}\"")
    env = {**os.environ, "PYTHONPATH": str(site), "HOME": str(site / "home"),
           "XDG_CACHE_HOME": "", "TMPDIR": str(cache.parent)}
    env.pop("NUMBA_CACHE_DIR", None)
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -m not permitted here: {probe.stderr.decode().strip()}")
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "read-only: numba caches compiled code in" in r.stderr
    assert "Traceback" not in r.stderr
    assert "max |e|" in r.stdout
    assert list((cache.parent).glob("hydraulic-hil-numba-*/*"))  # it did cache there
