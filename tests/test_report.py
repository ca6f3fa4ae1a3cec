"""Validation reports: paper Table I and the calibrated Fig. 3(a) sweep at a modest N."""

from __future__ import annotations

import argparse
import base64
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cosim import scenario
from cosim.montecarlo.sweep import validate

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
FIG3A = str(ROOT / "scenarios" / "paper-fig3a-ks-calibrated.toml")
SHORT = ["run.duration=4"]
N = 2
BOUNDS = {"eps_u", "eps_d", "eps_c", "round_loss", "cycle_time", "cycle_time_p99",
          "delay_violation", "departure_eb", "stability"}
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A store with Table I and the calibrated Fig. 3(a) sweep, N = 2, 4 s each."""
    path = tmp_path_factory.mktemp("mc") / "validate.sqlite"
    validate(scenario.load(TABLE1, SHORT), N, workers=2, store=str(path), progress=False)
    return path


@pytest.fixture(scope="module")
def fig3a_report(store, tmp_path_factory):
    """``cosim validate FIG3A --reps 2 --report DIR`` (through cmd_validate)."""
    from cosim.cli.validate import cmd_validate

    out = tmp_path_factory.mktemp("fig3a-report")
    ns = argparse.Namespace(scenario=FIG3A, reps=N, executor=None, workers=2, scheduler=None,
                            store=str(store), report=str(out), batch_size=None,
                            overrides=SHORT, json=False)
    assert cmd_validate(ns) == 0
    return out


@pytest.fixture(scope="module")
def whole_report(store, fig3a_report, tmp_path_factory):
    """``cosim report STORE --out DIR`` of the whole store (through cmd_report), made once."""
    from cosim.cli.validate import cmd_report

    out = tmp_path_factory.mktemp("whole-report")
    assert cmd_report(argparse.Namespace(store=str(store), out=str(out), scenario=None)) == 0
    return out


def _images(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in
            re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)]


def _md_points(md: str) -> dict[str, list[list[str]]]:
    """Verdict table rows of summary.md, per '### Point' heading."""
    out: dict[str, list[list[str]]] = {}
    current = None
    for line in md.splitlines():
        if line.startswith("### Point"):
            current = line
            out[current] = []
        elif current and line.startswith("| ") and not line.startswith("| bound"):
            out[current].append([c.strip() for c in line.strip("|").split("|")])
    return out


def test_validate_report_for_calibrated_fig3a(fig3a_report):
    html = (fig3a_report / "index.html").read_text()
    md = (fig3a_report / "summary.md").read_text()
    imgs = _images(html)
    # sweep figure, trajectory bands and one CCDF figure per k_s value
    assert len(imgs) == 2 + 8
    assert all(img.startswith(PNG) and len(img) > 10_000 for img in imgs)
    files = sorted((fig3a_report / "figures").glob("*.png"))
    assert len(files) == 10
    for f in files:
        assert f.read_bytes().startswith(PNG)
        assert f"figures/{f.name}" in md
    assert html.count("<table class='verdicts'>") == 8
    points = _md_points(md)
    assert len(points) == 8
    for heading, rows in points.items():
        assert BOUNDS - {"stability"} <= {r[0] for r in rows}, heading
        assert {r[-1].strip("*") for r in rows} <= {"holds", "violated", "inconclusive"}
    # k_s = 16: the uplink deadline is below one batch's clearance, drops far above eps_u
    ks16 = next(rows for h, rows in points.items() if "sensing.ks = 16" in h)
    eps_u = next(r for r in ks16 if r[0] == "eps_u")
    assert eps_u[-1] == "**violated**"
    assert "Trajectories" in html
    assert f"; replications per point: {N}." in md  # a count, not a Python list


def test_report_command_for_the_whole_store(whole_report):
    out = whole_report
    html = (out / "index.html").read_text()
    md = (out / "summary.md").read_text()
    assert len(_images(html)) == 3 + 10  # Table I: sweep, bands, one point
    assert "paper-table1.toml" in html and "paper-fig3a-ks-calibrated.toml" in html
    points = _md_points(md)
    assert len(points) == 9
    table1 = next(iter(points.values()))
    kinds = {r[0] for r in table1}
    assert BOUNDS <= kinds
    rows = {(r[0], r[1], r[3].split(" ")[0]) for r in table1}
    for link in ("uplink", "downlink"):
        assert ("delay_violation", link, "design") in rows
        assert ("delay_violation", link, "true") in rows
    # at Table I the predicted losses are ~1e-111: never confirmed, never contradicted
    eps = {r[0]: r[-1] for r in table1 if r[0] in ("eps_u", "eps_d", "eps_c")}
    assert set(eps.values()) == {"**inconclusive**"}
    assert "departure_eb" in md and "theta*_u" in md


def test_report_of_one_scenario_by_hash(store, fig3a_report, tmp_path):
    from cosim.montecarlo.store import Store
    from cosim.report.html import write_report

    with Store(store) as st:
        h = st.scenarios()[0]["hash"]
    paths = write_report(store, tmp_path / "one", scenario=h[:10])
    assert len(_images(Path(paths["html"]).read_text())) == 3
    with pytest.raises(LookupError):
        write_report(store, tmp_path / "none", scenario="zzzz")


def test_report_missing_store_is_a_usage_error(tmp_path):
    from cosim.cli import UsageError
    from cosim.cli.validate import cmd_report

    with pytest.raises(UsageError, match="no such file"):
        cmd_report(argparse.Namespace(store=str(tmp_path / "nope.sqlite"),
                                      out=str(tmp_path / "o"), scenario=None))
    assert not (tmp_path / "o").exists()


def test_cosim_report_subprocess(store, fig3a_report, tmp_path):
    from cosim.montecarlo.store import Store

    with Store(store) as st:  # one scenario: the command's path, not the whole store again
        h = st.scenarios()[0]["hash"]
    r = subprocess.run([sys.executable, "-m", "cosim", "report", str(store), "--out",
                        str(tmp_path / "r"), "--scenario", h[:10]], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "r" / "index.html").is_file() and (tmp_path / "r" / "summary.md").is_file()
    bad = subprocess.run([sys.executable, "-m", "cosim", "report", str(tmp_path / "x.sqlite"),
                          "--out", str(tmp_path / "x")], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_two_reports_of_one_store_are_identical(store, whole_report, tmp_path):
    """No wall-clock value in a report: the same store gives the same pages, and its
    scenarios come in the order they were stored."""
    from cosim.cli.validate import cmd_report
    from cosim.montecarlo.store import Store

    pages = [[(whole_report / f).read_bytes() for f in ("index.html", "summary.md")]]
    out = tmp_path / "again"
    assert cmd_report(argparse.Namespace(store=str(store), out=str(out), scenario=None)) == 0
    pages.append([(out / f).read_bytes() for f in ("index.html", "summary.md")])
    assert pages[0] == pages[1]
    with Store(store, create=False) as st:
        sources = [s["source"] for s in st.scenarios()]
        created = st.conn.execute("SELECT created FROM scenario").fetchall()
    assert [Path(s).name for s in sources] == ["paper-table1.toml",  # the fixtures' order
                                               "paper-fig3a-ks-calibrated.toml"]
    assert all(c == (None,) for c in created)


def test_validate_prints_where_the_report_is_after_the_results(tmp_path, capsys):
    from cosim.cli.validate import cmd_validate

    ns = argparse.Namespace(scenario=TABLE1, reps=1, executor=None, workers=1, scheduler=None,
                            store=str(tmp_path / "s.sqlite"), report=str(tmp_path / "r"),
                            batch_size=None, overrides=["run.duration=1"], json=False)
    capsys.readouterr()
    assert cmd_validate(ns) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("cosim validate: ")
    assert lines[-1] == (f"report written to {tmp_path / 'r' / 'index.html'} and "
                         f"{tmp_path / 'r' / 'summary.md'}")
