"""The report of a validation store: one self-contained ``index.html`` and ``summary.md``.

:func:`write_report` reads every scenario of the store (or one, by hash
prefix), pools each sweep point's replications
(:func:`cosim.montecarlo.analysis.analyse_point`) and writes to the output
directory:

* ``index.html``: figures embedded as base64 PNG (no external files needed):
  per scenario the loss / cycle-time sweep figure, the trajectory bands and,
  per point, the delay and cycle-time CCDFs with the verdict table;
* ``summary.md``: the same tables in Markdown, linking the figures;
* for a scenario whose points run several loops: a capacity table (per point,
  the predicted network stage against the worst loop's measured loss), the
  comparison figure of every loop against its own prediction
  (:mod:`cosim.report.loop_figures`) and one part per loop holding the figures
  and tables above for that loop (:mod:`cosim.report.loops`);
* ``figures/*.png``: the figures as files.

Files are written to a temporary name and renamed, so a failed report
leaves no half-written file behind.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from cosim.atomic import write_atomic
from cosim.fmt import num
from cosim.montecarlo.analysis import analyse_point
from cosim.montecarlo.stats import value_unit
from cosim.montecarlo.store import Store
from cosim.report import loop_figures, loops, mc_figures
from cosim.report.snc_curves import snc_curves

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em;
max-width:1500px;color:#222}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:2em}
h3{margin-top:1.6em}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f2f2f2}td.l,th.l{text-align:left}
td.holds{background:#d9f2dd;color:#145a22;font-weight:600}
td.violated{background:#f9d6d5;color:#8a1512;font-weight:600}
td.inconclusive{background:#eee;color:#555}
img{max-width:100%;border:1px solid #eee}
.note{color:#555;font-size:.9em;max-width:70em}
code{background:#f4f4f4;padding:0 .2em}
"""

_NOTE = (
    "Intervals are 95 % (Clopper-Pearson for probabilities, order statistics for quantiles, "
    "percentile bootstrap for the effective bandwidth and the cost). A bound <b>holds</b> when "
    "the whole interval is on its safe side (upper bounds: CI high &le; predicted; the "
    "stability share is a floor), is <b>violated</b> when the whole interval is on the other "
    "side, and is <b>inconclusive</b> otherwise: a prediction of 1e-111 can never be confirmed "
    "by simulation, only contradicted. Probabilities are pooled over replications as if "
    "packets were independent; packets of one synchronous batch are not, so pooled intervals "
    "of drop rates are optimistic when drops come in bursts. Delay CCDFs count a dropped "
    "packet as later than every d; the cycle-time CCDF counts a lost round as late."
)


def _g(x: Any, digits: int = 3) -> str:
    """A number of the report's tables: 3 significant digits unless told."""
    return num(x, digits)


def _at(v: dict[str, Any]) -> str:
    at = v.get("at")
    b = v["bound"]
    if at is None:
        return ""
    if b in ("delay_violation", "cycle_time"):
        return f"d = {at * 1e3:.4g} ms"
    if b == "departure_eb":
        return f"theta = {at:.3g} 1/bit"
    if b == "cycle_time_p99":
        return "q = 0.99"
    return _g(at)


def _unit(v: dict[str, Any]) -> str:
    u = value_unit(v["bound"])
    return f" {u}" if u else ""


def _theta(v: dict[str, Any]) -> str:
    t = v.get("theta")
    if t is None:
        return ""
    if v["bound"] == "delay_violation":
        return f"{t} ({v['theta_value']:.3g} 1/bit)"
    return str(t)


def _rows(verdicts: list[dict[str, Any]]) -> list[list[str]]:
    out = []
    for v in verdicts:
        u = _unit(v)
        out.append([v["bound"], v.get("link") or "", _at(v), _theta(v), _g(v["predicted"]) + u,
                    _g(v["measured"]) + u, f"[{_g(v['ci_low'])}, {_g(v['ci_high'])}]",
                    _g(v["ratio"]), v["verdict"]])
    return out


def _per_point(counts: list[int]) -> str:
    """A count per sweep point in words: ``2`` if all are equal, else ``2, 3, 5``."""
    return str(counts[0]) if len(set(counts)) == 1 else ", ".join(map(str, counts)) or "none"


_HEAD = ["bound", "link", "at", "theta", "predicted", "measured", "95 % CI", "ratio",
         "verdict"]


def _html_table(verdicts: list[dict[str, Any]]) -> str:
    rows = ["<table class='verdicts'><tr>" + "".join(
        f"<th class='l'>{h}</th>" if i < 4 else f"<th>{h}</th>" for i, h in enumerate(_HEAD))
        + "</tr>"]
    for r in _rows(verdicts):
        cells = []
        for i, c in enumerate(r):
            cls = "l" if i < 4 else ""
            if i == len(r) - 1:
                cls = c
            cells.append(f"<td class='{cls}'>{html.escape(c)}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(rows) + "</table>"


def _md_table(verdicts: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(_HEAD) + " |", "|" + "---|" * len(_HEAD)]
    for r in _rows(verdicts):
        r = r[:-1] + [f"**{r[-1]}**"]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    return "\n".join(lines)


def _kv_html(pairs: list[tuple[str, str]]) -> str:
    return "<table>" + "".join(f"<tr><th class='l'>{html.escape(k)}</th><td>{html.escape(v)}"
                               "</td></tr>" for k, v in pairs) + "</table>"


def _point_pairs(pt: dict[str, Any]) -> list[tuple[str, str]]:
    p, m = pt["predicted"], pt["measured"]
    up, dn = m["links"]["uplink"], m["links"]["downlink"]
    ctl, stb, lp = m["control"], m["stability"], m["loop"]
    return [
        ("replications (ok / failed)", f"{pt['replications']} / {pt.get('failed', 0)}"),
        ("allocation", f"{p['allocation']}: W_u = {_g(p['W_u'])} Hz, W_d = {_g(p['W_d'])} Hz"),
        ("predicted eps_u, eps_d, eps_c",
         f"{_g(p['eps_u'])}, {_g(p['eps_d'])}, {_g(p['eps_c'])}"),
        ("predicted D_u,max, D_d,max, D_c,max (s)",
         f"{_g(p['D_u_max'])}, {_g(p['D_d_max'])}, {_g(p['D_c_max'])}"),
        ("theta_u, theta*_u, theta_d, theta*_d (1/bit)",
         f"{_g(p['theta_u'])}, {_g(p['theta_star_u'])}, {_g(p['theta_d'])}, "
         f"{_g(p['theta_star_d'])}"),
        ("C_u, C_d at theta (bit/s)", f"{_g(p['C_u'])}, {_g(p['C_d'])}"),
        ("measured drop rate uplink, downlink", f"{_g(up['drop_rate'])}, {_g(dn['drop_rate'])}"),
        ("measured round loss, rounds with a drop",
         f"{_g(lp['round_loss'])}, {_g(lp['any_drop_rate'])} of {lp['rounds']} rounds"),
        ("delay p99 uplink, downlink (s)", f"{_g(up['delay_p99'])}, {_g(dn['delay_p99'])}"),
        ("cycle time p50, p99 (s)", f"{_g(lp['cycle_time_p50'])}, {_g(lp['cycle_time_p99'])}"),
        ("cost J realised (mean, 95 % CI)",
         f"{_g(ctl['J_mean'], 5)} [{_g(ctl['J_mean_ci'][0], 5)}, {_g(ctl['J_mean_ci'][1], 5)}]"),
        ("settled share, median settling time (s), median final |position| (m)",
         f"{_g(ctl['settled_share'])}, {_g(ctl['settling_time_median'])}, "
         f"{_g(ctl['final_error_median'])}"),
        ("Theorem 3: inequality held / V decreased / V decreased where it held",
         f"{_g(stb['held_share'])} / {_g(stb['converged_share'])} / "
         f"{_g(stb['held_converged_share'])} ({stb['solves']} solves)"),
    ]


def _label(ov: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in ov.items()) or "base scenario"


def _write(path: Path, data: bytes | str) -> None:
    write_atomic(path, data, fsync=False)  # whole or not at all (cosim.atomic)


def _sections(st: Store, scenario: str | None, reps: int | None) -> list[dict[str, Any]]:
    scs = st.scenarios()
    if scenario:
        scs = [s for s in scs if s["hash"].startswith(scenario)]
        if not scs:
            raise LookupError(f"no scenario with hash {scenario!r} in the store")
    out = []
    for s in scs:
        data = json.loads(s["scenario"])
        pts = st.points(s["hash"])
        models = [p["model"] for p in pts]
        multi = loops.section_is_multi(models)
        analysed = []
        for p in pts:
            rows = st.records(s["hash"], p["point"], reps)
            a = analyse_point(p["model"], rows, curves=True)
            a["overrides"] = p["overrides"]
            a["failed"] = sum(1 for f in st.failures(s["hash"], reps) if f["point"] == p["point"])
            if multi:
                a["loops"] = loops.per_loop(s["scenario"], p["overrides"], p["model"], a)
            analysed.append(a)
        out.append({"hash": s["hash"], "source": s["source"] or "(scenario)", "data": data,
                    "scenario": s["scenario"],
                    "points": analysed, "models": models, "multi": multi})
    return out


class _Doc:
    """The HTML and Markdown being written, and the figures saved beside them."""

    def __init__(self, figdir: Path) -> None:
        self.figdir = figdir
        self.h: list[str] = []
        self.md: list[str] = []
        self.figures: list[str] = []

    def fig(self, name: str, png: bytes, alt: str) -> None:
        """Save a figure, link it from the Markdown and embed it in the HTML."""
        path = self.figdir / name
        _write(path, png)
        self.figures.append(str(path))
        b64 = base64.b64encode(png).decode()
        self.md += [f"![{alt}](figures/{name})", ""]
        self.h.append(f"<p><img alt='{html.escape(alt)}' src='data:image/png;base64,{b64}'></p>")

    def heading(self, level: int, text: str) -> None:
        """A heading of ``level`` (2: a scenario) in both documents."""
        self.h.append(f"<h{level}>{html.escape(text)}</h{level}>")
        self.md += ["#" * level + " " + text, ""]


def _view(doc: _Doc, view: list[tuple[int, dict[str, Any], dict[str, Any]]], tag: str,
          param: str | None, label: str | None, level: int, loop: str = "",
          scenario_json: str | None = None) -> None:
    """The sweep figure, the trajectories and every point of one loop (or of the one loop).

    ``view``: (point index, one-loop analysis, model) per point; ``loop``: the loop's
    name in a section of several loops."""
    usable = [(a, m) for _i, a, m in view if a["replications"] > 0]
    if usable:
        doc.heading(level, "Loss and cycle time, measured against predicted")
        doc.fig(f"{tag}-sweep.png", mc_figures.sweep_figure(
            [a for a, _m in usable], [m for _a, m in usable], param, label),
            "loss and cycle time per point")
        doc.heading(level, "Trajectories")
        doc.fig(f"{tag}-trajectories.png",
                mc_figures.trajectory_figure([a for a, _m in usable], param, label),
                "position bands over replications")
    for i, p, model in view:
        lab = _label(p["overrides"])
        doc.heading(level, f"Point {i}{f' (loop {loop})' if loop else ''}: {lab}")
        doc.h.append(_kv_html(_point_pairs(p)))
        doc.md += [f"- {k}: {v}" for k, v in _point_pairs(p)] + [""]
        if p["replications"] > 0:
            snc = (snc_curves(scenario_json, p["overrides"], model, loop)
                   if scenario_json else None)
            doc.fig(f"{tag}-point{i}-ccdf.png", mc_figures.point_figure(
                model, p, f"{f'loop {loop}, ' if loop else ''}point {i}: {lab}  "
                f"({p['replications']} replications)", snc),
                f"point {i} delay and cycle-time CCDFs")
        doc.h.append(_html_table(p["verdicts"]))
        doc.md += [_md_table(p["verdicts"]), ""]


def _loops_part(doc: _Doc, sec: dict[str, Any], tag: str, param: str | None,
                label: str | None) -> None:
    """A section of several loops: the capacity table, the comparison figure, then one
    part per loop with the one-loop figures and tables."""
    pts = sec["points"]
    eps_max = sec["data"].get("network", {}).get("eps_max")
    doc.heading(3, "Capacity: predicted against simulated")
    note = ("Per point, the worst loop. The network stage is infeasible past the predicted "
            "capacity (every loop then runs on the fallback allocation); the simulated "
            f"capacity is where some loop's share of rounds with a drop exceeds eps_max = "
            f"{num(eps_max, 3)} (yes: every loop's 95 % CI is within it, no: some loop's "
            "whole CI is above it).")
    doc.h.append(f"<p class='note'>{html.escape(note)}</p>")
    doc.md += [note, ""]
    rows = loops.capacity_rows(pts, [_label(p["overrides"]) for p in pts], eps_max)
    doc.h.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>"
                                         for c in loops.CAPACITY_HEAD) + "</tr>"
                 + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                           for r in rows) + "</table>")
    doc.md += ["| " + " | ".join(loops.CAPACITY_HEAD) + " |",
               "|" + "---|" * len(loops.CAPACITY_HEAD)]
    doc.md += ["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in rows] + [""]
    xs = mc_figures._sweep_x(pts, param)
    doc.fig(f"{tag}-loops.png", loop_figures.comparison_figure(
        [{"x": x, "infeasible": loops.infeasible(p["loops"]), "loops": p["loops"]}
         for x, p in zip(xs, pts, strict=True)], eps_max=eps_max, parameter=param,
        label=label), "every loop against its own prediction")
    for name, view in loops.loop_views(pts).items():
        doc.heading(3, f"Loop {name}")
        _view(doc, view, f"{tag}-{name}", param, label, 4, name, sec["scenario"])


def write_report(store: str | Path, out: str | Path, *, scenario: str | None = None,
                 reps: int | None = None) -> dict[str, Any]:
    """Write ``index.html``, ``summary.md`` and ``figures/`` for a store into ``out``.

    ``scenario``: only the scenario whose hash starts with it; ``reps``: only
    replications with index < reps. Returns the paths written.
    """
    out = Path(out)
    with Store(store, create=False) as st:
        sections = _sections(st, scenario, reps)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    doc = _Doc(figdir)
    h, md = doc.h, doc.md
    h += [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>cosim validation report"
          f"</title><style>{_CSS}</style></head><body>",
          "<h1>cosim Monte Carlo validation</h1>",
          f"<p class='note'>Store <code>{html.escape(str(store))}</code>. {_NOTE}</p>"]
    md += ["# cosim Monte Carlo validation", "",
           f"Store `{store}`. " + _NOTE.replace("<b>", "**").replace("</b>", "**")
           .replace("&le;", "<="), ""]
    for sec in sections:
        tag = sec["hash"][:12]
        sw = sec["data"].get("sweep", {})
        param, label = sw.get("parameter"), sw.get("label")
        pts = sec["points"]
        n_reps = [p["replications"] for p in pts]
        doc.heading(2, f"{sec['source']} (hash {tag})")
        desc = (f"{len(pts)} point(s)" + (f", sweep over <code>{html.escape(param)}</code> = "
                f"{html.escape(str(sw.get('values')))}" if param else "")
                + f"; replications per point: {_per_point(n_reps)}.")
        if sec["multi"]:
            desc += (" Loops per point: " + _per_point([len(p["loops"]) for p in pts])
                     + "; every loop is judged on its own (verdicts carry the loop's name).")
        h.append(f"<p>{desc}</p>")
        md += [desc.replace("<code>", "`").replace("</code>", "`"), ""]
        tally_rows = [(i, _label(p["overrides"]), p["replications"], p.get("failed", 0),
                       p["tally"]) for i, p in enumerate(pts)]
        h.append("<table><tr><th>point</th><th class='l'>overrides</th><th>replications</th>"
                 "<th>failed</th><th>holds</th><th>violated</th><th>inconclusive</th></tr>"
                 + "".join(f"<tr><td>{i}</td><td class='l'>{html.escape(lab)}</td><td>{n}</td>"
                           f"<td>{f}</td><td class='holds'>{t['holds']}</td>"
                           f"<td class='violated'>{t['violated']}</td>"
                           f"<td class='inconclusive'>{t['inconclusive']}</td></tr>"
                           for i, lab, n, f, t in tally_rows) + "</table>")
        md += ["| point | overrides | replications | failed | holds | violated | inconclusive |",
               "|---|---|---|---|---|---|---|"]
        md += [f"| {i} | {lab} | {n} | {f} | {t['holds']} | {t['violated']} | "
               f"{t['inconclusive']} |" for i, lab, n, f, t in tally_rows]
        md.append("")
        if sec["multi"]:
            _loops_part(doc, sec, tag, param, label)
        else:
            _view(doc, [(i, p, sec["models"][i]) for i, p in enumerate(pts)], tag, param,
                  label, 3, scenario_json=sec["scenario"])
    if not sections:
        h.append("<p>The store holds no scenario.</p>")
        md.append("The store holds no scenario.")
    h.append("</body></html>")
    out.mkdir(parents=True, exist_ok=True)
    _write(out / "index.html", "\n".join(h))
    _write(out / "summary.md", "\n".join(md) + "\n")
    return {"html": str(out / "index.html"), "markdown": str(out / "summary.md"),
            "figures": doc.figures}
