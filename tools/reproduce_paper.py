"""Reproduce the paper's Fig. 3 with the packet-level closed-loop simulation.

Runs the sweeps of the Fig. 3 scenarios (``scenarios/paper-fig3*.toml``),
``--seeds`` replications per swept value, through ``cosim validate``'s sweep
machinery (:func:`cosim.montecarlo.sweep.validate`, common random numbers:
replication r runs with seed run.seed + r at every value), stored in one
SQLite store (``--store``, default ``OUT/fig3.sqlite``): a second run reuses
what is stored and only draws. One PNG per panel
(:func:`cosim.report.mc_figures.seed_panel_figure`): position trajectories
(median over seeds, light 10-90 % band, one colour per value), a zoom on the
target position 0 to show jitter and overshoot, and the jitter per value.
``fig3.md`` holds a table per panel (drop rates, cycle time, settling time,
overshoot, jitter, P1 status, predicted loss and knee), what the simulation
shows, and the paper's claim beside it; ``fig3.json`` the same numbers. The
per-seed figures come from the stored records (:mod:`cosim.montecarlo.runs`,
:func:`cosim.summary.trajectory_metrics`).

    python tools/reproduce_paper.py [--out runs/fig3] [--store FILE] [--seeds 3]
                                    [--duration 20] [--panels a,a-cal,a-snc,b,c] [--jobs 1]
                                    [--executor local|dask] [--scheduler ADDR] [--quick]

Panels: ``a`` (k_s at the literal W_0 = 1.5 MHz), ``a-cal`` (k_s at the
calibrated W_0 = 110 kHz), ``a-snc`` (the same sweep designed with
``network.bound = "snc"``; with ``a-cal`` also ``fig3a-designs.png`` and a
section comparing the two designs k_s by k_s), ``b`` (W_0) and ``c`` (D_0). ``--quick`` is a
smoke run: 2 s, 1 seed, at most three values per panel.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
sys.path.insert(0, str(ROOT))  # the cosim of this checkout, not another installed one

from cosim import scenario  # noqa: E402
from cosim.arguments import MAX_WORKERS  # noqa: E402
from cosim.fmt import fixed, num, pct  # noqa: E402
from cosim.jsonsafe import clean  # noqa: E402
from cosim.montecarlo.runs import PointRuns, correlation, max_gap, point_runs  # noqa: E402
from cosim.montecarlo.store import Store  # noqa: E402
from cosim.montecarlo.sweep import prepare, validate  # noqa: E402
from cosim.report.mc_figures import seed_panel_figure  # noqa: E402
from cosim.summary import JITTER_WINDOW, SETTLING_FRACTION  # noqa: E402


@dataclass(frozen=True)
class Panel:
    """One panel of Fig. 3: its key, scenario file, output name and the paper's claim."""

    key: str
    scenario: str
    png: str
    title: str
    claim: str
    overrides: tuple[tuple[str, Any], ...] = ()


PANELS: dict[str, Panel] = {
    "a": Panel("a", "paper-fig3a-ks.toml", "fig3a.png", "Fig. 3(a), literal",
               "Few samples give significant jitter around 0; more samples give a smoother "
               "trajectory and faster convergence; at k_s = 17 (the knee) packet loss jumps, "
               "convergence slows sharply and the trajectory overshoots the target."),
    "a-cal": Panel("a-cal", "paper-fig3a-ks-calibrated.toml", "fig3a-calibrated.png",
                   "Fig. 3(a), calibrated",
                   "Same claim as (a); this scenario moves W_0 so that the network-stage knee "
                   "falls at the paper's k_s = 17."),
    "a-snc": Panel("a-snc", "paper-fig3a-ks-calibrated.toml", "fig3a-calibrated-snc.png",
                   "Fig. 3(a), calibrated, designed with the SNC bound",
                   "Same claim as (a); here the network stage designs with the SNC bound "
                   "(network.bound = \"snc\"), so eps_u, eps_d, eps_c are bounds that hold "
                   "and the knee is the SNC design's.",
                   (("network.bound", "snc"),)),
    "b": Panel("b", "paper-fig3b-w0.toml", "fig3b.png", "Fig. 3(b)",
               "Ample bandwidth (1.5 MHz, 1 MHz) gives basically the same trajectory; too "
               "little bandwidth raises delay and drops, with large fluctuations and slow "
               "convergence."),
    "c": Panel("c", "paper-fig3c-d0.toml", "fig3c.png", "Fig. 3(c)",
               "Trajectories are nearly the same for every D_0 unless the bound is too harsh "
               "to keep the loss low."),
}


# -- labels of the swept parameters ---------------------------------------------------------
def fmt_value(param: str, v: float) -> str:
    """A swept value with its unit (k_s as a count, W_0 in kHz/MHz, D_0 in ms)."""
    if param == "network.bandwidth_total":
        return f"{v / 1e6:g} MHz" if v >= 1e6 else f"{v / 1e3:g} kHz"
    if param == "network.cycle_deadline":
        return f"{v * 1e3:g} ms"
    if param == "sensing.ks":
        return f"{int(v)}"
    return f"{v:g}"


def axis_name(param: str) -> str:
    """The swept parameter named for a legend or an axis (values carry their own unit)."""
    return {"sensing.ks": "k_s (number of sensors)",
            "network.bandwidth_total": "W_0 (total bandwidth)",
            "network.cycle_deadline": "D_0 (cycle-time threshold)"}.get(param, param)


def symbol(param: str) -> str:
    """The swept parameter's symbol (for legends and tables)."""
    return {"sensing.ks": "k_s", "network.bandwidth_total": "W_0",
            "network.cycle_deadline": "D_0"}.get(param, param)


# -- the sweeps ----------------------------------------------------------------------------
@dataclass
class PanelResult:
    """A panel's sweep: its scenario, the swept parameter and the per-value replications."""

    panel: Panel
    param: str
    label: str
    fixed: dict[str, float]
    values: list[PointRuns]
    duration: float
    seeds: int
    x0: float  # initial position [m]
    sweep: dict[str, Any]  # the cosim validate result (without its points)
    verdicts: list[list[dict[str, Any]]]  # per value, the cosim validate verdicts

    @property
    def settle_band(self) -> float:
        """|position| [m] below which the loop has settled."""
        return SETTLING_FRACTION * abs(self.x0)

    @property
    def half(self) -> float:
        """The position [m] half way to the target 0."""
        return 0.5 * self.x0


def panel_scenario(key: str, duration: float, quick: bool) -> scenario.Scenario:
    """The panel's scenario at ``duration`` s (three of its values with ``quick``)."""
    sc = scenario.load(SCENARIOS / PANELS[key].scenario)
    over: dict[str, Any] = {"run.duration": duration, **dict(PANELS[key].overrides)}
    values = sc.data["sweep"]["values"]
    if quick and len(values) > 3:
        over["sweep.values"] = [values[0], values[len(values) // 2], values[-1]]
    return sc.with_overrides(over)


def run_panel(key: str, args: argparse.Namespace, store: Path,
              progress: Callable[[str], None]) -> PanelResult:
    """Run (or resume) a panel's sweep in the store and read its replications back."""
    sc = panel_scenario(key, args.duration, args.quick)
    res = validate(sc, args.seeds, executor=args.executor, workers=args.jobs,
                   scheduler=args.scheduler, store=str(store), seeding="common",
                   progress=None)
    progress(f"fig3 {key:5s}: {res['replications']} replications ({res['reused']} reused, "
             f"{res['ran']} run, {res['failed']} failed) in {res['wall_seconds']:.1f} s")
    if res["failed"]:
        raise RuntimeError(f"panel {key}: {res['failed']} replication(s) failed; see "
                           f"cosim report --store {store}")
    sw = sc.data["sweep"]
    param = sw["parameter"]
    with Store(store) as st:
        models = {p["point"]: p["model"] for p in st.points(res["scenario_hash"])}
        vals = [point_runs(ov[param], models[i], psc,
                           st.records(res["scenario_hash"], i, args.seeds),
                           fmt_value(param, ov[param]))
                for i, (ov, psc) in enumerate(prepare(sc))]
    fixed = {"ks": sc["sensing"]["ks"], "W_0": sc["network"]["bandwidth_total"],
             "D_0": sc["network"]["cycle_deadline"], "T_d": sc["plant"]["dt"]}
    return PanelResult(PANELS[key], param, sw.get("label") or param, fixed, vals,
                       args.duration, args.seeds, float(sc["plant"]["x0"][0]),
                       {k: v for k, v in res.items() if k != "points"},
                       [p["verdicts"] for p in res["points"]])


# -- figures -------------------------------------------------------------------------------
def fixed_text(pr: PanelResult) -> str:
    """The parameters held fixed in a panel, e.g. "W_0 = 110 kHz, D_0 = 150 ms"."""
    fx = pr.fixed
    parts = {"sensing.ks": f"k_s = {fx['ks']}",
             "network.bandwidth_total": f"W_0 = {fmt_value('network.bandwidth_total', fx['W_0'])}",
             "network.cycle_deadline": f"D_0 = {fmt_value('network.cycle_deadline', fx['D_0'])}"}
    return ", ".join(v for k, v in parts.items() if k != pr.param)


def panel_title(pr: PanelResult) -> str:
    """Title naming the scenario, the swept parameter and the fixed W_0 / D_0 / k_s."""
    fixed = fixed_text(pr)
    return (f"{pr.panel.title}: {symbol(pr.param)} swept at {fixed}  "
            f"[scenarios/{pr.panel.scenario}; median of {pr.seeds} seed(s), band 10-90 %]")


def draw(pr: PanelResult, path: Path) -> None:
    """Write a panel's PNG: trajectories, a zoom around position 0, jitter / drops per value."""
    values = [{"band": v.band(), "tick": v.label, "settling_time": v.settling,
               "jitter": v.per_seed("jitter_rms"), "jitter_median": v.jitter,
               "drop_rate": v.mean("sample_drop_rate"),
               "label": (f"{symbol(pr.param)} = {v.label}: sample drops "
                         f"{pct(v.mean('sample_drop_rate'))}, rounds lost "
                         f"{pct(v.mean('loss_rate'))}")} for v in pr.values]
    path.write_bytes(seed_panel_figure(
        values, duration=pr.duration, settle_band=pr.settle_band,
        jitter_window=min(JITTER_WINDOW, pr.duration), value_axis=axis_name(pr.param),
        legend_title=f"{axis_name(pr.param)}: median of {pr.seeds} seed(s)",
        title=panel_title(pr)))


# -- the report ----------------------------------------------------------------------------
def table(pr: PanelResult) -> list[str]:
    """The panel's Markdown table, one row per swept value."""
    win = min(JITTER_WINDOW, pr.duration)
    head = (f"| {symbol(pr.param)} | sample drop rate (uplink) | predicted eps_u | "
            "samples per round | round loss rate | predicted eps_c | cycle time p50 | "
            f"time to {pr.half:g} m | settling time (|x| < {pr.settle_band:g} m) | "
            f"overshoot below 0 | RMS position, last {win:g} s | P1 status (all seeds) | "
            "allocation | knee k_s* |")
    rows = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for v in pr.values:
        p1 = ", ".join(f"{k} {n}" for k, n in sorted(v.p1_status.items()))
        feas = "" if v.pred["feasible"] else " (infeasible)"
        rows.append(
            f"| {v.label} | {pct(v.mean('sample_drop_rate'))} | {num(v.pred['eps_u'], 2)} | "
            f"{v.mean('samples_per_round'):.1f} | {pct(v.mean('loss_rate'))} | "
            f"{num(v.pred['eps_c'], 2)} | {fixed(1e3 * v.median('cycle_time_p50'), ' ms', 1)} | "
            f"{fixed(v.t_half, ' s', 2, 'not reached')} | "
            f"{fixed(v.settling, ' s', 2, 'not settled')} | {fixed(v.overshoot, ' m')} | "
            f"{fixed(v.jitter, ' m', 3)} | {p1} | {v.allocation} | "
            f"{v.pred['knee']}{feas} |")
    return rows


def _span(what: str, x: Sequence[float], unit: str = " s") -> str:
    """"<what> is a s" or "<what> ranges a-b s"."""
    lo, hi = min(x), max(x)
    return f"{what} is {lo:.2f}{unit} for every value" if hi - lo < 5e-3 else \
        f"{what} ranges {lo:.2f}-{hi:.2f}{unit}"


def observations(pr: PanelResult) -> list[str]:
    """What the simulation shows, computed from the numbers (not from the paper)."""
    vs = pr.values
    sym = symbol(pr.param)
    win = min(JITTER_WINDOW, pr.duration)
    out: list[str] = []
    st = [v.settling for v in vs]
    fin = [s for s in st if math.isfinite(s)]
    th = [v.t_half for v in vs]
    thf = [t for t in th if math.isfinite(t)]
    if fin:
        out.append(f"Convergence: the median settling time (|x| < {pr.settle_band:g} m) ranges "
                   f"{min(fin):.2f}-{max(fin):.2f} s across {sym}"
                   + (" (within one plant step T_d)" if max(fin) - min(fin)
                      <= pr.fixed["T_d"] + 1e-9 else "")
                   + (f"; {len(st) - len(fin)} value(s) never settle" if len(fin) < len(st)
                      else "")
                   + (_span(f"; the time to reach {pr.half:g} m", thf) if thf else "") + ".")
    else:
        out.append(f"Convergence: no value settles within {pr.duration:g} s "
                   f"(|x| < {pr.settle_band:g} m).")
    jit = [v.jitter for v in vs]
    spr = [v.mean("samples_per_round") for v in vs]
    i_lo, i_hi = int(np.argmin(jit)), int(np.argmax(jit))
    c_n = correlation(spr, jit)
    flat = (max(jit) - min(jit)) <= 0.1 * float(np.mean(jit))
    out.append(f"Jitter (RMS position over the last {win:g} s): from {jit[i_lo]:.3f} m "
               f"({sym} = {vs[i_lo].label}) to {jit[i_hi]:.3f} m ({sym} = {vs[i_hi].label})"
               + ("; flat (within 10 %)" if flat else
                  f"; correlation with the samples delivered per round: {c_n:+.2f}"
                  if math.isfinite(c_n) else "") + ".")
    if len(vs[0].runs) > 1:
        rng = [(float(np.ptp(v.per_seed("jitter_rms"))), v) for v in vs]
        w, wv = max(rng, key=lambda r: r[0])
        per = wv.per_seed("jitter_rms")
        out.append(f"Seed-to-seed spread of the jitter is large: up to {w:.3f} m ({sym} = "
                   f"{wv.label}: {min(per):.3f}-{max(per):.3f} m over {len(per)} seeds), so "
                   "smaller differences between values are not significant. The sensors' "
                   "noise streams are common random numbers across values (sensor i has the "
                   "same stream for every value), which is why the curves share their wiggles.")
    ov = [v.overshoot for v in vs]
    out.append(f"Overshoot below 0: {min(ov):.2f}-{max(ov):.2f} m (median over seeds)"
               + ("; of the order of the jitter, i.e. noise around the target, not a "
                  "ballistic overshoot." if max(ov) < 4 * max(jit) + 0.05 else "."))
    bad = [v for v in vs if v.mean("sample_drop_rate") > max(10 * v.pred["eps_u"], 1e-3)]
    if bad:
        ks = [int(v.value) if pr.param == "sensing.ks" else int(pr.fixed["ks"]) for v in bad]
        out.append("Sample drops far above the predicted eps_u: " + "; ".join(
            f"{sym} = {v.label}: {pct(v.mean('sample_drop_rate'))} vs {num(v.pred['eps_u'], 2)}"
            + (" (D_u,max below one batch's clearance)" if v.pred["below_batch"] else "")
            for v in bad) + ". Rounds still get through with fewer samples: "
            + ", ".join(f"{v.mean('samples_per_round'):.1f} of {k}"
                        for v, k in zip(bad, ks, strict=True))
            + " samples per round, round loss at most "
            + pct(max(v.mean("loss_rate") for v in bad)) + ".")
    else:
        out.append("Sample drops stay of the order of the predicted eps_u or below for every "
                   "value (max " + pct(max(v.mean("sample_drop_rate") for v in vs)) + ").")
    loss = [v.mean("loss_rate") for v in vs]
    out.append(f"Round loss rate: at most {pct(max(loss))}.")
    slow = [v for v in vs if v.median("cycle_time_p50") > pr.fixed["T_d"]]
    if slow:
        out.append("Median cycle time exceeds T_d = "
                   f"{1e3 * pr.fixed['T_d']:g} ms (the commands applied are those with index "
                   ">= 2) at " + ", ".join(f"{sym} = {v.label}" for v in slow) + ".")
    if pr.param == "sensing.ks":
        kn = vs[0].pred["knee"]
        at = [v for v in vs if int(v.value) == kn]
        past = [v for v in vs if int(v.value) > kn]
        if not past:
            out.append(f"Knee: k_s* = {kn}, beyond every swept value: no knee effect can "
                       "appear in this sweep.")
        elif at:
            d = max(max_gap(v, at[0])[0] for v in past)
            out.append(f"Past the knee (k_s* = {kn}): the median trajectories of k_s = "
                       + ", ".join(v.label for v in past)
                       + f" differ from k_s = {kn} by at most {d:.3g} m"
                       + (" (identical: the fallback allocation is the one at the knee, the "
                          "first samples of each round use up the uplink deadline and the "
                          "extra sensors' samples are all dropped)" if d < 1e-9 else "")
                       + ".")
    else:
        ref = vs[0]
        parts = []
        for v in vs[1:]:
            d, t = max_gap(v, ref)
            parts.append(f"{v.label}: {d:.2f} m" + (f" (at t = {t:.2f} s)" if d >= 0.01 else ""))
        if parts:
            out.append(f"Largest gap between the median trajectory and that of {sym} = "
                       f"{ref.label}: " + ", ".join(parts) + ".")
    notes = {v.pred["note"] for v in vs if v.pred["note"]}
    if notes:
        out.append("Note: " + "; ".join(sorted(notes)) + " at " + ", ".join(
            f"{sym} = {v.label}" for v in vs if v.pred["note"])
            + "; knee and eps taken from the network stage directly.")
    return out


def verdict(pr: PanelResult) -> list[str]:
    """The paper's claims for this panel, each checked against the simulation."""
    vs = pr.values
    td = pr.fixed["T_d"]
    st = [v.settling for v in vs]
    spread = (max(st) - min(st)) if all(math.isfinite(s) for s in st) else math.inf
    out: list[str] = []
    if pr.param == "sensing.ks":
        jit = [v.jitter for v in vs]
        spr = [v.mean("samples_per_round") for v in vs]
        c_n = correlation(spr, jit)
        few = vs[0]
        best = vs[int(np.argmin(jit))]
        out.append(("Borne out" if c_n < -0.5 else "Not clearly borne out")
                   + f": few samples, more jitter. k_s = {few.label} gives {few.jitter:.3f} m "
                   f"RMS, k_s = {best.label} {best.jitter:.3f} m; the jitter follows the "
                   f"samples that actually arrive per round (correlation {c_n:+.2f}).")
        if spread <= 2 * td + 1e-9:
            out.append(f"Not borne out: more samples, faster convergence. Settling times "
                       f"agree within {spread:.2f} s (<= 2 T_d): more samples reduce the "
                       "jitter but do not speed up convergence.")
        else:
            out.append(f"Settling times spread over {spread:.2f} s across k_s; see the table "
                       "for the direction.")
        kn = vs[0].pred["knee"]
        below = [v for v in vs if v.value < kn]
        rest = [v for v in vs if v.value >= kn]
        if not rest:
            out.append(f"Not borne out: degradation at k_s = 17. The knee is at k_s* = {kn}, "
                       "nothing in this sweep comes near it and no loss occurs.")
        else:
            l_b = max((v.mean("loss_rate") for v in below), default=0.0)
            l_r = max(v.mean("loss_rate") for v in rest)
            best_b = min(below, key=lambda v: v.jitter) if below else rest[0]
            j_r = max(v.jitter for v in rest)
            s_b = [v.settling for v in below]
            s_r = [v.settling for v in rest]
            o_b = max((v.overshoot for v in below), default=0.0)
            o_r = max(v.overshoot for v in rest)
            slower = max(s_r) > max(s_b, default=0.0) + 2 * td
            at = [v for v in rest if v.value == kn]
            same = at and all(max_gap(v, at[0])[0] < 1e-9 for v in rest)
            drops = pct(max(v.mean("sample_drop_rate") for v in rest))
            worse = max(l_r - l_b, 0.0) > 0 or j_r > 1.5 * best_b.jitter
            tag = ("Borne out" if slower or o_r > o_b + 0.1 else
                   "Partly borne out" if worse else "Not borne out")
            text = (f"{tag}: degradation at the knee k_s* = {kn}. At and past it sample drops "
                    f"reach {drops} and round loss goes from {pct(l_b)} (below) to "
                    f"{pct(l_r)}; the jitter is {j_r:.3f} m against {best_b.jitter:.3f} m "
                    f"at best below the knee (k_s = {best_b.label})")
            text += (", since fewer samples arrive per round. " if j_r > best_b.jitter
                     else ". ")
            text += "Convergence slows" if slower else "Convergence does not slow"
            text += (f", the overshoot grows ({o_b:.2f} -> {o_r:.2f} m)" if o_r > o_b + 0.1
                     else f", the overshoot does not grow ({o_r:.2f} m vs up to {o_b:.2f} m "
                     "below the knee)")
            text += (", and values past the knee behave exactly as the knee." if same
                     else ".")
            out.append(text)
        return out
    ref, top = vs[0], vs[1] if len(vs) > 1 else vs[0]
    d_top, _ = max_gap(top, ref)
    out.append(("Borne out" if d_top < 0.05 else "Not borne out")
               + f": the two loosest values ({ref.label}, {top.label}) give the same "
               f"trajectory (largest gap {d_top:.3f} m).")
    worst = vs[-1]
    d_w, t_w = max_gap(worst, ref)
    j_ratio = worst.jitter / ref.jitter if ref.jitter > 0 else math.inf
    slower = worst.settling > ref.settling + 2 * td
    loss_w = worst.mean("loss_rate")
    sw, sr = fixed(worst.settling, " s", 2, "-"), fixed(ref.settling, " s", 2, "-")
    if slower or j_ratio > 1.5:
        out.append(f"Borne out, mildly: {symbol(pr.param)} = {worst.label} degrades the loop: "
                   f"jitter {worst.jitter:.3f} m vs {ref.jitter:.3f} m, overshoot "
                   f"{worst.overshoot:.2f} m vs {ref.overshoot:.2f} m, settling {sw} vs {sr}, "
                   f"round loss {pct(loss_w)}, sample drops "
                   f"{pct(worst.mean('sample_drop_rate'))}.")
    else:
        when = "during the approach" if t_w < min(worst.settling, ref.settling) else \
            "near the target"
        out.append(f"Not borne out: {symbol(pr.param)} = {worst.label} does not degrade the "
                   f"loop: jitter {worst.jitter:.3f} m vs {ref.jitter:.3f} m, settling {sw} vs "
                   f"{sr}, although {pct(worst.mean('sample_drop_rate'))} of the samples are "
                   f"dropped; the trajectories differ by at most {d_w:.2f} m, at t = "
                   f"{t_w:.2f} s ({when}).")
    return out


# -- the paper's design beside the SNC design (panels a-cal and a-snc) ---------------------
#: the verdicts that say whether a design meets its own targets
TARGETS = ("eps_u", "eps_d", "eps_c")


def design_rows(pr: PanelResult) -> list[dict[str, Any]]:
    """Per k_s of a panel: designed eps_u, eps_d, eps_c, the measured sample drop rate,
    the share of rounds with a drop (pooled, what eps_c is checked against), the round
    loss rate and the verdicts of eps_u, eps_d, eps_c."""
    out = []
    for v, vs in zip(pr.values, pr.verdicts, strict=True):
        ver = {x["bound"]: x for x in vs if x["bound"] in TARGETS and not x.get("loop")}
        out.append({"ks": int(v.value), "feasible": bool(v.pred["feasible"]),
                    "eps_u": v.pred["eps_u"], "eps_c": v.pred["eps_c"],
                    "eps_d": ver["eps_d"]["predicted"] if "eps_d" in ver else math.nan,
                    "drop_rate": v.mean("sample_drop_rate"),
                    "rounds_with_drop": ver["eps_c"]["measured"] if "eps_c" in ver else math.nan,
                    "loss_rate": v.mean("loss_rate"),
                    "verdicts": {k: ver[k]["verdict"] for k in TARGETS if k in ver},
                    "knee": int(v.pred["knee"])})
    return out


def design_comparison(paper: PanelResult, snc: PanelResult) -> list[str]:
    """fig3.md's section: the calibrated sweep designed both ways, k_s by k_s."""
    rp, rs = design_rows(paper), design_rows(snc)
    kp, kn = rp[0]["knee"], rs[0]["knee"]
    head = ("| k_s | paper: eps_u | sample drops | eps_c | rounds with a drop | verdicts "
            "eps_u/eps_d/eps_c | SNC: eps_u | sample drops | eps_c | rounds with a drop | "
            "verdicts eps_u/eps_d/eps_c |")
    lines = ["## The calibrated Fig. 3(a) designed with the SNC bound (" + snc.panel.png + ", "
             "fig3a-designs.png)", "",
             "The same sweep (W_0 = 110 kHz), once designed with the paper's exp(-theta C d) "
             "and once with `network.bound = \"snc\"`. Predicted eps are the design's; the "
             "measured rates are pooled over the seeds; verdicts as `cosim validate`'s "
             f"(violated: the whole 95 % interval above the prediction). Knees: paper {kp}, "
             f"SNC {kn}.", "", head, "|" + "---|" * head.count(" | ") + "---|"]

    def cells(r: dict[str, Any]) -> str:
        if not r["feasible"]:
            tag = " (past the knee: fallback)"
        else:
            tag = ""
        ver = "/".join(r["verdicts"].get(k, "-") for k in TARGETS)
        return (f"{num(r['eps_u'], 2)}{tag} | {pct(r['drop_rate'])} | {num(r['eps_c'], 2)} | "
                f"{pct(r['rounds_with_drop'])} | {ver}")

    for a, b in zip(rp, rs, strict=True):
        lines.append(f"| {a['ks']} | {cells(a)} | {cells(b)} |")
    bad = [r["ks"] for r in rs if r["feasible"] and "violated" in r["verdicts"].values()]
    bad_p = [r["ks"] for r in rp if r["feasible"] and "violated" in r["verdicts"].values()]
    lines += ["", "- SNC design: " + ("no eps_u, eps_d or eps_c verdict is violated at any "
                                       "k_s it accepts." if not bad else
                                       "violated at k_s = " + ", ".join(map(str, bad)) + "."),
              "- Paper's design: " + ("no target violated where it accepts k_s." if not bad_p
                                      else "its targets are violated at k_s = "
                                      + ", ".join(map(str, bad_p))
                                      + f", which it accepts (its knee is {kp})."), ""]
    return lines


def draw_designs(paper: PanelResult, snc: PanelResult, path: Path) -> None:
    """fig3a-designs.png: designed eps_u, eps_c against the measured rates, both designs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
    floor = 1e-7
    for ax, pred, meas, what in ((axes[0], "eps_u", "drop_rate", "uplink: eps_u vs sample drops"),
                                 (axes[1], "eps_c", "rounds_with_drop",
                                  "loop: eps_c vs rounds with a drop")):
        for pr, colour, name in ((paper, "#d62728", "paper (exp(-theta C d))"),
                                 (snc, "#1f77b4", "SNC")):
            rows = design_rows(pr)
            x = [r["ks"] for r in rows]
            ax.plot(x, [max(r[pred], floor) for r in rows], "--", marker="_", ms=14,
                    color=colour, label=f"{name}: designed {pred}")
            ax.plot(x, [max(r[meas], floor) if r[meas] == r[meas] else np.nan for r in rows],
                    "-o", color=colour, label=f"{name}: measured")
            ax.axvline(rows[0]["knee"] + 0.5, color=colour, ls=":", lw=1.2)
            ax.text(rows[0]["knee"] + 0.5, 2.0, f" knee {rows[0]['knee']}", color=colour,
                    fontsize=8, va="bottom", rotation=90)
        ax.set_yscale("log")
        ax.set_ylim(floor / 2, 5.0)
        ax.set_xlabel("k_s (number of sensors)")
        ax.set_ylabel(f"probability (values below {floor:g} drawn at it)")
        ax.set_title(what, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7.5)
    fig.suptitle("Fig. 3(a) calibrated (W_0 = 110 kHz): the paper's design against the SNC "
                 f"design, {paper.seeds} seed(s) of {paper.duration:g} s per k_s", fontsize=11)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(results: Sequence[PanelResult], wall: float) -> str:
    """The text of fig3.md."""
    lines = ["# Fig. 3 reproduced with the packet-level closed-loop simulation", ""]
    if results:
        r0 = results[0]
        seeds = sorted({r["seed"] for pr in results for v in pr.values for r in v.runs})
        ran = sum(pr.sweep["ran"] for pr in results)
        reused = sum(pr.sweep["reused"] for pr in results)
        x0 = ", ".join(f"{x:g}" for x in (r0.x0, 0, 0))
        lines += [f"{r0.seeds} seed(s) per value (seeds {seeds[0]}..{seeds[-1]}), "
                  f"{r0.duration:g} s each, X_ini = [{x0}]; wall time {wall:.0f} s "
                  f"({ran} replications run, {reused} reused from the store). Rates are "
                  "means over seeds, times and distances medians over seeds. Settling time: "
                  f"first time after which |position| stays below {r0.settle_band:g} m. "
                  "Overshoot: how far the position goes below 0. Jitter: RMS position over "
                  f"the last {min(JITTER_WINDOW, r0.duration):g} s. Predicted eps_u / eps_c: "
                  "the design allocation of the network stage (Theorem 1). Samples per "
                  "round: uplink samples delivered per sensing round.", ""]
    for pr in results:
        lines += [f"## {pr.panel.title} - {symbol(pr.param)} swept ({pr.panel.png})", "",
                  f"Scenario `scenarios/{pr.panel.scenario}`, {axis_name(pr.param)} swept over "
                  + ", ".join(v.label for v in pr.values) + " at " + fixed_text(pr) + ".", ""]
        lines += table(pr)
        lines += ["", "**What the simulation shows**", ""]
        lines += [f"- {o}" for o in observations(pr)]
        lines += ["", f"**The paper says**: {pr.panel.claim}", "", "**Verdict**", ""]
        lines += [f"- {o}" for o in verdict(pr)]
        lines += [""]
    by = {pr.panel.key: pr for pr in results}
    if "a-cal" in by and "a-snc" in by:
        lines += design_comparison(by["a-cal"], by["a-snc"])
    return "\n".join(lines)


def dump(results: Sequence[PanelResult]) -> dict[str, Any]:
    """The numbers behind the tables (JSON-able)."""
    out: dict[str, Any] = {}
    for pr in results:
        out[pr.panel.key] = {
            "scenario": pr.panel.scenario, "parameter": pr.param, "fixed": pr.fixed,
            "scenario_hash": pr.sweep["scenario_hash"], "store": pr.sweep["store"],
            "values": [{
                "value": v.value, "sample_drop_rate": clean(v.mean("sample_drop_rate")),
                "samples_per_round": clean(v.mean("samples_per_round")),
                "loss_rate": clean(v.mean("loss_rate")),
                "cycle_time_p50": clean(v.median("cycle_time_p50")),
                "time_to_half": clean(v.t_half), "settling_time": clean(v.settling),
                "overshoot": v.overshoot,
                "jitter_rms": v.jitter, "p1_status": v.p1_status,
                "predicted": {k: clean(x) for k, x in v.pred.items()},
                "verdicts": {x["bound"]: x["verdict"] for x in vs if x["bound"] in TARGETS},
            } for v, vs in zip(pr.values, pr.verdicts, strict=True)]}
    if "a-cal" in out and "a-snc" in out:
        by = {pr.panel.key: pr for pr in results}
        out["designs"] = {"knee_paper": design_rows(by["a-cal"])[0]["knee"],
                          "knee_snc": design_rows(by["a-snc"])[0]["knee"],
                          "paper": clean(design_rows(by["a-cal"])),
                          "snc": clean(design_rows(by["a-snc"]))}
    return out


# -- command line --------------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/fig3", help="output directory (default runs/fig3)")
    ap.add_argument("--store", default=None,
                    help="SQLite store of the replications (default OUT/fig3.sqlite); "
                         "what it holds is reused")
    ap.add_argument("--seeds", type=int, default=None,
                    help="replications per swept value (default 3; 1 with --quick)")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds per run (default 20; 2 with --quick)")
    ap.add_argument("--panels", default="a,a-cal,a-snc,b,c",
                    help="comma-separated subset of a, a-cal, a-snc, b, c")
    ap.add_argument("--jobs", type=int, default=1,
                    help=f"worker processes, 1..{MAX_WORKERS} (default 1)")
    ap.add_argument("--executor", choices=("local", "dask"), default="local",
                    help="local process pool (default) or Dask")
    ap.add_argument("--scheduler", default=None,
                    help="Dask scheduler address (default: a local cluster)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 2 s, 1 seed, at most 3 values per panel")
    args = ap.parse_args(argv)
    panels = [p.strip() for p in args.panels.split(",") if p.strip()]
    bad = [p for p in panels if p not in PANELS]
    if bad or not panels:
        ap.error(f"--panels: unknown panel(s) {', '.join(bad) or '(none)'}; "
                 f"choose from {', '.join(PANELS)}")
    args.panels = panels
    if args.seeds is None:
        args.seeds = 1 if args.quick else 3
    if args.duration is None:
        args.duration = 2.0 if args.quick else 20.0
    if args.seeds < 1:
        ap.error("--seeds: must be at least 1")
    if not args.duration > 0:
        ap.error("--duration: must be positive")
    if not 1 <= args.jobs <= MAX_WORKERS:
        ap.error(f"--jobs: must be in 1..{MAX_WORKERS}, got {args.jobs}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run (or reuse) the sweeps, draw the panels and write fig3.md / fig3.json; 0 on success."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = Path(args.store) if args.store else out / "fig3.sqlite"

    def progress(msg: str) -> None:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()

    t0 = time.perf_counter()
    try:
        results = [run_panel(key, args, store, progress) for key in args.panels]
    except RuntimeError as exc:
        progress(f"reproduce_paper: {exc}")
        return 1
    files = []
    for pr in results:
        png = out / pr.panel.png
        draw(pr, png)
        files.append(png)
    by = {pr.panel.key: pr for pr in results}
    if "a-cal" in by and "a-snc" in by:
        draw_designs(by["a-cal"], by["a-snc"], out / "fig3a-designs.png")
        files.append(out / "fig3a-designs.png")
    wall = time.perf_counter() - t0
    md = out / "fig3.md"
    md.write_text(report(results, wall), encoding="utf-8")
    js = out / "fig3.json"
    js.write_text(json.dumps(dump(results), indent=1), encoding="utf-8")
    files += [md, js]
    print(f"wrote {len(files)} files to {out.resolve()} in {wall:.0f} s (store {store}):")
    for f in files:
        print(f"  {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
