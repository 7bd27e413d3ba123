"""Small argparse helpers shared by every ``imagine`` subcommand module.

They live in the library (not in ``service.cli``) so that the subcommand modules of
``perception`` and ``planning`` do not import the service; ``service.cli`` re-exports them.
Nothing here may import a heavy library: ``imagine --help`` builds every parser.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeVar

__all__ = ["CliError", "at_least", "positive_int"]

N = TypeVar("N", int, float)


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def at_least(kind: Callable[[str], N], minimum: N) -> Callable[[str], N]:
    """argparse type factory: a number parsed by ``kind`` (``int`` or ``float``), >= ``minimum``."""

    def parse(text: str) -> N:
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value

    return parse


positive_int: Callable[[str], int] = at_least(int, 1)
"""argparse type: an integer >= 1."""
