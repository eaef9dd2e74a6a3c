"""``unidex-bench`` command line (``DESCRIPTION`` says what its errors look like).

One module per group of commands (``data``, ``evaluation``, ``training``, ``boards``, ``hardware``), each
adding its parsers with the function that runs them; what they share is in ``options``.
"""

from __future__ import annotations

import argparse
import sys

from unidex_bench.cli import boards, data, evaluation, hardware, training
from unidex_bench.cli.options import USER_ERRORS


DESCRIPTION = """``unidex-bench`` command line.

User mistakes (an unknown object, a missing file, an unreachable server) end in one
``unidex-bench: error: ...`` line and exit status 2; ``--debug`` shows the traceback instead."""


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    tool = argv[1:2] == ["replay-trajectory"] and argv[:1] == ["--debug"]
    if argv[:1] == ["replay-trajectory"] or tool:  # its arguments are ManiSkill's tool's own
        return data.replay_trajectory(argv[2:] if tool else argv[1:])
    parser = argparse.ArgumentParser(prog="unidex-bench", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks for errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (data, evaluation, training, boards, hardware):
        group.add_commands(sub)
    args = parser.parse_args(argv)
    try:
        return args.command_handler(args)
    except USER_ERRORS as e:
        if args.debug:
            raise
        print(f"unidex-bench: error: {e}", file=sys.stderr)
        return 2
