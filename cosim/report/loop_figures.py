"""The comparison figure of a validation of several loops (matplotlib, Agg), as PNG bytes.

:func:`comparison_figure` puts every loop of every sweep point side by side,
one marker per loop (one colour per loop name), against what the model
predicted for that loop: (a) the share of rounds with a drop and (b) the share
of rounds lost, both against the loop's eps_c (Theorem 1) and the scenario's
eps_max; (c) the 99 % quantile of the delivered cycle times [ms] against the
loop's D_c,max and D_0 (linear axis). Points whose network stage is infeasible (some loop on
the fallback allocation: past the predicted capacity) are shaded, so the figure
shows where the predicted capacity and the simulated one part. Intervals are
the 95 % intervals of the verdicts (:mod:`cosim.montecarlo.analysis`); a rate
with nothing seen is drawn as its 95 % upper limit (open triangle); a
prediction below the axis as a marker on the bottom edge.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cosim.fmt import num
from cosim.report.mc_figures import _floor, _legend_below, _png, _prob_log, plt

#: the loops of one point are spread over this width around the point's x
SPREAD = 0.7


def _colours(names: list[str]) -> dict[str, Any]:
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "viridis")
    if len(names) <= 10:
        return {n: cmap(i) for i, n in enumerate(names)}
    return {n: cmap(0.9 * i / (len(names) - 1)) for i, n in enumerate(names)}


def _f(x: Any) -> float:
    return np.nan if x is None else float(x)


def comparison_figure(points: list[dict[str, Any]], *, eps_max: float | None,
                      parameter: str | None, label: str | None) -> bytes:
    """Per-loop loss and cycle time against eps_c and D_c,max, per point (PNG).

    ``points``, per sweep point: ``x`` (the tick label), ``infeasible`` (bool) and
    ``loops`` = {name: (the loop's one-loop analysis, its model)}.
    """
    names: list[str] = []
    for p in points:
        names += [n for n in p["loops"] if n not in names]
    colour = _colours(names)
    k_max = max(len(p["loops"]) for p in points)
    step = SPREAD / max(1, k_max)
    n_max = max(max(1, a["measured"]["loop"]["rounds"]) for p in points
                for a, _m in p["loops"].values())
    bottom = min(_floor(n_max), 1e-4)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.6), layout="constrained")
    drawn: set[tuple[int, str]] = set()
    for i, p in enumerate(points):
        k = len(p["loops"])
        for j, (name, (a, m)) in enumerate(p["loops"].items()):
            x = i + (j - (k - 1) / 2) * step
            lp = a["measured"]["loop"]
            for ax_i, key in ((0, "any_drop_rate"), (1, "round_loss")):
                ax = axes[ax_i]
                est, (lo, hi) = _f(lp[key]), (_f(v) for v in lp[key + "_ci"])
                tag = (ax_i, name)
                lab = name if tag not in drawn else None
                drawn.add(tag)
                if est > 0:
                    ax.errorbar([x], [est], yerr=[[est - max(lo, bottom)], [hi - est]], fmt="o",
                                color=colour[name], ms=5, capsize=2, label=lab)
                elif np.isfinite(hi):
                    ax.plot([x], [hi], "v", color=colour[name], mfc="white", ms=6, label=lab)
                eps_c = _f(m["eps_c"])
                if np.isfinite(eps_c):
                    ax.plot([x], [max(eps_c, bottom)], "_" if eps_c >= bottom else "^",
                            color="k", ms=9 if eps_c >= bottom else 5, mew=2)
            ax = axes[2]
            est = _f(lp["cycle_time_p99"])
            lo, hi = (_f(v) for v in lp["cycle_time_p99_ci"])
            lo, hi = (lo if np.isfinite(lo) else est), (hi if np.isfinite(hi) else est)
            tag = (2, name)
            ax.errorbar([x], [est * 1e3], yerr=[[(est - lo) * 1e3], [(hi - est) * 1e3]],
                        fmt="o", color=colour[name], ms=5, capsize=2,
                        label=name if tag not in drawn else None)
            drawn.add(tag)
            dc = _f(m["D_c_max"])
            if np.isfinite(dc):
                ax.plot([x], [dc * 1e3], "_", color="k", ms=9, mew=2)
        d0 = [float(m["D_0"]) for _a, m in p["loops"].values()]
        if d0:
            axes[2].hlines(max(d0) * 1e3, i - 0.45, i + 0.45, colors="#999", lw=1.2,
                           linestyles="--")
        if p["infeasible"]:
            for ax in axes:
                ax.axvspan(i - 0.5, i + 0.5, color="#f4cccc", alpha=0.45, lw=0, zorder=0)
    for ax in axes[:2]:
        ax.plot([], [], "_", color="k", ms=9, mew=2, label=r"predicted $\epsilon_c$")
        ax.plot([], [], "^", color="k", ms=5, label=r"predicted $\epsilon_c$ below the axis")
        if eps_max:
            ax.axhline(eps_max, color="#c00", ls=":", lw=1.2, label=r"$\epsilon_{max}$")
        ax.set_yscale("log")
        _prob_log(ax.yaxis)
        ax.set_ylim(bottom, 2.0)
        ax.set_ylabel("probability")
    axes[0].set_title("rounds with a drop, per loop, against its eps_c", fontsize=10)
    axes[1].set_title("rounds lost, per loop, against its eps_c", fontsize=10)
    axes[2].plot([], [], "_", color="k", ms=9, mew=2, label=r"predicted $D_{c,max}$")
    axes[2].plot([], [], color="#999", lw=1.2, ls="--", label=r"$D_0$")
    axes[2].set_ylim(bottom=0)
    axes[2].set_ylabel("cycle time p99 (ms)")
    axes[2].set_title("cycle time p99 of delivered rounds, per loop", fontsize=10)
    if any(p["infeasible"] for p in points):
        axes[2].axvspan(np.nan, np.nan, color="#f4cccc", alpha=0.45, lw=0,
                        label="past the predicted capacity (fallback allocation)")
    x = np.arange(len(points))
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels([num(p["x"], 6) if not isinstance(p["x"], str) else p["x"]
                            for p in points], fontsize=8)
        ax.set_xlim(-0.5, len(points) - 0.5)
        ax.set_xlabel(label or parameter or "sweep point")
        ax.grid(True, which="major", alpha=0.3)
        _legend_below(ax, ncol=4 if len(names) > 6 else 2)
    fig.suptitle("every loop against its own prediction (one marker per loop; 95 % CI)",
                 fontsize=11, x=0.01, ha="left")
    return _png(fig)
