"""What the command line's commands share: argument types that name what a bad value should be, the
options several commands take, and the errors printed as one line."""

from __future__ import annotations

import argparse
from pathlib import Path


def number(kind, low, what: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < low or (kind is float and value != value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return value

    return parse


POSITIVE = number(int, 1, "a positive integer")
NON_NEGATIVE = number(int, 0, "an integer >= 0")
POSITIVE_FLOAT = number(float, 1e-12, "a positive number")


def float_list(text: str, what: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, comma-separated, got {text!r}") from None
    if any(not v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"must be {what}, none negative, got {text!r}")
    return values


def weights(text: str) -> list[float]:
    values = float_list(text, "weights")
    if not sum(values) > 0:
        raise argparse.ArgumentTypeError(f"needs at least one positive weight, got {text!r}")
    return values


def three_floats(text: str) -> list[float]:
    values = float_list(text, "three numbers (wrist position m, wrist rotation deg, fingertips m)")
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"takes three numbers (wrist position m, wrist rotation deg, fingertips m), "
                                         f"got {text!r}")
    return values


def port(text: str) -> int:
    port = POSITIVE(text)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"must be a port number (1-65535), got {port}")
    return port


class UserError(Exception):
    """A mistake in what the user asked for; the command line prints it as one line."""


# Errors that mean "the input was wrong", not "the program is broken": printed as one line, exit 2.
USER_ERRORS = (UserError, ValueError, FileNotFoundError, NotADirectoryError, PermissionError, ConnectionError,
               TimeoutError)


def executor_options(parser, what: str) -> None:
    parser.add_argument("--executor", choices=["local", "ray"], default="local",
                        help=f"who runs {what} (ray: pip install 'unidex-bench[ray]')")
    parser.add_argument("--address", default=None, help="--executor ray: the cluster's address ('auto': the one "
                        "running on this machine; default: a new local cluster)")


def references_option(parser, default_help: str) -> None:
    from unidex_bench.references.sets import describe_reference_sets

    parser.add_argument("--references", default=None, metavar="NAME|FOLDER",
                        help=f"the reference set: {describe_reference_sets()}, or a folder of references "
                        f"(.npz + .json, e.g. from `references dexycb`); default: {default_help}")


def rebuild_board(out: Path) -> None:
    """The board pages of ``out`` from its run files, after an evaluation wrote one there."""
    from unidex_bench.leaderboards.board import rebuild

    readme, page = rebuild(out)
    print(f"leaderboard {readme}, {page}")
