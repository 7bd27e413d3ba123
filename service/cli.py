"""The ``imagine`` command line: one entry point, one module per subcommand.

Each subcommand module exposes ``register(subparsers)`` which adds its parser and sets
``func=callable(args) -> int``. Errors a user can fix (bad paths, bad values) are raised as
``CliError``/``ValueError``/``FileNotFoundError`` and printed as one line, exit code 2.
``CliError`` and the argparse helpers live in ``perception.cli_util`` (the library's subcommand
modules must not import the service); they are re-exported here.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from perception.cli_util import CliError, positive_int

__all__ = ["main", "CliError", "SUBCOMMAND_MODULES", "positive_int"]


# Modules that provide subcommands, in the order ``imagine --help`` lists them.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "planning.cli",  # eval-planning
    "perception.cli",  # dataset
    "service.cli_commands",  # serve, client
    "service.ros.cli",  # ros, bag
    "perception.synth.cli",  # synth
    "perception.inpainting.cli",  # train, eval-inpaint, inpaint
    "perception.inpainting.cli_export",  # export
    "perception.segmentation.cli",  # train-seg
    "perception.stereo.cli",  # eval-stereo
    "planning.cli_reproduce",  # reproduce
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="imagine",
        description=(
            "Planning by imagining: turn a stereo pair or lidar scan into a semantic BEV map, "
            "inpaint what the sensor could not see, and plan through it."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("imagine: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        print(f"imagine {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
