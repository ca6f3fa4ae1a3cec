"""``cosim bounds``, ``cosim run`` and ``cosim keys``: parsers, commands, text output."""

from __future__ import annotations

import argparse
import json
import math
import sys
from contextlib import nullcontext
from typing import Any

from cosim.arguments import MAX_SEED, SEED, option
from cosim.cli.output import loops_header, note, print_json
from cosim.cli.paths import check_file_target, writing
from cosim.errors import EngineError, LogPathError, OutputError, UsageError
from cosim.fmt import num, si
from cosim.names import ENGINES

__all__ = ["add_bounds_parser", "add_keys_parser", "add_run_parser", "cmd_bounds", "cmd_keys",
           "cmd_run"]


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="override a scenario key, value in TOML syntax "
                        "(e.g. network.bandwidth_total=1e6 for 1 MHz); repeatable "
                        "(cosim keys lists the keys)")


def add_bounds_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``cosim bounds`` on the ``cosim`` subparsers."""
    b = sub.add_parser("bounds", help="analytical delay/loss bounds and the network-stage "
                       "allocation of a scenario")
    _scenario_args(b)
    b.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    b.set_defaults(func=cmd_bounds)
    return b


#: the longest wall time [s] that --realtime may pace a run to (run.duration / FACTOR)
MAX_PACED_WALL = 1e6


def add_run_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``cosim run`` on the ``cosim`` subparsers."""
    r = sub.add_parser("run", help="simulate a scenario at packet level and log it to MCAP")
    _scenario_args(r)
    r.add_argument("--seed", type=option("--seed", SEED), default=None, metavar="N",
                   help=f"root seed, an integer in 0..2^63 - 1 = {MAX_SEED} (default: run.seed)")
    r.add_argument("--out", default=None, metavar="RUN.mcap",
                   help="MCAP log to write (default: runs/<scenario>-seed<N>.mcap)")
    r.add_argument("--no-log", action="store_true", help="write no log (not with --out)")
    r.add_argument("--engine", choices=ENGINES, default="simpy",
                   help="simulation engine: simpy (events, MCAP log) or vector (arrays, "
                        "open-loop only, no log; default: simpy)")
    r.add_argument("--live", action="store_true",
                   help="serve the run's topics over the Foxglove WebSocket protocol on "
                        "127.0.0.1 while it runs (in Foxglove: Open connection > Foxglove "
                        "WebSocket; see --port)")
    r.add_argument("--port", type=int, default=None, metavar="PORT",
                   help="TCP port of --live, 0..65535 (default: 8765; 0: a free one)")
    r.add_argument("--realtime", type=float, default=None, metavar="FACTOR",
                   help="pace simulated time to wall time: FACTOR simulated s per wall s "
                        "(1: real time, 0.5: half speed), finite and > 0, with "
                        f"run.duration / FACTOR at most {MAX_PACED_WALL:.0f} s of wall time "
                        "(default: off, as fast as it runs); results are unchanged")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    r.set_defaults(func=cmd_run)
    return r


def add_keys_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``cosim keys`` on the ``cosim`` subparsers."""
    k = sub.add_parser("keys", help="list every scenario key with its default and unit")
    k.set_defaults(func=cmd_keys)
    return k


def cmd_run(args: argparse.Namespace) -> int:
    """``cosim run``: one packet-level simulation."""
    from cosim import scenario
    from cosim.runner import Interrupted, Progress, default_log_path, run_scenario

    sc = scenario.load(args.scenario, args.overrides)
    seed = int(sc["run"]["seed"] if args.seed is None else args.seed)
    if args.out is not None and args.no_log:
        raise UsageError("--out: contradicts --no-log (give one of them)")
    if args.out == "":
        raise UsageError("--out: must be a file name RUN.mcap, got '' (--no-log: no log)")
    if args.realtime is not None and not (math.isfinite(args.realtime) and args.realtime > 0):
        raise UsageError(f"--realtime: FACTOR must be finite and > 0, got {args.realtime:g}")
    if args.realtime is not None and sc["run"]["duration"] / args.realtime > MAX_PACED_WALL:
        raise UsageError(f"--realtime: FACTOR {args.realtime:g} would pace run.duration = "
                         f"{sc['run']['duration']:g} s to "
                         f"{sc['run']['duration'] / args.realtime:.3g} s of wall time (at "
                         f"most {MAX_PACED_WALL:g} s, about 11.6 days)")
    if args.port is not None and not args.live:
        raise UsageError("--port: only with --live")
    port = (8765 if args.port is None else args.port) if args.live else None
    if port is not None and not 0 <= port <= 65535:
        raise UsageError(f"--port: must be 0..65535, got {port}")
    if args.engine == "vector" and args.out is None:  # it writes no log: none by default
        args.no_log = True
    out = None if args.no_log else (str(default_log_path(sc, seed)) if args.out is None
                                    else args.out)
    if out is not None and not out.endswith(".mcap"):
        raise UsageError(f"--out: the log file must end in .mcap, got {out!r}")
    if out is not None:
        check_file_target("--out", out)
    progress = Progress(float(sc["run"]["duration"]))
    try:
        # a full disk while logging: one line naming --out, exit 1
        with writing("--out", out) if out is not None else nullcontext():
            summary = run_scenario(sc, seed=seed, out=out, progress=progress,
                                   handle_signals=True, engine=args.engine, live_port=port,
                                   realtime=args.realtime, on_live=_announce_live)
    except (LogPathError, EngineError) as exc:
        raise UsageError(str(exc)) from None
    except OutputError:  # the disk filled up (writing() names --out): the line on its own
        progress.close()
        raise
    except Interrupted as exc:
        progress.close()
        where = f"; log finished at {out}" if out else ""
        note(f"cosim: interrupted{where}")
        return exc.status
    progress.close()
    if args.json:
        print_json(summary)
    elif "loops" in summary:
        print(f"cosim run: {summary['mode']}, seed {summary['seed']}, "
              f"{summary['duration']:g} s simulated in {summary['wall_seconds']:.2f} s wall; "
              + loops_header(summary))
        models = {n: lsc["plant"]["model"] for n, lsc in sc.loop_scenarios()}
        for name, ls in summary["loops"].items():
            print(f"loop {name}:")
            _print_run(ls, lti=models[name] == "lti", header=False)
    else:
        _print_run(summary, lti=sc.loop_scenarios()[0][1]["plant"]["model"] == "lti")
    if out is not None and not args.json:
        print(f"log written to {out}")
    elif out is not None:
        note(f"cosim: log written to {out}")
    return 0


def _announce_live(url: str) -> None:
    """One stderr line with the live server's address (stdout stays the summary)."""
    print(f"cosim: live view at {url} (Foxglove: Open connection > Foxglove WebSocket)",
          file=sys.stderr, flush=True)


def _print_run(s: dict[str, Any], lti: bool = False, header: bool = True) -> None:
    def f(x: Any, unit: str = "s") -> str:
        return si(x, unit) if isinstance(x, (int, float)) else "n/a"

    if header:
        print(f"cosim run: {s['mode']}, seed {s['seed']}, {s['duration']:g} s simulated in "
              f"{s['wall_seconds']:.2f} s wall")
    print(f"  rounds {s['rounds']}, lost {s['rounds_lost']} (loss rate {num(s['loss_rate'])}); "
          f"cycle time p50 {f(s['cycle_time_p50'])}, p99 {f(s['cycle_time_p99'])}")
    for name, ln in s["links"].items():
        queued = f", {ln['queued']} left queued" if ln.get("queued") else ""
        print(f"  {name:<8} {ln['arrived']} packets, {ln['delivered']} delivered, "
              f"{ln['dropped']} dropped (rate {num(ln['drop_rate'])}){queued}; delay mean "
              f"{f(ln['delay_mean'])}, p50 {f(ln['delay_p50'])}, p99 {f(ln['delay_p99'])}, "
              f"p99.9 {f(ln['delay_p999'])}")
    x = s["final_state"]
    settle = s.get("settling_time")
    what = "|X|" if lti else "|position|"
    settled = (f"; settled ({what} < 5 % of its start) at {settle:.2f} s"
               if isinstance(settle, float) and math.isfinite(settle) else "")
    if lti:  # n states in the plant's own units
        print(f"  final state: [{', '.join(f'{v:.4g}' for v in x)}]{settled}")
    else:
        print(f"  final state: position {x[0]:.4g} m, velocity {x[1]:.4g} m/s, "
              f"acceleration {x[2]:.4g} m/s^2{settled}")
    p = s["predicted"]
    print(f"  predicted ({p['allocation']}): W_u {si(p['W_u'], 'Hz')}, W_d {si(p['W_d'], 'Hz')},"
          f" eps_u {p['eps_u']:.3g}, eps_d {p['eps_d']:.3g}, eps_c {p['eps_c']:.3g}, "
          f"D_u,max {si(p['D_u_max'], 's')}, D_d,max {si(p['D_d_max'], 's')}")
    if s["p1_status"]:
        print("  P1 status: " + ", ".join(f"{k} {v}" for k, v in s["p1_status"].items()))


def cmd_keys(args: argparse.Namespace) -> int:
    """``cosim keys``: the scenario schema."""
    from cosim.scenario import KEYS

    for key, spec in KEYS.items():
        default = "(not set)" if spec.default is None else json.dumps(spec.default)
        unit = f" [{spec.unit}]" if spec.unit else ""
        choices = f" One of {', '.join(spec.choices)}." if spec.choices else ""
        print(f"{key} = {default}{unit}  {spec.doc}.{choices}")
    return 0


def cmd_bounds(args: argparse.Namespace) -> int:
    """``cosim bounds``: Theorem 1-2 quantities and the allocation in force."""
    from cosim import scenario
    from cosim.budget import bounds_report, loops_report

    sc = scenario.load(args.scenario, args.overrides)
    if sc.n_loops > 1:
        return _print_loops_bounds(sc, loops_report(sc), args.json)
    rep = bounds_report(sc.loop_scenarios()[0][1])
    if args.json:
        print_json(rep)
        return 0
    feas = "feasible" if rep["feasible"] else f"INFEASIBLE ({rep['reason']})"
    rows = [
        ("uplink arrival rate lambda_u", si(rep["lambda_u"], "bit/s")),
        ("downlink arrival rate lambda_d", si(rep["lambda_d"], "bit/s")),
        ("uplink capacity c_u at theta_u", f"{rep['c_u']:.4f} bit/s/Hz"),
        ("downlink capacity c_d at theta_d", f"{rep['c_d']:.4f} bit/s/Hz"),
        ("uplink decay rate theta*_u", _decay(rep["theta_star_u"])),
        ("minimum bandwidths W_u, W_d", f"{si(rep['W_u_min'], 'Hz')}, "
                                        f"{si(rep['W_d_min'], 'Hz')}"),
        ("knee k_s* (largest feasible k_s)", f"{rep['ks_knee']}"),
        ("copies of this loop that fit W_0", f"{rep['max_loops']}"),
        ("network stage", feas),
        (f"allocation ({rep['allocation']})", f"W_u = {si(rep['W_u'], 'Hz')}, "
                                              f"W_d = {si(rep['W_d'], 'Hz')}"
         + (f"  (breaks {', '.join(rep['allocation_violates'])})"
            if rep["allocation_violates"] else "")),
        ("loss eps_u, eps_d", f"{rep['eps_u']:.3g}, {rep['eps_d']:.3g}"),
        ("loop loss eps_c", f"{rep['eps_c']:.3g} (log10 = {rep['log10_eps_c']:.2f})"
         if rep["log10_eps_c"] < -0.005 else f"{rep['eps_c']:.3g}"),
        ("delay bounds D_u, D_d", f"{si(rep['D_u_max'], 's')}, {si(rep['D_d_max'], 's')}"),
        ("cycle time bound D_c,max", f"{si(rep['D_c_max'], 's')} (D_0 = "
                                     f"{si(rep['D_0'], 's')})"),
        ("frame lengths T_f,u, T_f,d", f"{si(rep['frame_u'], 's')}, "
                                       f"{si(rep['frame_d'], 's')}"),
        ("uplink batch clearance", si(rep["batch_clearance_u"], "s")
         + ("  (> D_u,max: synchronous batches will be dropped)"
            if rep["uplink_deadline_below_batch"] else "")),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"cosim bounds: {sc.source}  (k_s = {rep['ks']}, W_0 = {si(rep['W_0'], 'Hz')}, "
          f"rate model {rep['rate_model']}, designed with the {rep['bound']} bound)")
    for name, val in rows:
        print(f"  {name:<{width}}  {val}")
    _print_pair(rep["snc"])
    return 0


def _decay(theta: float) -> str:
    """theta*_u [1/bit], or why there is none (NaN: the uplink is overloaded)."""
    if math.isnan(theta):
        return "none: lambda_u >= the mean service rate (the uplink queue grows)"
    return f"{theta:.4g} 1/bit"


def _prob(p: float, log10: float) -> str:
    """A probability, as 10^x once it underflows."""
    return f"{p:.3g}" if p > 1e-300 or not math.isfinite(log10) else f"10^{log10:.1f}"


def _print_pair(pair: dict[str, Any]) -> None:
    """The two bounds side by side (``cosim.bounds_pair.side_by_side``)."""
    rows: list[tuple[str, str, str]] = []
    for name, r in pair["links"].items():
        ec, sn = r.get("effective_capacity"), r.get("snc")
        if ec is None or sn is None:
            why = "no deadline (D_max = inf)" if r.get("D_max") == math.inf else "no allocation"
            rows.append((f"{name}: {why}", "n/a", "n/a"))
            continue
        rows += [
            (f"{name} Pr{{D > D_max = {si(r['D_max'])}}}",
             _prob(ec["at_D_max"], ec["log10_at_D_max"]),
             f"{_prob(sn['delay_at_D_max'], sn['log10_delay_at_D_max'])} (loss "
             f"{_prob(sn['loss_at_D_max'], sn['log10_loss_at_D_max'])})"),
            (f"  delay at the design eps = {_prob(r['eps'], r['log10_eps'])}",
             si(ec["delay_at_eps"]),
             si(sn["delay_at_eps"])),
            ("  delay at 1e-3", si(ec["delay_at_1e-3"]), si(sn["delay_at_1e-3"])),
            ("  delay at 1e-6", si(ec["delay_at_1e-6"]), si(sn["delay_at_1e-6"])),
        ]
    lp = pair["loop"]
    if "snc" in lp:
        ec, sn = lp["effective_capacity"], lp["snc"]
        rows += [("loop eps_c at D_u,max, D_d,max", _prob(ec["eps_c"], ec["log10_eps_c"]),
                  _prob(sn["eps_c"], sn["log10_eps_c"])),
                 (f"  Pr{{cycle > D_c,max = {si(lp['D_c_max'])}}}", "",
                  _prob(sn["cycle_at_D_c_max"], sn["log10_cycle_at_D_c_max"]))]
    width = max(len(r[0]) for r in rows)
    print(f"  {'both bounds at this allocation':<{width}}  {'exp(-theta C d)':>16}  SNC")
    for name, ec_s, sn_s in rows:
        print(f"  {name:<{width}}  {ec_s:>16}  {sn_s}")


def _print_loops_bounds(sc: Any, rep: dict[str, Any], as_json: bool) -> int:
    """``cosim bounds`` of a scenario of several loops: one row per loop."""
    if as_json:
        print_json(rep)
        return 0
    feas = "feasible" if rep["feasible"] else f"INFEASIBLE ({rep['reason']})"
    how, stage = (("FDMA", "joint") if rep["sharing"] == "fdma"
                  else ("one shared uplink and downlink, FIFO", "merged-traffic"))
    print(f"cosim bounds: {sc.source}  ({rep['n_loops']} loops, {how}, W_0 = "
          f"{si(rep['W_0'], 'Hz')}, D_0 = {si(rep['D_0'], 's')}): {stage} network stage {feas}; "
          f"worst log10 eps_c = {rep['log10_eps_c_worst']:.2f}; {rep['max_loops']} copies "
          "of the first loop would fit"
          + (f"; the allocation in force breaks {', '.join(rep['allocation_violates'])}"
             if rep["allocation_violates"] else ""))
    print(f"  {'loop':<14} {'k_s':>4} {'W_u':>11} {'W_d':>11} {'log10 eps_c':>11} "
          f"{'D_u,max':>10} {'D_d,max':>10}  allocation")
    for r in rep["loops"]:
        print(f"  {r['name']:<14} {r['ks']:>4} {si(r['W_u'], 'Hz'):>11} {si(r['W_d'], 'Hz'):>11} "
              f"{r['log10_eps_c']:>11.2f} {si(r['D_u_max'], 's'):>10} "
              f"{si(r['D_d_max'], 's'):>10}  {r['allocation']}"
              + (f" (breaks {', '.join(r['allocation_violates'])})"
                 if r.get("allocation_violates") else ""))
    return 0
