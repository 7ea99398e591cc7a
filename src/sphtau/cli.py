"""The ``sphtau`` command line: a thin layer of subcommands over the Python API.

Each subcommand lives in ``sphtau.commands.<name>`` and exposes ``register(subparsers)``,
which adds its parser and sets ``func(args) -> int``. Errors in user input are printed as one
line (``sphtau: error: ...``) with exit status 2; ``--debug`` shows the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys

from .errors import InputError

COMMANDS = ["demo", "tau", "compare", "plot", "series", "sim", "warmup"]  # modules in sphtau.commands, in the order shown by --help


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``sphtau: error: ...`` and where to find help), exit 2;
    its subparsers are of this class too (argparse makes them of the parent's type)."""

    def error(self, message):
        self.exit(2, f"sphtau: error: {self.prog}: {message} (usage: see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = OneLineParser(prog="sphtau", description="Optical depth through SPH particle clouds from a point source.")
    parser.add_argument("--version", action="version", version=f"sphtau {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f".commands.{name}", __package__).register(sub)
    return parser


def main(argv=None) -> int:
    """Run the command line ``argv`` (default: sys.argv). Ctrl-C gives exit 130 with one line wherever it lands;
    run as the process itself (argv None), an interrupt after the command has finished (its outputs complete) is
    ignored, so the exit status is the command's."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("sphtau: interrupted", file=sys.stderr)
        return 130
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = int(args.func(args) or 0)
        if argv is None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        return rc
    except (InputError, FileNotFoundError, FileExistsError, IsADirectoryError) as exc:
        if args.debug:
            raise
        print(f"sphtau: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sphtau: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # unexpected: one line unless --debug
        if args.debug:
            raise
        print(f"sphtau: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
