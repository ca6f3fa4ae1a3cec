"""Mutation audit: apply small, realistic bugs one at a time and see which tests catch them.

Each mutation replaces one exact piece of source text (it must occur exactly once,
so a refactoring that moves the code makes the script say so instead of testing
nothing) in a temporary copy of the repository, then runs the tests meant to
catch it there. The unmutated copy is run first: a mutation counts as caught only
if those tests pass without it and fail (pytest exit status 1) with it.

    PYTHONPATH=. python tools/mutations.py            # every mutation
    PYTHONPATH=. python tools/mutations.py server_tie  # some of them, by name

Prints one line per mutation (caught / SURVIVED / not applicable) and exits 1 if
any survived.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns(".git", "runs", "__pycache__", ".pytest_cache", ".hypothesis",
                                ".ruff_cache", "*.mcap", "*.sqlite*")


@dataclass(frozen=True)
class Mutation:
    """Replace ``old`` by ``new`` in ``path``; ``tests``: pytest arguments that should fail."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    what: str


MUTATIONS = (
    Mutation(
        "delay_count_inverted", "cosim/montecarlo/worker.py",
        'gt = d.size - np.searchsorted(d, grid, side="right")',
        'gt = np.searchsorted(d, grid, side="right")',
        ("tests/test_validate_mm1.py",),
        "the worker counts delays <= d instead of > d (delivered_gt, every CCDF and "
        "delay_violation verdict)"),
    Mutation(
        "lambda_d_theta_u", "cosim/theory/allocation.py",
        "theta_q = up.decay_rate(self.lambda_u, w_u)",
        "theta_q = up.theta",
        ("tests/test_departure_truth.py",),
        "Theorem 2 (chang) with the design exponent theta_u as theta_q instead of theta*_u"),
    Mutation(
        "mc_L_u_theta_u", "cosim/montecarlo/model.py",
        'net.lambda_u, ts_u if ts_u else math.nan, th["theta"],',
        'net.lambda_u, float(up.theta), th["theta"],',
        ("tests/test_departure_truth.py",),
        "the Monte Carlo L_u(theta) prediction with theta_q = theta_u instead of theta*_u"),
    Mutation(
        "server_tie_dropped", "cosim/network/server.py",
        "if p.deadline < c:",
        "if p.deadline <= c:",
        ("tests/test_server_tie.py",),
        "ServerLink drops a packet whose completion is exactly at its deadline"),
    Mutation(
        "server_queue_tie_dropped", "cosim/network/server_queue.py",
        "late = dl < c",
        "late = dl <= c",
        ("tests/test_server_tie.py",),
        "the vector ServerQueue drops a completion exactly at its deadline"),
    Mutation(
        "warm_start_off", "cosim/control/p1.py",
        "self.warm_start = bool(warm_start)",
        "self.warm_start = False",
        ("tests/test_p1.py", "-k", "warm_start"),
        "the control stage never warm-starts IPOPT"),
)


def copy_repo(dest: Path) -> Path:
    """A copy of the working tree (uncommitted edits included) under ``dest``."""
    target = dest / "repo"
    shutil.copytree(ROOT, target, ignore=IGNORE)
    return target


def run_tests(repo: Path, tests: tuple[str, ...], first: bool) -> tuple[int, float, str]:
    """(pytest exit status, wall s, its last line) of ``tests`` run in ``repo``; ``first``:
    stop at the first failure."""
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(repo)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
    if first:
        cmd.insert(3, "-x")
    r = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    return r.returncode, time.perf_counter() - t0, lines[-1] if lines else r.stderr[-200:]


def audit(m: Mutation, scratch: Path) -> str:
    """One mutation: 'caught', 'SURVIVED', or why it could not be judged."""
    repo = copy_repo(scratch)
    try:
        src = repo / m.path
        text = src.read_text(encoding="utf-8")
        if text.count(m.old) != 1:
            return f"not applicable: {m.old!r} occurs {text.count(m.old)} times in {m.path}"
        rc, _, last = run_tests(repo, m.tests, first=True)
        if rc != 0:
            return f"not judged: the tests fail without the mutation ({last})"
        src.write_text(text.replace(m.old, m.new), encoding="utf-8")
        rc, wall, last = run_tests(repo, m.tests, first=False)
        if rc == 1:
            return f"caught    ({wall:.1f} s: {last})"
        if rc == 0:
            return f"SURVIVED  ({wall:.1f} s: {last})"
        return f"not judged: pytest exit status {rc} ({last})"
    finally:
        shutil.rmtree(repo, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", help="mutations to run (default: all)")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.names or m.name in args.names]
    unknown = set(args.names) - {m.name for m in MUTATIONS}
    if unknown:
        ap.error(f"unknown mutation(s): {', '.join(sorted(unknown))}")
    survived = 0
    with tempfile.TemporaryDirectory(prefix="cosim-mut-") as tmp:
        for m in chosen:
            print(f"{m.name}: {m.path}: {m.old!r} -> {m.new!r}", flush=True)
            print(f"    ({m.what}); tests: {' '.join(m.tests)}", flush=True)
            res = audit(m, Path(tmp))
            survived += not res.startswith("caught")
            print(f"    {res}", flush=True)
    print(f"{len(chosen) - survived} of {len(chosen)} mutations caught")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
