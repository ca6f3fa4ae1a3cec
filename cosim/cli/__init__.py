"""The ``cosim`` command line.

Bad input ends with exit status 2 and one line ``cosim: error: ...`` naming
the dotted key or argument; nothing is left half-written.

One module per group of subcommands, each registering its parsers:
:mod:`~cosim.cli.run` (``bounds``, ``run``, ``keys``), :mod:`~cosim.cli.replay`
(``replay``), :mod:`~cosim.cli.validate` (``validate``, ``report``);
:mod:`~cosim.cli.output` prints. The command line may import any part of
cosim; no part of cosim imports it (``cosim/__main__.py`` aside).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from cosim.cli import replay, run, validate
from cosim.cli.output import print_json
from cosim.errors import LogError, ScenarioError, UsageError
from cosim.version import __version__

__all__ = ["UsageError", "build_parser", "main", "print_json"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    p = _Parser(prog="cosim", description="Network-control co-simulator of wireless "
                "industrial control loops (finite-blocklength links, P1 receding horizon).")
    p.add_argument("--version", action="version", version=f"cosim {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run.add_bounds_parser(sub)
    run.add_run_parser(sub)
    replay.add_parser(sub)
    validate.add_validate_parser(sub)
    validate.add_report_parser(sub)
    run.add_keys_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args) or 0)
    except (UsageError, ScenarioError, LogError) as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cosim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (| head): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout
        return 141
