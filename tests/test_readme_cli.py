"""The README's command-line reference and the commands' --help agree, and the names the help
texts list are the library's own."""

import argparse
import re
from pathlib import Path

import pytest

from predcomp import cli

REPO = Path(__file__).resolve().parents[1]


def _reference() -> dict[tuple[str, ...], set[str]]:
    """README reference: command path -> the long options its entry names."""
    text = (REPO / "README.md").read_text()
    block = text.split("## Command-line reference", 1)[1].split("```", 2)[1]
    entries: dict[tuple[str, ...], set[str]] = {}
    current = None
    parser = cli.build_parser()
    commands = _subparsers(parser)
    for line in block.splitlines():
        if line.startswith("predcomp "):
            words = line.split()[1:]
            path = (words[0],)
            if words[0] in commands and _subparsers(commands[words[0]]) and len(words) > 1:
                path = (words[0], words[1])
            current = entries.setdefault(path, set())
        if current is not None:
            current |= set(re.findall(r"(?<![\w-])--[A-Za-z][A-Za-z0-9-]*", line.split("  ")[0] if not
                                      line.startswith(" ") else line))
    return entries


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {o for a in parser._actions for o in a.option_strings if o.startswith("--") and o != "--help"}


def _all_commands() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    out = {}
    for name, sub in _subparsers(cli.build_parser()).items():
        nested = _subparsers(sub)
        if nested:
            out.update({(name, n): p for n, p in nested.items()})
        else:
            out[(name,)] = sub
    return out


def test_every_command_is_in_the_reference_with_its_options():
    reference = _reference()
    commands = _all_commands()
    assert set(reference) == set(commands)
    for path, parser in commands.items():
        assert reference[path] == _options(parser), " ".join(path)


@pytest.mark.parametrize("path", sorted(_all_commands()))
def test_help_prints_without_format_residue(path, capsys):
    with pytest.raises(SystemExit):
        cli.main([*path, "--help"])
    out = capsys.readouterr().out
    assert "%%" not in out and "usage: predcomp" in out


def test_the_help_lists_are_the_library_tables():
    from predcomp.control.controllers import CONTROLLERS
    from predcomp.experiments.contexts import DEFAULT_CONTEXTS
    from predcomp.experiments.evaluate import STACKS
    from predcomp.learning.features import FEATURE_SETS

    assert cli.CONTROLLER_NAMES == tuple(CONTROLLERS)
    assert cli.DEFAULT_CONTEXT_NAMES == tuple(DEFAULT_CONTEXTS)
    assert cli.FEATURE_SET_NAMES == tuple(FEATURE_SETS)
    assert cli.EVALUATED_STACKS == tuple(STACKS)
    readme = (REPO / "README.md").read_text()
    controllers = readme.split("- Controllers:", 1)[1].split("\n- ", 1)[0]
    assert [c for c in CONTROLLERS if f"`{c}`" not in controllers] == []
