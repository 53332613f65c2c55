"""The ``dslam`` command: one program, one subcommand per job.

Each subcommand lives in a module of this package that defines ``register(subparsers)``; that
function adds its parser and sets ``func`` to a handler taking the parsed arguments. Modules
import their heavy dependencies (torch, numba) inside the handler, so ``dslam --help`` is fast.
Handlers parse, load, call one library function and print or write: no algorithms here.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from dslam import __version__

#: Subcommand modules, in the order ``dslam --help`` lists them.
COMMAND_MODULES = ("sim", "data", "train", "vo", "place", "eval", "node", "merge", "slam", "quantize", "bench", "demo", "export")

#: Errors that are the user's input, reported in one line without a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (FileNotFoundError, NotADirectoryError, ValueError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dslam",
        description="Multi-robot monocular visual SLAM with CNN odometry and NetVLAD place recognition.",
    )
    parser.add_argument("--version", action="version", version=f"dslam {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        if args.debug:
            raise
        print(f"dslam {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dslam {args.command}: interrupted", file=sys.stderr)
        return 130
