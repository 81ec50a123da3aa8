"""WxH options of the command line: a negative or garbled size gets the option's own message, not
argparse's "expected one argument" (which it says for any argument that starts with '-' and is not a
negative number)."""

from __future__ import annotations

import argparse
import re

import pytest

from tdc_jax.cli import _parse_size, build_parser


def _size_options() -> list[tuple[str, str]]:
    """(subcommand, option) of every option that takes WxH."""
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [
        (name, action.option_strings[0])
        for name, parser in sub.choices.items()
        for action in parser._actions
        if action.type is _parse_size
    ]


def test_render_takes_a_size():
    assert ("render", "--size") in _size_options()


@pytest.mark.parametrize("command, option", _size_options())
@pytest.mark.parametrize(
    "value, message",
    [
        ("-64x48", "size must be positive, got '-64x48'"),
        ("64x-48", "size must be positive, got '64x-48'"),
        ("0x48", "size must be positive, got '0x48'"),
        ("-64", r"size must look like 160x120 \(WxH\), got '-64'"),
        ("-6.4x4", r"size must look like 160x120 \(WxH\), got '-6.4x4'"),
        ("64by48", r"size must look like 160x120 \(WxH\), got '64by48'"),
        ("64x48x2", r"size must look like 160x120 \(WxH\), got '64x48x2'"),
    ],
)
def test_a_bad_size_is_named_with_its_option(command, option, value, message, capsys):
    with pytest.raises(SystemExit) as exited:
        build_parser().parse_args([command, option, value])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: " in err and "expected one argument" not in err
    assert re.search(message, err), err


def test_an_option_after_a_size_flag_is_still_an_option(capsys):
    # Only arguments that start with '-' and a digit became values: a missing size is still reported.
    with pytest.raises(SystemExit):
        build_parser().parse_args(["render", "--size", "--out", "x"])
    assert "argument --size: expected one argument" in capsys.readouterr().err
