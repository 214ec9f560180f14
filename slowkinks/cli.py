"""The ``slowkinks`` command line.

Each subcommand lives in a small ``_cmd_*`` function; bad input raises ``InputError`` (or a
library ``ValueError`` subclass listed in ``_INPUT_ERRORS``) and becomes exit status 2 with one
line on stderr.
"""

from __future__ import annotations

import argparse
import sys

from slowkinks import __version__
from slowkinks.errors import InputError

_INPUT_ERRORS: tuple[type[BaseException], ...] = (InputError,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slowkinks",
        description="Test-bench videos of viscoelastic kirigami to panel angles, strains, "
        "snap events, kink speeds and fitted truss/chain models.",
    )
    parser.add_argument("--version", action="version", version=f"slowkinks {__version__}")
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except _INPUT_ERRORS as exc:
        print(f"slowkinks: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
