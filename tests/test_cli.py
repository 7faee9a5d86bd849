"""Every `tello-npe` command's --help renders (argparse %-formats help text: a stray "%" breaks it)."""

from __future__ import annotations

import argparse

import pytest

from tello_npe import cli


def _all_helps(parser: argparse.ArgumentParser, path: str):
    """(command path, formatted help) for the parser and every nested subcommand."""
    yield path, parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _all_helps(sub, f"{path} {name}")


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_help_renders_and_lists_its_options(command):
    parser = cli.build_parser(command)
    helps = dict(_all_helps(parser, "tello-npe"))
    own = helps[f"tello-npe {command}"]
    assert "usage: tello-npe " + command in own
    # every subcommand, nested ones included, formatted without error and says how to ask for help
    assert all("-h, --help" in text for text in helps.values()), [p for p, t in helps.items() if "-h" not in t]


def test_train_help_shows_a_percent_from_a_settings_docstring():
    text = dict(_all_helps(cli.build_parser("train"), "tello-npe"))["tello-npe train"]
    text = " ".join(text.split())  # argparse wraps lines
    assert "--bf16" in text and "13% off an update" in text
