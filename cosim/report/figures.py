"""The figure of ``cosim replay --plot`` (matplotlib, Agg/SVG, no pyplot state).

Panels over simulated time [s]: position [m]; velocity [m/s]; acceleration
and the applied command u [m/s^2]; per-link delay [ms] of delivered packets
against D_max, drops marked; and, when the log has ``/control/p1``, the
allocation W_u, W_d [kHz] and the loop loss eps_c (both log scale).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure

__all__ = ["ReplayFigureData", "replay_figure"]

_COLORS = {"uplink": "#1f77b4", "downlink": "#ff7f0e"}
_DROP_COLORS = {"uplink": "#6a3d9a", "downlink": "#d62728"}
_RASTER_ABOVE = 5000  # scatter with more points is rasterised in SVG output


@dataclass
class ReplayFigureData:
    """What the figure shows (thinned series; ``*_stride``: keep every k-th row).

    ``plant``: rows (t [s], position [m], velocity [m/s], acceleration [m/s^2],
    u [m/s^2]); ``delivered`` / ``dropped``: per link rows (t_depart [s],
    delay [s]); ``d_max``: per link the design bound [s] (NaN if unknown);
    ``p1``: rows (t, W_u [Hz], W_d [Hz], eps_c, D_u_max [s], D_d_max [s]) or
    None; ``settling_time`` [s] or None; ``settling_threshold`` [m].
    """

    title: str
    plant: np.ndarray
    plant_stride: int
    delivered: dict[str, np.ndarray]
    dropped: dict[str, np.ndarray]
    totals: dict[str, tuple[int, int]]  # link -> (delivered, dropped) packets in the log
    strides: dict[str, int]  # link -> stride of its delivered series
    d_max: dict[str, float]
    p1: np.ndarray | None
    settling_time: float | None
    settling_threshold: float
    truncated: bool = False


def _thin_note(stride: int) -> str:
    return f" (every {stride}th point shown)" if stride > 1 else ""


def _scatter(ax, rows: np.ndarray, **kw) -> None:
    if rows.size:
        ax.scatter(rows[:, 0], rows[:, 1] * 1e3, rasterized=len(rows) > _RASTER_ABOVE, **kw)


def replay_figure(data: ReplayFigureData, path: str | os.PathLike[str]) -> None:
    """Draw the replay figure to ``path`` (format from the extension: .png or .svg)."""
    has_p1 = data.p1 is not None and len(data.p1) > 0
    n = 5 if has_p1 else 4
    heights = [1.0, 0.8, 0.8, 1.3] + ([1.0] if has_p1 else [])
    fig = Figure(figsize=(11, 2.3 * sum(heights) + 0.8), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, gridspec_kw={"height_ratios": heights})
    title = data.title + ("  [truncated log]" if data.truncated else "")
    fig.suptitle(title, fontsize=13, fontweight="bold")
    pl = data.plant
    t = pl[:, 0] if pl.size else np.zeros(0)

    ax = axes[0]
    ax.plot(t, pl[:, 1] if pl.size else t, color="k", lw=1.4, label="position")
    thr = data.settling_threshold
    if thr > 0 and math.isfinite(thr):
        ax.axhspan(-thr, thr, color="tab:green", alpha=0.12,
                   label=f"settling band |position| < {thr:.3g} m")
    if data.settling_time is not None:
        ax.axvline(data.settling_time, color="tab:green", ls="--", lw=1.2,
                   label=f"settled at {data.settling_time:.3g} s")
    if pl.size and np.ptp(pl[:, 1:4], axis=0).max() == 0:
        ax.text(0.02, 0.5, "the state stays at x0 (zero commands, e.g. an open-loop run)",
                transform=ax.transAxes, ha="left", va="center", fontsize=9, color="0.35")
    ax.set_ylabel("position [m]")
    ax.set_title("plant state" + _thin_note(data.plant_stride), loc="left", fontsize=10)
    ax.legend(loc="center right", fontsize=8)

    ax = axes[1]
    ax.plot(t, pl[:, 2] if pl.size else t, color="tab:purple", lw=1.2)
    ax.set_ylabel("velocity [m/s]")

    ax = axes[2]
    if pl.size:
        ax.plot(t, pl[:, 3], color="tab:brown", lw=1.2, label="acceleration")
        ax.step(t, pl[:, 4], where="post", color="tab:gray", lw=1.0, alpha=0.9,
                label="applied command u")
    ax.set_ylabel("accel., u [m/s$^2$]")
    ax.legend(loc="best", fontsize=8)

    ax = axes[3]
    delays = [r[:, 1] for r in (*data.delivered.values(), *data.dropped.values()) if r.size]
    bounds = [d for d in data.d_max.values() if math.isfinite(d)]
    if has_p1:
        bounds += [float(np.nanmax(data.p1[:, k])) for k in (4, 5)
                   if np.isfinite(data.p1[:, k]).any()]
    all_d = np.concatenate(delays) if delays else np.zeros(0)
    all_d = all_d[all_d > 0]
    log_y = bool(all_d.size and bounds and max(bounds) > 10 * float(np.median(all_d)))
    for link in ("uplink", "downlink"):
        ok, dr = data.delivered.get(link), data.dropped.get(link)
        n_ok, n_dr = data.totals.get(link, (0, 0))
        if ok is not None:
            _scatter(ax, ok, s=6, color=_COLORS[link], alpha=0.6, lw=0,
                     label=f"{link} delivered ({n_ok})")
        if dr is not None and n_dr:
            _scatter(ax, dr, s=22, marker="x", color=_DROP_COLORS[link], lw=1.0,
                     label=f"{link} dropped ({n_dr})")
        key = 4 if link == "uplink" else 5
        if has_p1 and np.isfinite(data.p1[:, key]).any():
            last = data.p1[:, key][np.isfinite(data.p1[:, key])][-1]
            ax.step(data.p1[:, 0], data.p1[:, key] * 1e3, where="post", color=_COLORS[link],
                    ls="--", lw=1.8, zorder=4, label=f"{link} D_max (P1; last {last * 1e3:.3g} ms)")
        elif math.isfinite(data.d_max.get(link, math.nan)):
            d = data.d_max[link]
            ax.axhline(d * 1e3, color=_COLORS[link], ls="--", lw=1.8, zorder=4,
                       label=f"{link} D_max = {d * 1e3:.3g} ms")
    ax.set_ylabel("delay [ms]" + (" (log scale)" if log_y else ""))
    if log_y:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    thin = ", ".join(f"{k} every {v}th point" for k, v in data.strides.items() if v > 1)
    ax.set_title("packet delay (t_depart - t_enqueue) at departure"
                 + (f" ({thin} shown)" if thin else ""), loc="left", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)

    if has_p1:
        ax = axes[4]
        p1 = data.p1
        ax.step(p1[:, 0], p1[:, 1] / 1e3, where="post", color=_COLORS["uplink"], label="W_u")
        ax.step(p1[:, 0], p1[:, 2] / 1e3, where="post", color=_COLORS["downlink"], label="W_d")
        ax.set_yscale("log")
        ax.set_ylabel("bandwidth [kHz]")
        ax.set_title("P1 allocation", loc="left", fontsize=10)
        eps = p1[:, 3]
        ax2 = ax.twinx()
        pos = np.where(eps > 0, eps, np.nan)
        ax2.step(p1[:, 0], pos, where="post", color="tab:red", lw=1.2, label="eps_c")
        if np.isfinite(pos).any():
            ax2.set_yscale("log")
        ax2.set_ylabel("loop loss eps_c [1]", color="tab:red")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3,
                  fontsize=8, borderaxespad=0.2, frameon=False)

    for a in axes:
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("simulated time [s]")
    fig.savefig(path, dpi=110)
