"""``cosim replay RUN.mcap``: parser, text report, figure, ``--verify``.

The figures come from :func:`cosim.log.replay.replay_log` (which
documents them and their units); ``--verify`` is :func:`cosim.runner.verify_log`;
the figure is :func:`cosim.report.figures.replay_figure`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Any

from cosim.atomic import atomic_path
from cosim.cli.output import loops_header, note, per_loop, print_json
from cosim.cli.paths import check_file_target, writing
from cosim.errors import UsageError
from cosim.fmt import num, si
from cosim.log import LogReader
from cosim.log.accumulator import Replay, logged_value
from cosim.log.replay import replay_log, resolve_path
from cosim.runner import verify_log

__all__ = ["add_parser", "cmd_replay", "figure_data", "format_summary"]

_PLOT_EXT = (".png", ".svg")
#: fields of a log of several loops that are the log's, not a loop's
_LOG_FIELDS = ("log", "truncated", "interrupted", "cosim_version")


def _seconds(ms: Any) -> Any:
    """A time in ms as seconds (for :func:`si`); None and NaN as they are."""
    return ms / 1e3 if isinstance(ms, (int, float)) else ms

def _interrupted(rec: dict[str, Any]) -> str:
    """The words for a log's ``interrupted`` record (a run stopped by a signal)."""
    return (f"by {rec['signal']} at t = {si(rec['t'])} (exit status {rec['exit_status']}): "
            "the log holds the run up to there only")


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable report (what ``cosim replay`` prints without ``--json``)."""
    lines = [f"cosim replay: {s['log']}  ({s['mode']}, seed {s['seed']}, written by cosim "
             f"{s['cosim_version']})"]
    cover = f"log covers {si(s['t_first'])} to {si(s['t_last'])}"
    lines.append(f"  duration       {si(s['duration'])} simulated; {cover}"
                 + ("  [TRUNCATED]" if s["truncated"] else ""))
    if s.get("interrupted"):
        lines.append(f"  interrupted    {_interrupted(s['interrupted'])}")
    lines.append(f"  rounds         {s['rounds']} resolved, {s['rounds_lost']} lost (loop loss "
                 f"rate {num(s['loss_rate'])}); rounds with a drop "
                 f"{num(s['round_drop_rate'])}")
    lines.append(f"  cycle time     mean {si(s['cycle_time_mean'])}, p50 "
                 f"{si(s['cycle_time_p50'])}, p99 {si(s['cycle_time_p99'])}, max "
                 f"{si(s['cycle_time_max'])}")
    for name, ln in s["links"].items():
        lines.append(f"  {name:<14} {ln['arrived']} packets: {ln['delivered']} delivered, "
                     f"{ln['dropped']} dropped (rate {num(ln['drop_rate'])}, eps "
                     f"{num(ln['eps'])}), {ln['queued']} left queued")
        lines.append(f"  {'':<14} delay mean {si(ln['delay_mean'])}, p50 "
                     f"{si(ln['delay_p50'])}, p99 {si(ln['delay_p99'])}, p99.9 "
                     f"{si(ln['delay_p999'])}, max {si(ln['delay_max'])}; D_max "
                     f"{si(ln['D_max'])} ({ln['D_max_source']})")
    if s["p1_status"]:
        counts = ", ".join(f"{k} {v}" for k, v in s["p1_status"].items())
        p50, p99, top = (_seconds(s[k]) for k in ("p1_solve_ms_p50", "p1_solve_ms_p99",
                                                   "p1_solve_ms_max"))
        lines.append(f"  P1             {counts}; solve time p50 {si(p50)}, p99 {si(p99)}, "
                     f"max {si(top)} (wall clock)")
    else:
        lines.append("  P1             no /control/p1 messages")
    x = [math.nan if v is None else v for v in (s["final_state"] or [None] * 3)]
    st = s["settling_time"]
    settled = si(st) if st is not None else 'not settled'
    if len(x) != 3 or isinstance(s["final_u"], list):  # an LTI plant, in its own units
        u = s["final_u"]
        u_text = f"[{', '.join(num(v) for v in u)}]" if isinstance(u, list) else num(u)
        lines.append(f"  final state    [{', '.join(f'{v:.4g}' for v in x)}]; command u "
                     f"{u_text}")
        lines.append(f"  settling time  {settled} (|X| < {s['settling_threshold']:.4g} "
                     "from then on)")
        return "\n".join(lines)
    lines.append(f"  final state    position {x[0]:.4g} m, velocity {x[1]:.4g} m/s, "
                 f"acceleration {x[2]:.4g} m/s^2; command u {num(s['final_u'])} m/s^2")
    thr = si(s["settling_threshold"], "m")
    lines.append(f"  settling time  {settled} (|position| < {thr} from then on)")
    return "\n".join(lines)


# --- command line ---------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``cosim replay`` on ``subparsers`` (of :func:`cosim.cli.build_parser`)."""
    p = subparsers.add_parser(
        "replay", help="figures of a run read back from its MCAP log (streaming)",
        description="Read a cosim MCAP log and report loss, cycle times [s], per-link "
                    "delays [s] against D_max [s], P1 statuses and solve times [ms], the final "
                    "state and the settling time [s].")
    p.add_argument("log", metavar="RUN.mcap",
                   help="MCAP log of a run; a crashed run's RUN.mcap.<pid>.<random>.part is read "
                        "up to its last intact chunk (also when RUN.mcap is given and only "
                        "a .part file exists: the newest)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (SI units: s, Hz; solve times in ms)")
    p.add_argument("--plot", metavar="FILE", default=None,
                   help="write a figure (.png or .svg): state [m, m/s, m/s^2] and command u "
                        "[m/s^2], per-link delay [ms] against D_max, P1 allocation [Hz] and "
                        "eps_c over time [s]")
    p.add_argument("--loop", metavar="NAME", default=None,
                   help="one loop of a log of several loops (its name, e.g. agv-0): report "
                        "only it (text and --json) and --plot it (required with --plot)")
    p.add_argument("--verify", action="store_true",
                   help="re-run the logged scenario and seed and check that every message "
                        "(except wall_* fields) is identical; exit 1 naming the first "
                        "difference")
    p.set_defaults(func=cmd_replay)
    return p


def _check_plot_path(path: str) -> None:
    ext = os.path.splitext(path)[1].lower()
    if ext not in _PLOT_EXT:
        raise UsageError(f"--plot: the figure file must end in .png or .svg, got {path!r}")
    check_file_target("--plot", path)  # a missing folder is created, as for run --out


def _title(path: str, s: dict[str, Any], meta_sc: dict[str, Any]) -> str:
    stem = os.path.basename(path)
    for suffix in (".part", ".mcap"):
        stem = stem.removesuffix(suffix)
    w0 = logged_value(meta_sc, "network.bandwidth_total", math.nan)
    ks = logged_value(meta_sc, "sensing.ks", "?")
    return f"{stem} ({s['mode']}, seed {s['seed']}, k_s = {ks}, W_0 = {si(float(w0), 'Hz')})"


def figure_data(rp: Replay, title: str, summary: dict[str, Any]) -> Any:
    """The thinned series of ``rp`` for :func:`cosim.report.figures.replay_figure`.

    ``rp`` must have been read with ``series=True``; ``summary`` is its summary.
    """
    from cosim.report.figures import ReplayFigureData

    alloc = summary.get("predicted") or {}
    d_const = {"uplink": _float(alloc.get("D_u_max")), "downlink": _float(alloc.get("D_d_max"))}
    return ReplayFigureData(
        title=title,
        plant=rp.plant.rows(),
        plant_stride=rp.plant.stride,
        delivered={k: v.ok_series.rows() for k, v in rp.links.items()},
        dropped={k: v.drop_series.rows() for k, v in rp.links.items()},
        totals={k: (v.delivered, v.dropped) for k, v in rp.links.items()},
        strides={k: v.ok_series.stride for k, v in rp.links.items()},
        d_max=d_const,
        p1=rp.p1_series.rows() if rp.p1_status else None,
        settling_time=summary["settling_time"],
        settling_threshold=summary["settling_threshold"],
        truncated=bool(summary.get("truncated")),
    )


def _float(x: Any) -> float:
    return math.nan if x is None else float(x)


def _write_plot(path: str, rp: Replay, summary: dict[str, Any], title: str) -> None:
    from cosim.report.figures import replay_figure

    with writing("--plot", path):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with atomic_path(path) as tmp:  # whole or not at all
            replay_figure(figure_data(rp, title, summary), str(tmp))


def cmd_replay(args: argparse.Namespace) -> int:
    """``cosim replay``: print a log's figures; optionally plot and verify it.

    Exit status 0 (also for a truncated log, which is said on stderr), 1 when
    ``--verify`` finds a difference, 2 for bad arguments
    (:class:`~cosim.errors.UsageError`) or a bad log (:class:`~cosim.errors.LogError`).
    """
    if args.plot is not None:
        _check_plot_path(args.plot)
    path, fallback = resolve_path(args.log)
    if fallback:
        note(f"cosim: {args.log} does not exist; reading the partial log {path}")
    if args.verify and not args.json and args.plot is None and args.loop is None:
        # the re-run is all that is asked (with --loop, the name is checked first, below)
        truncated = LogReader(path).truncated
        status, line = verify_log(path)  # a bad log: one error line, no warning before it
        if truncated:
            note(f"cosim: warning: {path} is truncated (no summary/footer: the run did not "
                 "finish); only its intact part is compared")
        print(line)
        return status
    summary, rps = replay_log(path, series=args.plot is not None)
    if args.loop is not None and "loops" not in summary:
        raise UsageError(f"--loop: {path} is a log of one loop (--loop picks one of several)")
    if args.loop is not None and args.loop not in rps:
        raise UsageError(f"--loop: no loop {args.loop!r} in {path} (loops: "
                         f"{', '.join(n for n in rps if n) or 'none: a single loop'})")
    if args.plot is not None and "loops" in summary and args.loop is None:
        raise UsageError(f"--loop: required with --plot for a log of several loops "
                         f"(loops: {', '.join(rps)})")
    status, line = verify_log(path) if args.verify else (0, "")  # may refuse: before writing
    if args.plot is not None:
        name = args.loop or ""
        rp, ls = rps[name], summary["loops"][name] if name else summary
        title = _title(path, ls, rp.meta["scenario"]) + (f", loop {name}" if name else "")
        _write_plot(args.plot, rp, ls, title)
    if summary["truncated"]:  # after everything that may fail: an error is the only line
        note(f"cosim: warning: {path} is truncated (no summary/footer: the run did not finish); "
             f"read up to t = {summary['t_last']:.6g} s")
    if args.loop is not None:  # that loop's report, with the log's own fields
        summary = {**{k: summary[k] for k in _LOG_FIELDS}, "loop": args.loop,
                   **summary["loops"][args.loop]}
    if args.verify:
        summary["verify"] = {"identical": status == 0, "message": line}
        print(line, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print_json(summary)
    elif not args.verify:
        if "loops" in summary:
            top = {k: summary[k] for k in _LOG_FIELDS if k != "interrupted"}  # said once
            print(f"cosim replay: {summary['log']}: " + loops_header(summary))
            if summary["interrupted"]:
                print(f"interrupted {_interrupted(summary['interrupted'])}")
            print(per_loop(summary, lambda ls: format_summary({**top, **ls})))
        else:
            print(format_summary(summary))
    if args.plot is not None:
        note(f"cosim: figure written to {args.plot}")
    return status

