"""The ``cosim`` command line.

Bad input ends with exit status 2 and one line ``cosim: error: ...`` naming
the dotted key or argument; nothing is left half-written. Every command runs
inside one error boundary (:mod:`~cosim.cli.boundary`, which documents every
exit status; ``--debug`` or ``COSIM_DEBUG=1`` shows tracebacks).

One module per group of subcommands, each registering its parsers:
:mod:`~cosim.cli.run` (``bounds``, ``run``, ``keys``), :mod:`~cosim.cli.replay`
(``replay``), :mod:`~cosim.cli.validate` (``validate``, ``report``);
:mod:`~cosim.cli.output` prints; :mod:`~cosim.cli.paths` checks output paths.
The command line may import any part of cosim; no part of cosim imports it
(``cosim/__main__.py`` aside). This module imports the subcommands (numpy,
CasADi, ...) only inside :func:`main`, after the signal handlers are set.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from cosim.cli.boundary import early_handlers, guarded
from cosim.errors import UsageError
from cosim.fmt import abridged
from cosim.version import __version__

__all__ = ["UsageError", "build_parser", "main", "print_json"]


def _arg(text: str) -> str:
    """A command-line word as an error line names it: as is, or quoted (``repr``) if it is
    empty or holds a space, so that the line still starts with one word; beyond 80
    characters by its first 48 and ``...``, as :func:`cosim.scenario_keys.shown` names a
    key."""
    if len(text) > 80:
        return _arg(text[:48]) + "..."
    return text if text and not any(c.isspace() for c in text) else repr(text)


class _Parser(argparse.ArgumentParser):
    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:
        """As argparse's, but a word that no parser takes is refused naming the word and
        the subcommand (``--bogus: unrecognized argument of cosim replay``)."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            command = getattr(ns, "command", None)
            where = f"{self.prog} {command}" if command else self.prog
            more = f" (and {len(extras) - 1} more: {abridged(' '.join(extras[1:]))})" \
                if len(extras) > 1 else ""
            raise UsageError(f"{_arg(extras[0])}: unrecognized argument of {where}{more}")
        return ns

    def error(self, message: str) -> NoReturn:  # one line, no usage dump
        """argparse's complaint as one line naming the argument first, as cosim's own checks
        do: ``--port: invalid int value: 'abc'``, ``scenario: required by cosim bounds``,
        ``--js: ambiguous option of cosim run, could match --json``."""
        named = re.match(r"argument ([^:]+): (.*)", message)
        if named:
            raise UsageError(f"{named[1].split('/')[0]}: {named[2]}")
        required = re.match(r"the following arguments are required: (.*)", message)
        if required:
            names = required[1].split(", ")
            more = f" (and {', '.join(names[1:])})" if len(names) > 1 else ""
            choices = next((f", one of {', '.join(a.choices)}" for a in self._actions
                            if names[0] == a.dest and isinstance(a.choices, dict)), "")
            raise UsageError(f"{names[0]}: required by {self.prog}{more}{choices}")
        ambiguous = re.match(r"ambiguous option: (\S+) could match (.*)", message)
        if ambiguous:
            raise UsageError(f"{_arg(ambiguous[1].split('=')[0])}: ambiguous option of "
                             f"{self.prog}, could match {ambiguous[2]}")
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    from cosim.cli import replay, run, validate

    p = _Parser(prog="cosim", description="Network-control co-simulator of wireless "
                "industrial control loops (finite-blocklength links, P1 receding horizon).")
    p.add_argument("--version", action="version", version=f"cosim {__version__}")
    p.add_argument("--debug", action="store_true",
                   help="print the traceback of an error (also: COSIM_DEBUG=1); "
                        "anywhere on the command line")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run.add_bounds_parser(sub)
    run.add_run_parser(sub)
    replay.add_parser(sub)
    validate.add_validate_parser(sub)
    validate.add_report_parser(sub)
    run.add_keys_parser(sub)
    return p


def _command(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status.

    Without ``argv`` (the program itself) SIGINT/SIGTERM end it at once until
    the command starts, and are ignored once its output is written; with
    ``argv`` (an in-process call) the caller's handlers are restored.
    """
    process = argv is None
    if process:
        early_handlers()
    return guarded(list(sys.argv[1:] if argv is None else argv), _command, process=process)


def __getattr__(name: str) -> Any:
    if name == "print_json":
        from cosim.cli.output import print_json

        return print_json
    raise AttributeError(f"module 'cosim.cli' has no attribute {name!r}")
