"""``network.bound = "snc"`` with shared links only where the merged batch bounds the traffic.

The shared design treats the loops' merged arrivals as one batch per T_s
(docs/model.md section 2.12): an envelope when every loop is synchronous and
periodic with the same period (all start at t = 0: the same phase too).
Anything else is refused at validation, exit 2, one line naming
``network.bound``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cosim import scenario
from cosim.budget import network_model, shared_allocations
from cosim.errors import ScenarioError

ROOT = Path(__file__).resolve().parents[1]


def _toml(run: str, sensing: str, *loops: str) -> str:
    head = (f"[run]\nduration = 1.0\n{run}\n[sensing]\n{sensing}\n"
            '[network]\nsharing = "shared"\nbound = "snc"\nbandwidth_total = 3e6\n')
    return head + "".join(f"[[loops]]\n{body}\n" for body in loops)


REFUSED = {
    "staggered": _toml("", "", 'name = "a"', 'name = "b"\nsensing.phase = "staggered"'),
    "period": _toml("", "", 'name = "a"', 'name = "b"\nsensing.period = 0.1'),
    "poisson-copies": _toml('mode = "open-loop"', 'ks = 1\narrivals = "poisson"',
                            'name = "m"\ncount = 3'),
}
ACCEPTED = {
    "same-period-synchronous": _toml("", "", 'name = "a"', 'name = "b"\nsensing.ks = 4'),
    "copies": _toml("", "", 'name = "m"\ncount = 3'),
    "one-staggered-loop": _toml("", 'phase = "staggered"', 'name = "a"'),
}


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_refused_with_one_line_naming_the_key(case, tmp_path):
    path = _write(tmp_path, REFUSED[case])
    with pytest.raises(ScenarioError, match=r"^network\.bound: "):
        scenario.load(path)
    # the same scenario with the paper's bound is fine: the refusal is the bound's
    scenario.load(path, ["network.bound='effective-capacity'"])


def test_cli_contract(tmp_path):
    path = _write(tmp_path, REFUSED["staggered"])
    r = subprocess.run([sys.executable, "-m", "cosim", "bounds", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith("cosim: error: network.bound: ") and "synchronous" in r.stderr


@pytest.mark.parametrize("case", sorted(ACCEPTED))
def test_accepted_where_the_merged_batch_is_an_envelope(case, tmp_path):
    sc = scenario.load(_write(tmp_path, ACCEPTED[case]))
    loops = [s for _, s in sc.loop_scenarios()]
    models, allocs, agg, best = shared_allocations(loops)
    # the merged batch carries every loop's bits of a period (one batch, one period)
    assert agg.ks * agg.beta == pytest.approx(sum(m.ks * m.beta for m in models))
    assert {m.period for m in models} == {agg.period}
    assert network_model(loops[0]).bound is not None and best.eps_c <= 1.0
