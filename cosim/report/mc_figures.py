"""Figures of a Monte Carlo validation (matplotlib, Agg), returned as PNG bytes.

* :func:`point_figure`: one sweep point: the delay CCDF of each link (pooled
  over replications, with its 95 % Clopper-Pearson band) against the
  Theorem 1 bounds exp(-theta C d) (design exponent) and exp(-theta* lambda
  d) (true decay rate) and the SNC bound, and the cycle-time CCDF against
  D_c,max, eps_c and the SNC cycle bound.
  Log-y; log-x, so that both the frame-scale body and D_max are visible.
  The checked delays carry a marker coloured by their verdict.
* :func:`sweep_figure`: per point, the measured drop and loss rates against
  eps_u, eps_d and eps_c, and the cycle-time quantiles against D_c,max.
  A prediction below the axis (1e-111 at Table I) is drawn as an arrow at the
  bottom with its value.
* :func:`trajectory_figure`: Fig. 3-style bands: median and 10-90 % spread of
  the position over replications, one colour per sweep value (linear, and
  |position| on a log axis to show the approach to 0).
* :func:`seed_panel_figure`: a Fig. 3 panel as ``tools/reproduce_paper.py``
  draws it: the same bands, a zoom on the target after settling, and the
  jitter of every seed per sweep value beside the uplink sample drop rate.

Units on the axes: delays and cycle times in ms, time in s, position in m.
"""

from __future__ import annotations

import io
import math
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter  # noqa: E402

from cosim.fmt import num  # noqa: E402
from cosim.montecarlo.stats import clopper_pearson  # noqa: E402

VERDICT_COLOURS = {"holds": "#2a9d3f", "violated": "#d62728", "inconclusive": "#8c8c8c"}
LINK_COLOURS = {"uplink": "#1f77b4", "downlink": "#ff7f0e"}
SNC_COLOUR = "#2a9d8f"
DPI = 100


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    plt.close(fig)
    return buf.getvalue()


def _plain_log(axis: Any) -> None:
    """Log axis with ticks at 1, 2, 5 x 10^k labelled as plain numbers, no minor labels."""
    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _prob_log(axis: Any) -> None:
    """Log probability axis: labels at decades, no minor labels."""
    axis.set_major_locator(LogLocator(base=10, numticks=12))
    axis.set_minor_formatter(NullFormatter())


def _legend_below(ax: Any, ncol: int = 2) -> None:
    ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=ncol,
              frameon=False)


def _floor(n: int) -> float:
    """Bottom of a log-y probability axis: a decade or so below 1/n."""
    return 10.0 ** math.floor(math.log10(0.3 / max(n, 1)))


def _below(ax: Any, x: float, y_bottom: float, text: str, colour: str,
           vertical: bool = True) -> None:
    """Mark a prediction that lies below the axis: an arrow at the bottom and its value."""
    ax.annotate("", xy=(x, y_bottom), xytext=(0, 16), textcoords="offset points",
                arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.0})
    if vertical:
        ax.annotate(text, xy=(x, y_bottom), xytext=(0, 19), textcoords="offset points",
                    ha="center", va="bottom", fontsize=6.5, color=colour, rotation=90)
    else:
        ax.annotate(text, xy=(x, y_bottom), xytext=(4, 6), textcoords="offset points",
                    ha="left", va="bottom", fontsize=7.5, color=colour)


def _verdict_marker(ax: Any, x: float, v: dict[str, Any]) -> None:
    """The measured value (circle) or, when nothing was seen, the upper limit (triangle)."""
    seen = bool(v["measured"]) and v["measured"] > 0
    y = v["measured"] if seen else v["ci_high"]
    ax.plot(x, y, "o" if seen else "v", ms=7, mfc=VERDICT_COLOURS[v["verdict"]], mec="k",
            mew=0.6, zorder=5)


def _snc_line(ax: Any, snc_curve: Any, bottom: float) -> None:
    """The SNC bound (d [s], probability) as a curve, where it is on the axis."""
    if snc_curve is None:
        return
    d, p = (np.asarray(x, dtype=float) for x in snc_curve)
    ax.plot(d * 1e3, np.where(p >= bottom, p, np.nan), color=SNC_COLOUR, lw=1.4,
            label="SNC bound")


def _link_panel(ax: Any, name: str, lm: dict[str, Any], curve: dict[str, Any],
                verdicts: list[dict[str, Any]], snc_curve: Any = None) -> None:
    grid = np.asarray(curve["grid"], dtype=float)
    n = int(curve["n"])
    pos = grid > 0
    g = grid[pos] * 1e3  # ms
    p = np.asarray(curve["p"], dtype=float)[pos]
    lo = np.asarray(curve["lo"], dtype=float)[pos]
    hi = np.asarray(curve["hi"], dtype=float)[pos]
    bottom = _floor(n)
    colour = LINK_COLOURS[name]
    ax.fill_between(g, np.maximum(lo, bottom), hi, step="post", color=colour, alpha=0.22,
                    lw=0, label="95 % CI (Clopper-Pearson)")
    ax.step(g, np.where(p > 0, p, np.nan), where="post", color=colour, lw=1.8,
            label=f"simulated ({n} packets)")
    theta, cap, lam, ts = lm["theta"], lm["C"], lm["lambda"], lm["theta_star"]
    d = np.geomspace(g[0], g[-1], 300) / 1e3
    if cap:
        ax.plot(d * 1e3, np.exp(-theta * cap * d), color="k", lw=1.2,
                label=r"$e^{-\theta C d}$, design $\theta$ = " + f"{theta:.3g}")
    if ts and lam:
        ax.plot(d * 1e3, np.exp(-ts * lam * d), color="k", lw=1.2, ls="--",
                label=r"$e^{-\theta^* \lambda d}$, $\theta^*$ = " + f"{ts:.3g}")
    _snc_line(ax, snc_curve, bottom)
    if lm["D_max"]:
        ax.axvline(lm["D_max"] * 1e3, color="#555", ls=":", lw=1.2)
        ax.text(lm["D_max"] * 1e3, 1.2, r" $D_{max}$", fontsize=8, color="#555", va="bottom")
    for v in verdicts:
        if v["link"] == name and v["bound"] == "delay_violation" and v["theta"] == "design":
            _verdict_marker(ax, v["at"] * 1e3, v)
    ax.set_xscale("log")
    ax.set_yscale("log")
    _plain_log(ax.xaxis)
    _prob_log(ax.yaxis)
    ax.set_ylim(bottom, 2.0)
    ax.set_xlim(g[0], g[-1])
    ax.set_xlabel("delay d (ms)")
    ax.set_ylabel("Pr{D > d}   (dropped counted as late)")
    ax.set_title(f"{name} delay CCDF", fontsize=10)
    ax.grid(True, which="major", alpha=0.3)
    _legend_below(ax)


def _cycle_panel(ax: Any, model: dict[str, Any], curves: dict[str, Any],
                 verdicts: list[dict[str, Any]], snc_curve: Any = None) -> None:
    ct = np.asarray(curves["cycle_times"], dtype=float)
    rounds = int(curves["rounds"])
    lost = rounds - ct.size
    bottom = _floor(rounds)
    dc = model["D_c_max"]
    if ct.size:
        lo_x = max(ct.min() / 1.5, 1e-6)
        hi_x = max(ct.max(), dc or 0) * 1.5
    else:
        lo_x, hi_x = 1e-4, (dc or 0.15) * 1.5
    grid = np.geomspace(lo_x, hi_x, 200)
    k = ct.size - np.searchsorted(ct, grid, side="right") + lost
    p = k / rounds if rounds else np.full(grid.size, np.nan)
    c_lo, c_hi = clopper_pearson(k, np.full(grid.size, rounds))
    ax.fill_between(grid * 1e3, np.maximum(c_lo, bottom), c_hi, step="post", color="#6a3d9a",
                    alpha=0.22, lw=0, label="95 % CI (Clopper-Pearson)")
    ax.step(grid * 1e3, np.where(p > 0, p, np.nan), where="post", color="#6a3d9a", lw=1.8,
            label=f"simulated ({rounds} rounds, {lost} lost)")
    if snc_curve is not None:
        d, pc = (np.asarray(x, dtype=float) for x in snc_curve)
        keep = (d >= grid[0]) & (d <= grid[-1])
        _snc_line(ax, (d[keep], pc[keep]), bottom)
    if dc:
        ax.axvline(dc * 1e3, color="#555", ls=":", lw=1.2)
        ax.text(dc * 1e3, 1.2, r" $D_{c,max}$", fontsize=8, color="#555", va="bottom")
        eps_c = model["eps_c"]
        if eps_c is not None:
            if eps_c >= bottom:
                ax.plot([dc * 1e3], [eps_c], "k*", ms=10,
                        label=r"predicted $\epsilon_c$ at $D_{c,max}$")
            else:
                _below(ax, dc * 1e3, bottom, f"predicted eps_c = {eps_c:.1e}", "k",
                       vertical=False)
        for v in verdicts:
            if v["bound"] == "cycle_time":
                _verdict_marker(ax, dc * 1e3, v)
    ax.set_xscale("log")
    ax.set_yscale("log")
    _plain_log(ax.xaxis)
    _prob_log(ax.yaxis)
    ax.set_ylim(bottom, 2.0)
    ax.set_xlim(grid[0] * 1e3, grid[-1] * 1e3)
    ax.set_xlabel("cycle time c (ms)")
    ax.set_ylabel("Pr{cycle > c}   (lost counted as late)")
    ax.set_title("cycle time CCDF", fontsize=10)
    ax.grid(True, which="major", alpha=0.3)
    _legend_below(ax)


def point_figure(model: dict[str, Any], analysis: dict[str, Any], title: str,
                 snc: dict[str, Any] | None = None) -> bytes:
    """Delay CCDFs of both links and the cycle-time CCDF of one point (PNG); ``snc``:
    the SNC bounds as curves, {"uplink" | "downlink" | "cycle": (d [s], probability)}
    (:func:`cosim.report.snc_curves.snc_curves`), drawn beside exp(-theta C d)."""
    curves = analysis["curves"]
    snc = snc or {}
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.0), layout="constrained")
    for ax, name in zip(axes[:2], ("uplink", "downlink"), strict=True):
        _link_panel(ax, name, model["links"][name], curves["links"][name], analysis["verdicts"],
                    snc.get(name))
    _cycle_panel(axes[2], model, curves, analysis["verdicts"], snc.get("cycle"))
    handles = [plt.Line2D([], [], ls="", marker="o", mfc=c, mec="k", label=v)
               for v, c in VERDICT_COLOURS.items()]
    handles.append(plt.Line2D([], [], ls="", marker="v", mfc="w", mec="k",
                              label="nothing seen: 95 % upper limit"))
    fig.legend(handles=handles, loc="outside upper right", ncol=4, fontsize=8, frameon=False,
               title="checks (design theta):", title_fontsize=8)
    fig.suptitle(title, fontsize=11, x=0.01, ha="left")
    return _png(fig)


def _sweep_x(points: list[dict[str, Any]], parameter: str | None) -> list[Any]:
    if parameter and all(parameter in p["overrides"] for p in points):
        return [p["overrides"][parameter] for p in points]
    return [f"point {i}" for i in range(len(points))]


def _prob_series(ax: Any, x: np.ndarray, est: list[float], lo: list[float], hi: list[float],
                 bottom: float, colour: str, label: str) -> None:
    est_a, lo_a, hi_a = (np.asarray([np.nan if v is None else v for v in vals], dtype=float)
                         for vals in (est, lo, hi))
    seen = est_a > 0
    if np.any(seen):
        yerr = np.vstack([est_a - np.maximum(lo_a, bottom), hi_a - est_a])
        ax.errorbar(x[seen], est_a[seen], yerr=yerr[:, seen], fmt="o", color=colour, ms=5,
                    capsize=3, label=f"{label} (95 % CI)")
    if np.any(~seen & np.isfinite(hi_a)):
        ax.plot(x[~seen], hi_a[~seen], "v", color=colour, ms=6, mfc="white",
                label=f"{label}: none seen, 95 % upper limit")


def _pred_marks(ax: Any, x: np.ndarray, pred: list[float | None], bottom: float, colour: str,
                label: str) -> None:
    y = np.array([np.nan if v is None else v for v in pred], dtype=float)
    shown = np.isfinite(y) & (y >= bottom)
    if np.any(shown):
        ax.hlines(y[shown], x[shown] - 0.1, x[shown] + 0.1, colors=colour, lw=2.2, label=label)
    low = np.isfinite(y) & (y < bottom)
    for xi, yi in zip(x[low], y[low], strict=True):
        _below(ax, xi, bottom, f"{yi:.0e}", colour)
    if np.any(low):
        ax.plot([], [], ls="", marker=r"$\downarrow$", ms=9, color=colour,
                label=f"{label}, below the axis")


def sweep_figure(points: list[dict[str, Any]], models: list[dict[str, Any]],
                 parameter: str | None, label: str | None) -> bytes:
    """Drop and loss rates against eps_i, eps_c, and cycle-time quantiles, per point (PNG)."""
    xv = _sweep_x(points, parameter)
    x = np.arange(len(points), dtype=float)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), layout="constrained")
    n_max = max([max(1, p["measured"]["links"]["uplink"]["delivered"]
                     + p["measured"]["links"]["uplink"]["dropped"]) for p in points])
    bottom = min(_floor(n_max), 1e-4)
    # per-packet drops
    ax = axes[0]
    for off, name, key in ((-0.15, "uplink", "eps_u"), (0.15, "downlink", "eps_d")):
        ms = [p["measured"]["links"][name] for p in points]
        _prob_series(ax, x + off, [m["drop_rate"] for m in ms],
                     [m["drop_rate_ci"][0] for m in ms], [m["drop_rate_ci"][1] for m in ms],
                     bottom, LINK_COLOURS[name], f"{name} drop rate")
        _pred_marks(ax, x + off, [p["predicted"][key] for p in points], bottom,
                    LINK_COLOURS[name], f"predicted {key}")
    ax.set_title("per-packet drop rate per link", fontsize=10)
    ax.set_ylabel("probability")
    # rounds
    ax = axes[1]
    lp = [p["measured"]["loop"] for p in points]
    _prob_series(ax, x - 0.15, [m["any_drop_rate"] for m in lp],
                 [m["any_drop_rate_ci"][0] for m in lp], [m["any_drop_rate_ci"][1] for m in lp],
                 bottom, "#6a3d9a", "rounds with a drop")
    _prob_series(ax, x + 0.15, [m["round_loss"] for m in lp],
                 [m["round_loss_ci"][0] for m in lp], [m["round_loss_ci"][1] for m in lp],
                 bottom, "#e377c2", "rounds lost")
    _pred_marks(ax, x, [p["predicted"]["eps_c"] for p in points], bottom, "k",
                r"predicted $\epsilon_c$")
    ax.set_title("loop loss per round", fontsize=10)
    for ax in axes[:2]:
        ax.set_yscale("log")
        _prob_log(ax.yaxis)
        ax.set_ylim(bottom, 2.0)
    # cycle time
    ax = axes[2]
    for key, colour, off in (("cycle_time_p50", "#17becf", -0.12),
                             ("cycle_time_p99", "#9467bd", 0.12)):
        est = np.array([np.nan if m[key] is None else m[key] for m in lp], dtype=float)
        lo = np.array([np.nan if m[key + "_ci"][0] is None else m[key + "_ci"][0] for m in lp],
                      dtype=float)
        hi = np.array([np.nan if m[key + "_ci"][1] is None else m[key + "_ci"][1] for m in lp],
                      dtype=float)
        lo_c = np.where(np.isfinite(lo), lo, est)
        hi_c = np.where(np.isfinite(hi), hi, est)
        ax.errorbar(x + off, est * 1e3, yerr=[(est - lo_c) * 1e3, (hi_c - est) * 1e3], fmt="o",
                    color=colour, ms=5, capsize=3,
                    label=f"{key[11:]} (95 % CI; an open end is not drawn)")
    dcm = np.array([np.nan if p["predicted"]["D_c_max"] is None else p["predicted"]["D_c_max"]
                    for p in points], dtype=float)
    ax.hlines(dcm * 1e3, x - 0.3, x + 0.3, colors="k", lw=2.2, label=r"predicted $D_{c,max}$")
    ax.hlines([m["D_0"] * 1e3 for m in models], x - 0.3, x + 0.3, colors="#999", lw=1.2,
              linestyles="--", label=r"$D_0$")
    ax.set_yscale("log")
    _plain_log(ax.yaxis)
    ax.set_title("cycle time of delivered rounds", fontsize=10)
    ax.set_ylabel("cycle time (ms)")
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels([num(v, 6) for v in xv], fontsize=8)
        ax.set_xlim(-0.5, len(points) - 0.5)
        ax.set_xlabel(label or parameter or "sweep point")
        ax.grid(True, which="major", alpha=0.3)
        _legend_below(ax, ncol=2)
    return _png(fig)


def draw_band(ax: Any, t: np.ndarray, band: dict[str, Any], colour: Any,
              label: str | None = None, alpha: float = 0.2, lw: float = 1.6,
              ls: str = "-") -> None:
    """The 10-90 % band (``band["q10"]`` to ``band["q90"]``, shaded) and the median
    ``band["q50"]`` (line) against ``t``."""
    ax.fill_between(t, band["q10"], band["q90"], color=colour, alpha=alpha, lw=0)
    ax.plot(t, band["q50"], color=colour, lw=lw, ls=ls, label=label)


def trajectory_figure(points: list[dict[str, Any]], parameter: str | None,
                      label: str | None) -> bytes:
    """Median and 10-90 % band of the position over replications, per point (PNG)."""
    xv = _sweep_x(points, parameter)
    fig, axes = plt.subplots(1, 2, figsize=(15, 4.8), layout="constrained")
    many = len(points) > 6
    cmap = plt.get_cmap("viridis" if many else "tab10")
    for i, (p, v) in enumerate(zip(points, xv, strict=True)):
        band = p["curves"]["position"]
        if band is None:
            continue
        c = cmap(0.9 * i / max(1, len(points) - 1)) if many else cmap(i)
        name = f"{label or parameter} = {num(v, 6)}" if parameter else "position"
        for ax, tr in ((axes[0], band), (axes[1], band["abs"])):
            draw_band(ax, band["t"], tr, c,
                      label=f"{name} (n = {band['n']})" if ax is axes[0] else None)
    axes[0].axhline(0, color="#444", lw=0.8)
    axes[0].set_ylabel("position (m)")
    axes[0].set_title("AGV position: median and 10-90 % band over replications", fontsize=10)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].set_yscale("log")
    axes[1].set_ylabel("|position| (m)")
    axes[1].set_title("|position| (log): the approach to 0 and the noise floor", fontsize=10)
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.grid(True, alpha=0.3)
    return _png(fig)


def seed_panel_figure(values: list[dict[str, Any]], *, duration: float, settle_band: float,
                      jitter_window: float, value_axis: str, legend_title: str,
                      title: str) -> bytes:
    """A Fig. 3 panel (PNG): positions, a zoom on the target 0 m, jitter per value.

    ``values``, per sweep value: ``band`` (:func:`cosim.montecarlo.analysis.bands`),
    ``label`` (legend), ``tick`` (axis tick), ``settling_time`` [s] (median; inf if
    not settled), ``jitter`` (RMS position [m] of each seed), ``jitter_median`` [m]
    and ``drop_rate`` (uplink sample drop rate, 0-1). ``duration`` [s] of the runs,
    ``settle_band`` [m] (dotted line), ``jitter_window`` [s] (axis label).
    """
    fig, (ax, az, aj) = plt.subplots(1, 3, figsize=(16, 4.8), dpi=DPI,
                                     gridspec_kw={"width_ratios": [1.0, 1.15, 0.75]})
    cmap = plt.get_cmap("tab10")
    finite = [v["settling_time"] for v in values if math.isfinite(v["settling_time"])]
    # the zoom starts once every value has settled (or at half the run)
    t_zoom = min(duration / 2, max(finite) + 1.0) if finite else duration / 2
    t_ylim = min(t_zoom + 2.0, duration * 0.75)  # y range from the jitter, not the tail
    styles = ["-", "--", "-.", ":"]
    zoom_max = 0.0
    for k, v in enumerate(values):
        c = cmap(k % 10)
        b = v["band"]
        for a in (ax, az):
            draw_band(a, b["t"], b, c, label=v["label"], alpha=0.15, lw=1.4,
                      ls=styles[k % len(styles)])
        sel = b["t"] >= t_ylim
        if sel.any():
            zoom_max = max(zoom_max, float(np.max(np.abs(np.concatenate(
                [b["q10"][sel], b["q90"][sel]])))))
    for a in (ax, az):
        a.axhline(0.0, color="k", lw=0.7, ls="--")
        a.set_xlabel("time t (s)")
        a.grid(alpha=0.3)
    ax.axhline(settle_band, color="grey", lw=0.8, ls=":")
    ax.set_ylabel("position (m)")
    ax.set_xlim(0, duration)
    ax.set_title(f"position trajectory (target 0 m; dotted: {settle_band:g} m settling band)",
                 fontsize=9)
    ax.legend(title=legend_title, fontsize=7.5, title_fontsize=8, loc="upper right",
              framealpha=0.9)
    az.set_xlim(t_zoom, duration)
    ylim = 1.3 * zoom_max if zoom_max > 0 else 1.0
    az.set_ylim(-ylim, ylim)
    az.set_ylabel("position (m), zoomed")
    az.set_title(f"zoom on the target 0 m from t = {t_zoom:.1f} s: jitter and overshoot "
                 "(band: 10-90 % over seeds)", fontsize=9)
    # per value: jitter of each seed (dots), its median (bar) and the sample drop rate
    xs = np.arange(len(values))
    for k, v in enumerate(values):
        c = cmap(k % 10)
        aj.bar(k, v["jitter_median"], color=c, alpha=0.55, width=0.6)
        aj.plot([k] * len(v["jitter"]), v["jitter"], "o", color=c, ms=3.5, mec="k", mew=0.4)
    aj.set_xticks(xs, [v["tick"] for v in values], rotation=45 if len(xs) > 5 else 0,
                  fontsize=8)
    aj.set_xlabel(value_axis)
    aj.set_ylabel(f"RMS position over the last {jitter_window:g} s (m)")
    aj.set_title("jitter per value (bar: median, dots: seeds)\nline: uplink sample drop rate",
                 fontsize=9)
    aj.grid(axis="y", alpha=0.3)
    ad = aj.twinx()
    ad.plot(xs, [100 * v["drop_rate"] for v in values], "k.-", lw=1, ms=5)
    ad.set_ylabel("sample drop rate (%)")
    ad.set_ylim(0, 100)
    fig.suptitle(title, fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _png(fig)
