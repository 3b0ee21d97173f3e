"""MkDocs hook: the CLI reference page, generated at build time from the argparse parsers.

``gateway.cli.build_parser`` and ``plant_emulator.cli.build_parser`` are imported and every
subcommand's ``--help`` is written into ``reference/cli.md``, so the page cannot go stale:
a new subcommand or option is on it at the next build. The page is not a file in
``docs/``; it exists only in the build (``mkdocs.yml`` names it in ``nav``).
"""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Iterator

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

#: Where the page goes, relative to ``docs/``.
CLI_PAGE = "reference/cli.md"
#: The console scripts of ``pyproject.toml`` and the module whose ``build_parser()`` makes
#: each one's parser.
PROGRAMS = (("gateway", "gateway.cli"), ("plant-emulator", "plant_emulator.cli"))
#: Width of the help text (argparse reads ``COLUMNS``), fixed so that the page does not
#: depend on the terminal the build runs in.
HELP_WIDTH = 80


def subcommands(parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Yield ``(name, parser)`` for each subcommand of ``parser``, in the order added."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def parsers() -> Iterator[tuple[str, argparse.ArgumentParser, list[tuple[str, argparse.ArgumentParser]]]]:
    """Yield ``(program, parser, subcommands)`` for each console script."""
    for program, module in PROGRAMS:
        parser = importlib.import_module(module).build_parser()
        yield program, parser, list(subcommands(parser))


def _help(parser: argparse.ArgumentParser) -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(HELP_WIDTH)
    try:
        return parser.format_help().rstrip()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def cli_markdown() -> str:
    """The CLI reference page's Markdown."""
    out = [
        "# Command line reference",
        "",
        "Generated from the programs' argparse parsers when the site is built "
        "(`docs/hooks.py`): each section is that command's `--help`. Both programs are also "
        "`python -m gateway` and `python -m plant_emulator`.",
        "",
    ]
    for program, parser, subs in parsers():
        out += [f"## `{program}`", "", "```text", _help(parser), "```", ""]
        for name, sub in subs:
            out += [f"### `{program} {name}`", "", "```text", _help(sub), "```", ""]
    return "\n".join(out)


def on_files(files: Files, config: MkDocsConfig) -> Files:
    """Add the generated CLI reference page to the build."""
    files.append(File.generated(config, CLI_PAGE, content=cli_markdown()))
    return files
