"""The documentation: README.md's contract with CI, its links, and the MkDocs site.

The site test builds ``mkdocs.yml`` with ``--strict`` into a temporary folder and checks
that every page of ``nav`` was produced and that the generated CLI reference has every
subcommand of ``gateway`` and ``plant-emulator``. It is skipped where the ``docs`` extra
(``pip install -e '.[docs]'``) is not installed.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _table(text: str, header: str) -> list[str]:
    """The rows of the Markdown table whose header row starts with ``header``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    return rows


def test_readme_has_the_test_commands():
    """CI (.ci/run) runs "the test command written in README.md"; the fast one is there too."""
    readme = (ROOT / "README.md").read_text()
    lines = readme.splitlines()
    assert "bash tests/run.sh" in lines
    assert any(".venv/bin/pip install -e '.[test]'" in line
               and '.venv/bin/pytest -m "not vcan"' in line for line in lines)
    assert "bash tests/run.sh -q" in (ROOT / ".ci" / "run").read_text()
    assert len(lines) <= 150


def test_readme_links_exist():
    readme = (ROOT / "README.md").read_text()
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme)
    assert any(t.startswith("docs/") for t in targets)
    for target in targets:
        if "://" in target:
            continue
        assert (ROOT / target).exists(), target


def test_readme_result_table_is_the_results_page_table():
    """The README repeats the headline table of docs/results.md: the two must agree."""
    header = "| case | controller | sensing |"
    readme = _table((ROOT / "README.md").read_text(), header)
    results = _table((ROOT / "docs" / "results.md").read_text(), header)
    assert len(readme) > 3
    assert readme == results, "update the result table in README.md and docs/results.md alike"


def _nav_pages(nav) -> list[tuple[str, str]]:
    """(title, page) for every page in mkdocs.yml's nav, depth first."""
    pages = []
    for entry in nav:
        if isinstance(entry, str):
            pages.append((entry, entry))
            continue
        for title, value in entry.items():
            if isinstance(value, list):
                pages += _nav_pages(value)
            else:
                pages.append((title, value))
    return pages


def _built_path(site: Path, page: str) -> Path:
    """Where mkdocs (use_directory_urls) writes ``page``."""
    stem = page[: -len(".md")]
    if stem == "index" or stem.endswith("/index"):
        return site / stem.removesuffix("index") / "index.html"
    return site / stem / "index.html"


def _subcommands(parser: argparse.ArgumentParser) -> list[str]:
    names = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            names += list(action.choices)
    return names


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built with --strict (any warning fails the build)."""
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python",
                   "mdx_truly_sane_lists"):
        pytest.importorskip(module, reason="the docs extra: pip install -e '.[docs]'")
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "WARNING" not in result.stderr, result.stderr
    return out


def test_every_nav_page_is_built(site: Path):
    import yaml

    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    pages = _nav_pages(config["nav"])
    assert len(pages) >= 11
    for title, page in pages:
        html_path = _built_path(site, page)
        assert html_path.is_file(), f"{page} ({title}) was not built"
        html = html_path.read_text()
        assert "<title>" in html and 'class="md-nav' in html, page
        assert "<h1" in html, page
    for figure in ("diarc-vs-darc-ideal.png", "real-machine-realistic.png", "loop-periods.png"):
        assert (site / figure).is_file()
    assert not (site / "hooks.py").exists()


def test_api_reference_has_the_docstrings(site: Path):
    html = (site / "reference" / "api" / "gateway.controller" / "index.html").read_text()
    assert "BacksteppingLaw" in html and "Diarc" in html and "Darc" in html
    html = (site / "reference" / "api" / "plant_emulator.dynamics" / "index.html").read_text()
    assert 'class="doc doc-' in html


def test_cli_reference_has_every_subcommand(site: Path):
    import gateway.cli
    import plant_emulator.cli

    html = (site / "reference" / "cli" / "index.html").read_text()
    gateway_subcommands = _subcommands(gateway.cli.build_parser())
    emulator_subcommands = _subcommands(plant_emulator.cli.build_parser())
    assert {"simulate", "run", "check", "stop", "demo", "analyze", "sweep"} <= set(
        gateway_subcommands)
    assert {"open-loop", "run"} <= set(emulator_subcommands)
    for program, names in (("gateway", gateway_subcommands),
                           ("plant-emulator", emulator_subcommands)):
        assert f"usage: {program} [-h]" in html
        for name in names:
            assert f"usage: {program} {name}" in html, f"{program} {name}"
            assert f'id="{program}-{name}"' in html, f"{program} {name}: no section"
