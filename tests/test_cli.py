"""The ``dslam`` command as a whole: every subcommand documents itself, bad arguments fail clearly."""
import argparse

import pytest

from dslam.cli import COMMAND_MODULES, build_parser, main
from dslam.cli._args import frame_range, image_size


def _command_names() -> list[str]:
    parser = build_parser()
    return list(next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices)


COMMANDS = _command_names()


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert len(COMMANDS) >= len(COMMAND_MODULES)  # every module registers at least one command
    for name in COMMANDS:
        assert name in text


@pytest.mark.parametrize("name", COMMANDS)
def test_every_subcommand_has_help_for_every_option(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    parsers = [sub] + [
        p for a in sub._actions if isinstance(a, argparse._SubParsersAction) for p in a.choices.values()
    ]
    for p in parsers:
        for action in p._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, f"dslam {name}: option {action.option_strings} has no help text"


def test_argument_types():
    assert image_size("608x160") == (608, 160)
    assert frame_range("0:200") == (0, 200)
    assert frame_range(":200") == (None, 200)
    assert frame_range("100:") == (100, None)
    for bad in ("608", "axb", "4x4"):
        with pytest.raises(argparse.ArgumentTypeError):
            image_size(bad)
    for bad in ("5", "5:2", "-1:3", "a:b"):
        with pytest.raises(argparse.ArgumentTypeError):
            frame_range(bad)


def test_user_error_is_one_line(tmp_path, capsys):
    code = main(["eval", "odometry", "--gt", str(tmp_path / "missing.txt"), "--est", str(tmp_path / "x.txt")])
    assert code == 2
    err = capsys.readouterr().err
    assert "missing.txt" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
