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
    assert "--bf16" in text and "it was 13% faster" in text


DELETED_TRAIN_FLAGS = ("--preset", "--brake-lookahead", "--lr-decay-updates", "--lr-final", "--shift-pixels",
                       "--imitation-balance", "--aux-rays", "--aux-range", "--aux-weight", "--goal-stack",
                       "--weight-averages", "--snapshot-minutes", "--teacher-repulsion-gain", "--teacher-extra-margin",
                       "--teacher-swirl", "--teacher-view-deg", "--teacher-memory", "--teacher-cone-deg")
"""Training settings measured as no gain or worse, deleted (docs/lab-notes/training-rounds.md keeps them), and
the presets that became tello_npe/configs/train/*.toml."""


def test_train_help_lists_no_deleted_setting_and_names_the_recipes():
    text = dict(_all_helps(cli.build_parser("train"), "tello-npe"))["tello-npe train"]
    flags = {word.strip("[],") for word in text.split() if word.startswith(("--", "[--"))}
    assert not [f for f in DELETED_TRAIN_FLAGS if f in flags or f"[{f}" in text or f"{f} " in text]
    text = " ".join(text.split())
    assert "--config NAME_OR_PATH" in text
    assert "(bc, d3qn, d3qn_lfd, guided, nominal, npe_apf, npe_paper, paper, ppo, routed, shipped)" in text
    assert "--method {imitation,npe,d3qn,ppo,bc,d3qn-lfd,apf}" in text


def test_eval_help_keeps_the_teachers_view_but_not_the_wide_berth():
    text = dict(_all_helps(cli.build_parser("eval"), "tello-npe"))["tello-npe eval"]
    assert "--teacher-view-deg" in text and "--teacher-memory" in text and "--teacher-escape" in text
    assert not any(f in text for f in ("--teacher-repulsion-gain", "--teacher-extra-margin", "--teacher-swirl",
                                       "--teacher-cone-deg", "seen-routed"))
