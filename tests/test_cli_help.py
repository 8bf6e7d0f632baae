"""Every ``--help`` a newcomer may type prints: the top level and each sub-command, of both CLIs."""

from __future__ import annotations

import argparse

import pytest

import prism.cli
import remembench.cli


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


@pytest.mark.parametrize("build", [prism.cli.build_parser, remembench.cli.build_parser], ids=["prism", "remembench"])
def test_every_help_text_formats(build):
    parsers = list(_parsers(build()))
    assert len(parsers) > 3
    for path, parser in parsers:
        text = parser.format_help()  # a stray "%" in a help string breaks this (argparse %-formats them)
        assert text.startswith("usage:"), path
