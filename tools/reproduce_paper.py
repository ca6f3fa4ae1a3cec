"""Reproduce the paper's Fig. 3 with the packet-level closed-loop simulation.

Runs the sweeps of the Fig. 3 scenarios (``scenarios/paper-fig3*.toml``),
``--seeds`` replications per swept value, and draws one PNG per panel:
position trajectories (median over seeds, light 10-90 % band, one colour per
value) with a second axis zoomed on the target position 0 to show jitter and
overshoot. ``fig3.md`` holds a table per panel (drop rates, cycle time,
settling time, overshoot, jitter, P1 status, predicted loss and knee), what
the simulation shows, and the paper's claim beside it; ``fig3.json`` the same
numbers.

    python tools/reproduce_paper.py [--out runs/fig3] [--seeds 3] [--duration 20]
                                    [--panels a,a-cal,b,c] [--jobs 1] [--quick]

Panels: ``a`` (k_s at the literal W_0 = 1.5 MHz), ``a-cal`` (k_s at the
calibrated W_0 = 110 kHz), ``b`` (W_0) and ``c`` (D_0). ``--quick`` is a
smoke run: 2 s, 1 seed, at most three values per panel.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cosim.summary import settling_time as summary_settling

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"

SETTLE_BAND = 5.0  # m: settling time is the first time after which |position| < SETTLE_BAND
JITTER_WINDOW = 5.0  # s: RMS position error over the last JITTER_WINDOW seconds
HALF = 50.0  # m: the lag of a trajectory is the first time its position falls below HALF


@dataclass(frozen=True)
class Panel:
    """One panel of Fig. 3: its key, scenario file, output name and the paper's claim."""

    key: str
    scenario: str
    png: str
    title: str
    claim: str


PANELS: dict[str, Panel] = {
    "a": Panel("a", "paper-fig3a-ks.toml", "fig3a.png", "Fig. 3(a), literal",
               "Few samples give significant jitter around 0; more samples give a smoother "
               "trajectory and faster convergence; at k_s = 17 (the knee) packet loss jumps, "
               "convergence slows sharply and the trajectory overshoots the target."),
    "a-cal": Panel("a-cal", "paper-fig3a-ks-calibrated.toml", "fig3a-calibrated.png",
                   "Fig. 3(a), calibrated",
                   "Same claim as (a); this scenario moves W_0 so that the network-stage knee "
                   "falls at the paper's k_s = 17."),
    "b": Panel("b", "paper-fig3b-w0.toml", "fig3b.png", "Fig. 3(b)",
               "Ample bandwidth (1.5 MHz, 1 MHz) gives basically the same trajectory; too "
               "little bandwidth raises delay and drops, with large fluctuations and slow "
               "convergence."),
    "c": Panel("c", "paper-fig3c-d0.toml", "fig3c.png", "Fig. 3(c)",
               "Trajectories are nearly the same for every D_0 unless the bound is too harsh "
               "to keep the loss low."),
}


# -- formatting ----------------------------------------------------------------------------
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


def _pct(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    if x < 1e-3:
        return f"{100 * x:.2g} %"
    return f"{100 * x:.1f} %"


def _sci(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    return "0" if x == 0 else f"{x:.2g}"


def _num(x: float, unit: str = "", digits: int = 2, missing: str = "n/a") -> str:
    if x is None or not math.isfinite(x):
        return missing
    return f"{x:.{digits}f}{unit}"


# -- one simulation ------------------------------------------------------------------------
def run_point(path: str, point: dict[str, Any], seed: int, duration: float) -> dict[str, Any]:
    """Simulate one swept value with one seed; the trajectory and the summary figures."""
    from cosim import scenario
    from cosim.loop import Loop

    sc = scenario.load(path).with_overrides({**point, "run.duration": duration})
    loop = Loop(sc, seed=seed)
    s = loop.run()
    up, dn = s["links"]["uplink"], s["links"]["downlink"]
    return {
        "seed": seed,
        "trajectory": [x[0] for x in loop.trajectory],
        "dt": loop.dt,
        "sample_drop_rate": up["drop_rate"],
        "downlink_drop_rate": dn["drop_rate"],
        "samples_per_round": up["delivered"] / s["rounds"] if s["rounds"] else math.nan,
        "loss_rate": s["loss_rate"],
        "cycle_time_p50": s["cycle_time_p50"],
        "p1_status": s["p1_status"],
        "eps_u": loop.alloc.eps_u,
        "eps_c": loop.alloc.eps_c,
        "D_u_max": loop.alloc.D_u_max,
        "allocation": loop.alloc_status,
        "wall": s["wall_seconds"],
    }


def predicted(sc: Any) -> dict[str, Any]:
    """The analytical model at a point: knee, feasibility, eps_u, eps_c, D_u,max.

    From :func:`cosim.budget.bounds_report`.
    """
    from cosim.budget import bounds_report

    b = bounds_report(sc)
    return {"knee": int(b["ks_knee"]), "feasible": bool(b["feasible"]),
            "eps_u": b["eps_u"], "eps_c": b["eps_c"], "D_u_max": b["D_u_max"],
            "batch_u": b["batch_clearance_u"],
            "below_batch": bool(b["uplink_deadline_below_batch"]), "note": ""}


# -- per-value statistics ------------------------------------------------------------------
def settling_time(x: np.ndarray, dt: float, band: float = SETTLE_BAND) -> float:
    """First time [s] after which |x| stays below ``band`` m (NaN if it never does).

    :func:`cosim.summary.settling_time` with the band as a share of |x(0)|.
    """
    return summary_settling(np.arange(x.size) * dt, x, band / abs(x[0])) if x[0] else math.nan


def overshoot(x: np.ndarray) -> float:
    """How far the position goes below the target 0 (m; 0 if it never does)."""
    return float(max(0.0, -np.min(x)))


def jitter(x: np.ndarray, dt: float, window: float = JITTER_WINDOW) -> float:
    """RMS position error over the last ``window`` seconds (the whole run if shorter)."""
    n = max(1, min(x.size, int(round(window / dt)) + 1))
    tail = x[-n:]
    return float(np.sqrt(np.mean(tail**2)))


@dataclass
class ValueResult:
    """All seeds of one swept value, with the statistics the table reports."""

    value: float
    label: str
    runs: list[dict[str, Any]]
    pred: dict[str, Any]
    traj: np.ndarray = field(init=False)  # (seeds, steps)
    dt: float = field(init=False)

    def __post_init__(self) -> None:
        self.runs.sort(key=lambda r: r["seed"])
        self.traj = np.array([r["trajectory"] for r in self.runs], dtype=float)
        self.dt = float(self.runs[0]["dt"])

    def mean(self, key: str) -> float:
        """Mean over seeds of a per-run figure."""
        v = [r[key] for r in self.runs if r[key] is not None and math.isfinite(r[key])]
        return float(np.mean(v)) if v else math.nan

    def median(self, key: str) -> float:
        """Median over seeds of a per-run figure."""
        v = [r[key] for r in self.runs if r[key] is not None and math.isfinite(r[key])]
        return float(np.median(v)) if v else math.nan

    @property
    def settling(self) -> float:
        """Median settling time over seeds (NaN if most seeds never settle)."""
        v = [settling_time(x, self.dt) for x in self.traj]
        return float(np.median([math.inf if math.isnan(s) else s for s in v])) \
            if v else math.nan

    @property
    def t_half(self) -> float:
        """Median over seeds of the first time the position falls below HALF (s)."""
        v = []
        for x in self.traj:
            i = np.flatnonzero(x < HALF)
            v.append(i[0] * self.dt if i.size else math.inf)
        return float(np.median(v))

    @property
    def overshoot(self) -> float:
        """Median overshoot below 0 over seeds (m)."""
        return float(np.median([overshoot(x) for x in self.traj]))

    @property
    def jitter(self) -> float:
        """Median RMS position over the last 5 s over seeds (m)."""
        return float(np.median([jitter(x, self.dt) for x in self.traj]))

    @property
    def p1_status(self) -> dict[str, int]:
        """P1 solve statuses summed over seeds."""
        out: dict[str, int] = {}
        for r in self.runs:
            for k, n in r["p1_status"].items():
                out[k] = out.get(k, 0) + int(n)
        return out

    @property
    def allocation(self) -> str:
        """The design allocations used ("optimal", "infeasible_fallback")."""
        return ", ".join(sorted({r["allocation"] for r in self.runs}))


@dataclass
class PanelResult:
    """A panel's sweep: its scenario, the swept parameter and the value results."""

    panel: Panel
    param: str
    label: str
    fixed: dict[str, float]
    values: list[ValueResult]
    duration: float
    seeds: int


# -- running the sweeps --------------------------------------------------------------------
def plan(panels: Sequence[str], quick: bool) -> list[tuple[str, Any, list[dict[str, Any]]]]:
    """The scenarios and sweep points to run, per panel."""
    from cosim import scenario

    out = []
    for key in panels:
        sc = scenario.load(SCENARIOS / PANELS[key].scenario)
        points = sc.sweep_points()
        if quick and len(points) > 3:
            points = [points[0], points[len(points) // 2], points[-1]]
        out.append((key, sc, points))
    return out


def run_all(panels: Sequence[str], seeds: int, duration: float, quick: bool, jobs: int,
            progress: Callable[[str], None]) -> list[PanelResult]:
    """Run every (panel, value, seed) and collect the results per panel."""
    todo = plan(panels, quick)
    tasks = [(key, i, point, seed)
             for key, _sc, points in todo for i, point in enumerate(points)
             for seed in range(1, seeds + 1)]
    paths = {key: str(SCENARIOS / PANELS[key].scenario) for key, _, _ in todo}
    results: dict[tuple[str, int], list[dict[str, Any]]] = {}
    t0 = time.perf_counter()

    def note(done: int, key: str, point: dict[str, Any], seed: int) -> None:
        (param, v), = point.items()
        el = time.perf_counter() - t0
        eta = el / done * (len(tasks) - done)
        progress(f"[{done:3d}/{len(tasks)}] fig3 {key:5s} {symbol(param)} = "
                 f"{fmt_value(param, v):>9s} seed {seed}  elapsed {el:5.0f} s, "
                 f"left ~{eta:4.0f} s")

    if jobs <= 1:
        for n, (key, i, point, seed) in enumerate(tasks, 1):
            results.setdefault((key, i), []).append(
                run_point(paths[key], point, seed, duration))
            note(n, key, point, seed)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            futs = {ex.submit(run_point, paths[key], point, seed, duration):
                    (key, i, point, seed) for key, i, point, seed in tasks}
            for n, fut in enumerate(as_completed(futs), 1):
                key, i, point, seed = futs[fut]
                results.setdefault((key, i), []).append(fut.result())
                note(n, key, point, seed)

    out = []
    for key, sc, points in todo:
        sw = sc.data["sweep"]
        param = sw["parameter"]
        vals = []
        for i, point in enumerate(points):
            psc = sc.with_overrides({**point, "run.duration": duration})
            v = point[param]
            vals.append(ValueResult(float(v), fmt_value(param, v), results[(key, i)],
                                    predicted(psc)))
        fixed = {"ks": sc["sensing"]["ks"], "W_0": sc["network"]["bandwidth_total"],
                 "D_0": sc["network"]["cycle_deadline"], "T_d": sc["plant"]["dt"]}
        out.append(PanelResult(PANELS[key], param, sw.get("label") or param, fixed, vals,
                               duration, seeds))
    return out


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
    """Draw a panel: full trajectories, a zoom around position 0, and jitter / drops per value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, az, aj) = plt.subplots(1, 3, figsize=(16, 4.8), dpi=100,
                                     gridspec_kw={"width_ratios": [1.0, 1.15, 0.75]})
    cmap = plt.get_cmap("tab10")
    settle = [v.settling for v in pr.values]
    finite = [s for s in settle if math.isfinite(s)]
    # the zoom starts once every value has settled (or at half the run)
    t_zoom = min(pr.duration / 2, max(finite) + 1.0) if finite else pr.duration / 2
    t_ylim = min(t_zoom + 2.0, pr.duration * 0.75)  # y range from the jitter, not the tail
    styles = ["-", "--", "-.", ":"]
    zoom_max = 0.0
    for k, v in enumerate(pr.values):
        c = cmap(k % 10)
        ls = styles[k % len(styles)]
        t = np.arange(v.traj.shape[1]) * v.dt
        med = np.median(v.traj, axis=0)
        lo, hi = np.quantile(v.traj, [0.1, 0.9], axis=0)
        lab = (f"{symbol(pr.param)} = {v.label}: sample drops {_pct(v.mean('sample_drop_rate'))}, "
               f"rounds lost {_pct(v.mean('loss_rate'))}")
        for a in (ax, az):
            a.fill_between(t, lo, hi, color=c, alpha=0.15, linewidth=0)
            a.plot(t, med, color=c, lw=1.4, ls=ls, label=lab)
        sel = t >= t_ylim
        if sel.any():
            zoom_max = max(zoom_max, float(np.max(np.abs(np.concatenate([lo[sel], hi[sel]])))))
    for a in (ax, az):
        a.axhline(0.0, color="k", lw=0.7, ls="--")
        a.set_xlabel("time t (s)")
        a.grid(alpha=0.3)
    ax.axhline(SETTLE_BAND, color="grey", lw=0.8, ls=":")
    ax.set_ylabel("position (m)")
    ax.set_xlim(0, pr.duration)
    ax.set_title("position trajectory (target 0 m; dotted: 5 m settling band)", fontsize=9)
    ax.legend(title=f"{axis_name(pr.param)}: median of {pr.seeds} seed(s)", fontsize=7.5,
              title_fontsize=8, loc="upper right", framealpha=0.9)
    az.set_xlim(t_zoom, pr.duration)
    ylim = 1.3 * zoom_max if zoom_max > 0 else 1.0
    az.set_ylim(-ylim, ylim)
    az.set_ylabel("position (m), zoomed")
    az.set_title(f"zoom on the target 0 m from t = {t_zoom:.1f} s: jitter and overshoot "
                 "(band: 10-90 % over seeds)", fontsize=9)
    # per value: jitter of each seed (dots), its median (bar) and the sample drop rate
    xs = np.arange(len(pr.values))
    win = min(JITTER_WINDOW, pr.duration)
    for k, v in enumerate(pr.values):
        c = cmap(k % 10)
        per_seed = [jitter(x, v.dt) for x in v.traj]
        aj.bar(k, v.jitter, color=c, alpha=0.55, width=0.6)
        aj.plot([k] * len(per_seed), per_seed, "o", color=c, ms=3.5, mec="k", mew=0.4)
    aj.set_xticks(xs, [v.label for v in pr.values], rotation=45 if len(xs) > 5 else 0,
                  fontsize=8)
    aj.set_xlabel(axis_name(pr.param))
    aj.set_ylabel(f"RMS position over the last {win:g} s (m)")
    aj.set_title("jitter per value (bar: median, dots: seeds)\nline: uplink sample drop rate",
                 fontsize=9)
    aj.grid(axis="y", alpha=0.3)
    ad = aj.twinx()
    ad.plot(xs, [100 * v.mean("sample_drop_rate") for v in pr.values], "k.-", lw=1, ms=5)
    ad.set_ylabel("sample drop rate (%)")
    ad.set_ylim(0, 100)
    fig.suptitle(panel_title(pr), fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path)
    plt.close(fig)


# -- the report ----------------------------------------------------------------------------
def table(pr: PanelResult) -> list[str]:
    """The panel's Markdown table, one row per swept value."""
    win = min(JITTER_WINDOW, pr.duration)
    head = (f"| {symbol(pr.param)} | sample drop rate (uplink) | predicted eps_u | "
            "samples per round | round loss rate | predicted eps_c | cycle time p50 | "
            f"time to {HALF:g} m | settling time (|x| < {SETTLE_BAND:g} m) | overshoot below 0 "
            f"| RMS position, last {win:g} s | P1 status (all seeds) | allocation | knee k_s* |")
    rows = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for v in pr.values:
        p1 = ", ".join(f"{k} {n}" for k, n in sorted(v.p1_status.items()))
        feas = "" if v.pred["feasible"] else " (infeasible)"
        rows.append(
            f"| {v.label} | {_pct(v.mean('sample_drop_rate'))} | {_sci(v.pred['eps_u'])} | "
            f"{v.mean('samples_per_round'):.1f} | {_pct(v.mean('loss_rate'))} | "
            f"{_sci(v.pred['eps_c'])} | {_num(1e3 * v.median('cycle_time_p50'), ' ms', 1)} | "
            f"{_num(v.t_half, ' s', 2, 'not reached')} | "
            f"{_num(v.settling, ' s', 2, 'not settled')} | {_num(v.overshoot, ' m')} | "
            f"{_num(v.jitter, ' m', 3)} | {p1} | {v.allocation} | "
            f"{v.pred['knee']}{feas} |")
    return rows


def _maxdiff(a: ValueResult, b: ValueResult) -> tuple[float, float]:
    """Largest gap between two values' median trajectories (m) and when it occurs (s)."""
    n = min(a.traj.shape[1], b.traj.shape[1])
    d = np.abs(np.median(a.traj[:, :n], 0) - np.median(b.traj[:, :n], 0))
    i = int(np.argmax(d))
    return float(d[i]), i * a.dt


def _corr(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson correlation, NaN when either side is constant or too short."""
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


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
        out.append(f"Convergence: the median settling time (|x| < {SETTLE_BAND:g} m) ranges "
                   f"{min(fin):.2f}-{max(fin):.2f} s across {sym}"
                   + (" (within one plant step T_d)" if max(fin) - min(fin)
                      <= pr.fixed["T_d"] + 1e-9 else "")
                   + (f"; {len(st) - len(fin)} value(s) never settle" if len(fin) < len(st)
                      else "")
                   + (_span(f"; the time to reach {HALF:g} m", thf) if thf else "") + ".")
    else:
        out.append(f"Convergence: no value settles within {pr.duration:g} s "
                   f"(|x| < {SETTLE_BAND:g} m).")
    jit = [v.jitter for v in vs]
    spr = [v.mean("samples_per_round") for v in vs]
    i_lo, i_hi = int(np.argmin(jit)), int(np.argmax(jit))
    c_n = _corr(spr, jit)
    flat = (max(jit) - min(jit)) <= 0.1 * float(np.mean(jit))
    out.append(f"Jitter (RMS position over the last {win:g} s): from {jit[i_lo]:.3f} m "
               f"({sym} = {vs[i_lo].label}) to {jit[i_hi]:.3f} m ({sym} = {vs[i_hi].label})"
               + ("; flat (within 10 %)" if flat else
                  f"; correlation with the samples delivered per round: {c_n:+.2f}"
                  if math.isfinite(c_n) else "") + ".")
    if len(vs[0].runs) > 1:
        rng = [(float(np.ptp([jitter(x, v.dt) for x in v.traj])), v) for v in vs]
        w, wv = max(rng, key=lambda r: r[0])
        per = [jitter(x, wv.dt) for x in wv.traj]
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
            f"{sym} = {v.label}: {_pct(v.mean('sample_drop_rate'))} vs {_sci(v.pred['eps_u'])}"
            + (" (D_u,max below one batch's clearance)" if v.pred["below_batch"] else "")
            for v in bad) + ". Rounds still get through with fewer samples: "
            + ", ".join(f"{v.mean('samples_per_round'):.1f} of {k}"
                        for v, k in zip(bad, ks, strict=True))
            + " samples per round, round loss at most "
            + _pct(max(v.mean("loss_rate") for v in bad)) + ".")
    else:
        out.append("Sample drops stay of the order of the predicted eps_u or below for every "
                   "value (max " + _pct(max(v.mean("sample_drop_rate") for v in vs)) + ").")
    loss = [v.mean("loss_rate") for v in vs]
    out.append(f"Round loss rate: at most {_pct(max(loss))}.")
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
            d = max(_maxdiff(v, at[0])[0] for v in past)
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
            d, t = _maxdiff(v, ref)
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
        c_n = _corr(spr, jit)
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
            same = at and all(_maxdiff(v, at[0])[0] < 1e-9 for v in rest)
            drops = _pct(max(v.mean("sample_drop_rate") for v in rest))
            worse = max(l_r - l_b, 0.0) > 0 or j_r > 1.5 * best_b.jitter
            tag = ("Borne out" if slower or o_r > o_b + 0.1 else
                   "Partly borne out" if worse else "Not borne out")
            text = (f"{tag}: degradation at the knee k_s* = {kn}. At and past it sample drops "
                    f"reach {drops} and round loss goes from {_pct(l_b)} (below) to "
                    f"{_pct(l_r)}; the jitter is {j_r:.3f} m against {best_b.jitter:.3f} m "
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
    d_top, _ = _maxdiff(top, ref)
    out.append(("Borne out" if d_top < 0.05 else "Not borne out")
               + f": the two loosest values ({ref.label}, {top.label}) give the same "
               f"trajectory (largest gap {d_top:.3f} m).")
    worst = vs[-1]
    d_w, t_w = _maxdiff(worst, ref)
    j_ratio = worst.jitter / ref.jitter if ref.jitter > 0 else math.inf
    slower = worst.settling > ref.settling + 2 * td
    loss_w = worst.mean("loss_rate")
    sw, sr = _num(worst.settling, " s", 2, "-"), _num(ref.settling, " s", 2, "-")
    if slower or j_ratio > 1.5:
        out.append(f"Borne out, mildly: {symbol(pr.param)} = {worst.label} degrades the loop: "
                   f"jitter {worst.jitter:.3f} m vs {ref.jitter:.3f} m, overshoot "
                   f"{worst.overshoot:.2f} m vs {ref.overshoot:.2f} m, settling {sw} vs {sr}, "
                   f"round loss {_pct(loss_w)}, sample drops "
                   f"{_pct(worst.mean('sample_drop_rate'))}.")
    else:
        when = "during the approach" if t_w < min(worst.settling, ref.settling) else \
            "near the target"
        out.append(f"Not borne out: {symbol(pr.param)} = {worst.label} does not degrade the "
                   f"loop: jitter {worst.jitter:.3f} m vs {ref.jitter:.3f} m, settling {sw} vs "
                   f"{sr}, although {_pct(worst.mean('sample_drop_rate'))} of the samples are "
                   f"dropped; the trajectories differ by at most {d_w:.2f} m, at t = "
                   f"{t_w:.2f} s ({when}).")
    return out


def report(results: Sequence[PanelResult], wall: float) -> str:
    """The text of fig3.md."""
    lines = ["# Fig. 3 reproduced with the packet-level closed-loop simulation", ""]
    if results:
        r0 = results[0]
        lines += [f"{r0.seeds} seed(s) per value (seeds 1..{r0.seeds}), {r0.duration:g} s each, "
                  f"X_ini = [100, 0, 0]; wall time {wall:.0f} s. Rates are means over seeds, "
                  "times and distances medians over seeds. Settling time: first time after "
                  f"which |position| stays below {SETTLE_BAND:g} m. Overshoot: how far the "
                  "position goes below 0. Jitter: RMS position over the last "
                  f"{min(JITTER_WINDOW, r0.duration):g} s. Predicted eps_u / eps_c: the "
                  "design allocation of the network stage (Theorem 1). Samples per round: "
                  "uplink samples delivered per sensing round.", ""]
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
    return "\n".join(lines)


def dump(results: Sequence[PanelResult]) -> dict[str, Any]:
    """The numbers behind the tables (JSON-able)."""
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return x

    out: dict[str, Any] = {}
    for pr in results:
        out[pr.panel.key] = {
            "scenario": pr.panel.scenario, "parameter": pr.param, "fixed": pr.fixed,
            "values": [{
                "value": v.value, "sample_drop_rate": clean(v.mean("sample_drop_rate")),
                "samples_per_round": clean(v.mean("samples_per_round")),
                "loss_rate": clean(v.mean("loss_rate")),
                "cycle_time_p50": clean(v.median("cycle_time_p50")),
                "time_to_half": clean(v.t_half), "settling_time": clean(v.settling),
                "overshoot": v.overshoot,
                "jitter_rms": v.jitter, "p1_status": v.p1_status,
                "predicted": {k: clean(x) for k, x in v.pred.items()},
            } for v in pr.values]}
    return out


# -- command line --------------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/fig3", help="output directory (default runs/fig3)")
    ap.add_argument("--seeds", type=int, default=None,
                    help="replications per swept value (default 3; 1 with --quick)")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds per run (default 20; 2 with --quick)")
    ap.add_argument("--panels", default="a,a-cal,b,c",
                    help="comma-separated subset of a, a-cal, b, c")
    ap.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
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
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the sweeps, draw the panels and write fig3.md / fig3.json; 0 on success."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tty = sys.stderr.isatty()

    def progress(msg: str) -> None:
        sys.stderr.write(("\r" + msg + "\x1b[K") if tty else msg + "\n")
        sys.stderr.flush()

    t0 = time.perf_counter()
    results = run_all(args.panels, args.seeds, args.duration, args.quick, args.jobs, progress)
    if tty:
        sys.stderr.write("\n")
    files = []
    for pr in results:
        png = out / pr.panel.png
        draw(pr, png)
        files.append(png)
    wall = time.perf_counter() - t0
    md = out / "fig3.md"
    md.write_text(report(results, wall), encoding="utf-8")
    js = out / "fig3.json"
    js.write_text(json.dumps(dump(results), indent=1), encoding="utf-8")
    files += [md, js]
    print(f"wrote {len(files)} files to {out.resolve()} in {wall:.0f} s:")
    for f in files:
        print(f"  {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
