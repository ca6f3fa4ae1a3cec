"""Benchmark (not a test): the log writer's cost per message inside a run against the same
messages written in a tight loop, one process.

``tools/bench_loop.py --log-only`` finds logging dearer per message in a run than
``tools/bench_log.py`` finds the writer alone. This script tells where: it runs
the closed loop at Table I (``--duration`` simulated seconds, logged, as
``cosim run`` does) with :meth:`cosim.log.LogWriter.write` timed call by call
and its messages kept, then writes those very messages again with
a fresh :class:`~cosim.log.LogWriter` in a tight loop, timed the same way, and
prints both per message (wall, best of ``--repeat``) and their ratio. The write is the
same code with the same messages in both cases, so the ratio is what the run
around it costs the writer (caches, allocator), not the messages' content.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python tools/bench_log_inrun.py
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from cosim import scenario
from cosim.log import LogWriter
from cosim.runner import simulate_scenario

ROOT = Path(__file__).resolve().parents[1]
_WRITE = LogWriter.write


class _Timed:
    """Wall seconds spent in ``LogWriter.write`` (``perf_counter``, a cheap clock: a CPU
    clock per call would cost more than the write), and the messages written."""

    def __init__(self, keep: bool) -> None:
        self.wall = 0.0
        self.messages: list[tuple[str, float, Any]] = []
        self.keep = keep

    def __call__(self, writer: LogWriter, topic: str, t: float, msg: Any) -> None:
        w0 = time.perf_counter()
        _WRITE(writer, topic, t, msg)
        self.wall += time.perf_counter() - w0
        if self.keep:
            self.messages.append((topic, t, msg))


def in_run(sc: scenario.Scenario, out: Path) -> _Timed:
    """One logged run with every write timed."""
    timed = _Timed(keep=True)

    def write(writer: LogWriter, topic: str, t: float, msg: Any) -> None:
        timed(writer, topic, t, msg)

    LogWriter.write = write  # type: ignore[method-assign]
    try:
        simulate_scenario(sc, out=out)
    finally:
        LogWriter.write = _WRITE  # type: ignore[method-assign]
    return timed


def tight(sc: scenario.Scenario, messages: list[tuple[str, float, Any]], out: Path) -> _Timed:
    """The same messages written again, one after the other, every write timed."""
    timed = _Timed(keep=False)
    w = LogWriter(str(out), scenario=sc.data, seed=1, cosim_version="bench")
    for topic, t, msg in messages:
        timed(w, topic, t, msg)
    w.close()
    return timed


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=100.0, help="simulated s of the run")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many, interleaved")
    args = ap.parse_args(argv)
    sc = scenario.load(ROOT / "scenarios" / "paper-table1.toml",
                       [f"run.duration={args.duration}"])
    tmp = Path(tempfile.mkdtemp(prefix="cosim-bench-inrun-"))
    best = {"in the run": float("inf"), "tight loop": float("inf")}
    n = 0
    for i in range(args.repeat):
        a = in_run(sc, tmp / f"run{i}.mcap")
        b = tight(sc, a.messages, tmp / f"tight{i}.mcap")
        n = len(a.messages)
        for name, tm in (("in the run", a), ("tight loop", b)):
            best[name] = min(best[name], tm.wall)
    print(f"closed loop, Table I, {args.duration:g} s simulated: {n} messages, "
          f"best of {args.repeat} (time inside LogWriter.write: orjson and foxglove-sdk's writer)")
    for name, wall in best.items():
        print(f"  {name:10s} {1e6 * wall / n:5.2f} us per message (wall)")
    print(f"  in the run / tight loop: {best['in the run'] / best['tight loop']:.2f}x")


if __name__ == "__main__":
    main()
