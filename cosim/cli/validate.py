"""``cosim validate`` and ``cosim report``: argument parsers, commands, text output.

Wired into :mod:`cosim.cli` by ``add_validate_parser(sub)`` and
``add_report_parser(sub)``. Bad arguments raise
:class:`~cosim.errors.UsageError` (exit status 2, one line).

Environment: ``COSIM_FAIL_REPS`` injects failures for tests (see
:mod:`cosim.montecarlo.worker`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sqlite3
from typing import Any

from cosim.arguments import MAX_REPS, MAX_WORKERS, POSITIVE, REPS, WORKERS, option
from cosim.cli.output import note, print_json
from cosim.cli.paths import check_dir_target, check_file_target, writing
from cosim.errors import EngineError, StoreError, UsageError
from cosim.fmt import num, si
from cosim.montecarlo.address import check_address
from cosim.montecarlo.stats import value_unit
from cosim.montecarlo.store import DEFAULT_STORE, STORE_IS, check_store_file
from cosim.names import ENGINES


def add_validate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``validate`` to the ``cosim`` subparsers."""
    v = subparsers.add_parser(
        "validate", help="Monte Carlo validation: N seeded replications of every sweep point, "
        "stored in SQLite, bound-by-bound verdicts at 95 %%")
    v.add_argument("scenario", help="scenario TOML file (its [sweep] table gives the points)")
    v.add_argument("--reps", type=option("--reps", REPS), required=True, metavar="N",
                   help=f"replications per sweep point, 1..{MAX_REPS}")
    v.add_argument("--executor", choices=("local", "dask"), default=None,
                   help="local process pool (default) or Dask")
    v.add_argument("--engine", choices=ENGINES, default="simpy",
                   help="simulation engine of the replications: simpy (default) or vector "
                        "(numpy, open-loop scenarios only; the same records, much faster)")
    v.add_argument("--workers", type=option("--workers", WORKERS), default=None, metavar="K",
                   help=f"worker processes, 1..{MAX_WORKERS} (default: os.cpu_count()); at "
                        "most one per batch is started")
    v.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="address of an existing Dask scheduler (implies --executor dask; "
                        "default: a LocalCluster started and stopped by cosim)")
    v.add_argument("--store", default=DEFAULT_STORE, metavar="FILE",
                   help=f"SQLite store; a re-run reuses what it holds (default: {DEFAULT_STORE})")
    v.add_argument("--report", default=None, metavar="DIR",
                   help="also write index.html and summary.md to DIR")
    v.add_argument("--batch-size", type=option("--batch-size", POSITIVE), default=None,
                   metavar="B",
                   help="replications per batch, >= 1 (default: about 8 batches per worker, "
                        "<= 8)")
    v.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, value in TOML syntax; repeatable "
                        "(cosim keys lists the keys)")
    v.add_argument("--json", action="store_true",
                   help="print replications, reused, failed and per-point verdicts as JSON")
    v.set_defaults(func=cmd_validate)
    return v


def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``report`` to the ``cosim`` subparsers."""
    r = subparsers.add_parser("report", help="HTML and Markdown report of a validation store")
    r.add_argument("store", metavar="STORE", help="SQLite store written by cosim validate")
    r.add_argument("--out", required=True, metavar="DIR", help="directory for index.html, "
                   "summary.md and the figures")
    r.add_argument("--scenario", default=None, metavar="HASH",
                   help="only the scenario whose hash starts with HASH (default: all)")
    r.set_defaults(func=cmd_report)
    return r


class _Terminated(Exception):
    pass


def cmd_validate(args: argparse.Namespace) -> int:
    """``cosim validate``: run or resume the validation, print and report it."""
    from cosim import scenario
    from cosim.montecarlo.sweep import validate
    from cosim.montecarlo.worker import FAIL_ENV, parse_fail_spec

    executor = args.executor or ("dask" if args.scheduler else "local")
    if args.scheduler and executor != "dask":
        raise UsageError("--scheduler: needs --executor dask")
    try:
        parse_fail_spec(os.environ.get(FAIL_ENV))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if executor == "dask":
        from importlib.util import find_spec

        if find_spec("distributed") is None:
            raise UsageError("--executor dask: needs dask[distributed] (pip install 'cosim[dask]')")
    sc = scenario.load(args.scenario, args.overrides)
    engine = getattr(args, "engine", None) or "simpy"
    check_file_target("--store", args.store)
    if args.report:
        check_dir_target("--report", args.report)
    if args.scheduler:
        check_address(args.scheduler)

    def _term(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise _Terminated()

    old = signal.signal(signal.SIGTERM, _term)
    try:
        res = validate(sc, args.reps, executor=executor, workers=args.workers,
                       scheduler=args.scheduler, store=args.store, batch_size=args.batch_size,
                       engine=engine)
    except (KeyboardInterrupt, _Terminated) as exc:
        status = 143 if isinstance(exc, _Terminated) else 130
        note(f"cosim: interrupted; finished replications are kept in {args.store}: run the "
             "same command again to resume")
        return status
    except StoreError as exc:
        raise UsageError(f"--store: {exc}") from None
    except EngineError as exc:
        raise UsageError(f"--engine {engine}: {exc}") from None
    except sqlite3.OperationalError as exc:  # the store's disk is full, say
        with writing("--store", args.store):
            raise exc from None
    except OSError as exc:
        if args.scheduler:
            raise UsageError(f"--scheduler: cannot reach {args.scheduler} ({exc})") from None
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
    if args.report:
        from cosim.report.html import write_report

        with writing("--report", args.report):
            paths = write_report(args.store, args.report, scenario=res["scenario_hash"],
                                 reps=args.reps)
        where = f"report written to {paths['html']} and {paths['markdown']}"
        if args.json:
            note("cosim: " + where)
    if args.json:
        print_json(res)
    else:
        print_validation(res)
        if args.report:  # after the results it reports on
            print(where)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """``cosim report``: write the report of every scenario in a store."""
    from cosim.report.html import write_report

    if not os.path.lexists(args.store):
        raise UsageError(f"STORE: {args.store}: no such file ({STORE_IS})")
    try:
        check_store_file(args.store)  # a directory, a FIFO, another program's database
    except StoreError as exc:
        raise UsageError(f"STORE: {exc}") from None
    check_dir_target("--out", args.out)
    try:
        with writing("--out", args.out):
            paths = write_report(args.store, args.out, scenario=args.scenario)
    except StoreError as exc:
        raise UsageError(f"STORE: {exc}") from None
    except LookupError as exc:
        raise UsageError(f"--scenario: {exc}") from None
    print(f"report written to {paths['html']} and {paths['markdown']}")
    return 0


def print_validation(res: dict[str, Any]) -> None:
    """The human-readable form of a validation result."""
    n_points = len(res["points"])
    print(f"cosim validate: {res['scenario']} (hash {res['scenario_hash'][:12]}), "
          f"{n_points} point{'s' if n_points != 1 else ''} x {res['reps']} replications")
    print(f"  replications {res['replications']} (reused {res['reused']}, failed "
          f"{res['failed']}, retried {res['retried']}) on {res['executor']} x{res['workers']} "
          f"({_capped(res)}{res.get('engine', 'simpy')} engine) "
          f"in {res['wall_seconds']:.1f} s; store {res['store']}")
    for i, pt in enumerate(res["points"]):
        ov = ", ".join(f"{k} = {v}" for k, v in pt["overrides"].items()) or "base scenario"
        t = pt["tally"]
        loops = f", {pt['n_loops']} loops" if pt.get("n_loops") else ""
        print(f"  point {i} ({ov}{loops}): {t['holds']} holds, {t['violated']} violated, "
              f"{t['inconclusive']} inconclusive")
        loop = None
        width = max((len(_where(v)) for v in pt["verdicts"]), default=0)
        for v in pt["verdicts"]:
            if "loop" in v and v["loop"] != loop:  # a point of several loops: loop by loop
                loop = v["loop"]
                lt = {k: sum(1 for x in pt["verdicts"] if x.get("loop") == loop
                             and x["verdict"] == k) for k in ("holds", "violated", "inconclusive")}
                print(f"   loop {loop}: {lt['holds']} holds, {lt['violated']} violated, "
                      f"{lt['inconclusive']} inconclusive")
            u = value_unit(v["bound"])
            print(f"    {v['bound']:<16} {_where(v):<{width}} predicted "
                  f"{_value(v['predicted'], u):>11}  measured {_value(v['measured'], u):>11}  "
                  f"[{_value(v['ci_low'], u)}, {_value(v['ci_high'], u)}]"
                  f"  {v['verdict']}")


def _capped(res: dict[str, Any]) -> str:
    """``1 batch, of 64 workers; `` when fewer workers were started (one per batch) than
    ``workers_asked`` (``--workers``, or the cores), else ""."""
    asked, batches = res.get("workers_asked"), res.get("batches")
    if asked is None or batches is None or res["workers"] >= asked:
        return ""
    what = f"{batches} batch{'es' if batches != 1 else ''}" if batches else "nothing to run"
    return f"{what}, of {asked} workers; "


#: Where a verdict is taken, by bound: ``d`` a delay [ms], ``theta`` the decay rate [1/bit],
#: ``D`` a deadline [ms]; the SNC verdicts name their point (check, 1e-3 or 1e-6).
_WHERE = {
    "delay_violation": "d={ms} ms ({label})",
    "departure_eb": "theta={at} ({label})",
    "cycle_time": "d={ms} ms",
    "snc_delay": "d={ms} ms ({point})",
    "snc_loss": "D={ms} ms",
    "snc_cycle": "d={ms} ms ({point})",
}


def _value(x: Any, unit: str) -> str:
    """A verdict's predicted or measured value: a probability in 3 digits, a quantity with
    an SI prefix and its unit (``150 ms``, ``200 kbit/s``)."""
    return si(x, unit) if unit else num(x, 3)


def _where(v: dict[str, Any]) -> str:
    """The link and the point of a verdict (``uplink d=3.95 ms (theta_u)``)."""
    return " ".join(x for x in (v.get("link") or "", _at(v)) if x)


def _at(v: dict[str, Any]) -> str:
    at = v.get("at")
    if at is None:
        return ""
    where = _WHERE.get(v["bound"], "at {g}")
    return where.format(ms=f"{at * 1e3:.3g}", at=f"{at:.3g}", g=f"{at:g}", label=v.get("theta"),
                        point=v.get("point"))
