"""Entry point of the ``llampc`` console script.

Each command lives in its own module of this package exposing ``register(subparsers)``, which
adds a sub-parser whose ``func(args) -> int`` runs the command. Bad user input
(:class:`~llampc.errors.LlampcInputError`) is reported on one line, exit code 2, no traceback.
``llampc`` without a command prints the help and exits with code 2 (a usage error: nothing ran).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..errors import LlampcInputError

COMMANDS = ("race", "track", "bench", "reproduce")
"""Command modules, in the order ``--help`` lists them."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line ``llampc: error: ...`` (exit 2)."""

    def error(self, message):
        self.exit(2, f"llampc: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="llampc", description="LLA-MPC: adaptive model-predictive racing under changing grip.",
        epilog="Without a command llampc prints this help (exit code 2). Start with: llampc race")
    parser.add_argument("--version", action="version", version=f"llampc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"{__package__}.{name}")
        except ModuleNotFoundError as e:  # a command whose module is not part of this build
            if e.name != f"{__package__}.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors (already printed on one line)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    if getattr(args, "func", None) is None:  # no command: say what there is, run nothing
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except LlampcInputError as e:
        print(f"llampc: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except MemoryError:
        print("llampc: error: out of memory (try a smaller --bank-size or --window)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("llampc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
