"""Run one scenario: build the loop, log it to MCAP, return the summary.

Used by ``cosim run`` and by the Monte Carlo executors. A run interrupted by
SIGINT or SIGTERM (``handle_signals=True``) still finishes its log (summary
and footer written, after the metadata record ``interrupted`` naming the signal
and the simulated time reached, docs/model.md section 4.6): the signal is never
acted on in the middle of a log write, and a second signal while the log is being
finished is ignored;
:class:`Interrupted` carries the exit status (130 or 143). A SIGKILL-ed run
leaves ``RUN.mcap.<pid>.<random>.part``, readable up to its last flush (the loop flushes
every second of wall time).

:func:`verify_log` re-runs a logged scenario and seed and compares the two
logs (``cosim replay --verify``); an interrupted log, with a re-run stopped just past
the time it records.
"""

from __future__ import annotations

import os
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cosim.errors import EngineError, LogPathError, UsageError
from cosim.progress import ProgressBar
from cosim.scenario import Scenario
from cosim.version import __version__

if TYPE_CHECKING:
    from cosim.engine.result import CellResult


class Interrupted(BaseException):
    """The run was stopped by a signal; ``status`` is 128 + the signal number.

    A ``BaseException`` (like ``KeyboardInterrupt``) so that no ``except
    Exception`` in the simulation swallows it; its ``args`` are
    ``(status, summary)`` so that copies (SimPy re-creates exceptions it
    throws into waiting processes) keep the status.
    """

    def __init__(self, status: int, summary: dict[str, Any] | None = None) -> None:
        super().__init__(status, summary)
        self.status = status
        self.summary = summary

    def __str__(self) -> str:
        return f"interrupted (exit status {self.status})"


#: the package whose code a signal never cuts: the log writer and what it calls back
_LOG_PACKAGE = "cosim.log"


def _in_log_code(frame: Any) -> bool:
    """True if ``frame`` or one of its callers runs code of :mod:`cosim.log` (a log write:
    orjson's fallback, the file object foxglove-sdk's writer calls back, a flush)."""
    while frame is not None:
        name = frame.f_globals.get("__name__", "")
        if name == _LOG_PACKAGE or name.startswith(_LOG_PACKAGE + "."):
            return True
        frame = frame.f_back
    return False


class Stopped(BaseException):
    """The run reached ``stop_after`` (:func:`simulate_scenario`), its log closed; a
    ``BaseException`` so that no ``except Exception`` in the simulation takes it for an
    error. ``args``: the simulated time [s] it stopped at."""


def _stopping(progress: Callable[[float], None] | None,
              stop_after: float) -> Callable[[float], None]:
    """``progress`` that raises :class:`Stopped` once the simulated time passes
    ``stop_after`` [s] (every event up to ``stop_after`` has been processed then)."""
    def report(t: float) -> None:
        if progress is not None:
            progress(t)
        if t > stop_after:
            raise Stopped(t)
    return report


class _SignalGuard:
    """SIGINT/SIGTERM -> :class:`Interrupted`, never in the middle of a log write.

    The handler raises at once unless a guarded log's code is running (``on_signal``
    set by :class:`_GuardedLog`, and a frame of :mod:`cosim.log` on the stack) or
    ``depth > 0`` (the log being opened or flushed); then the signal is remembered,
    and ``on_signal`` has the log's next write raise it, after writing its message.
    Without a guarded log (``--no-log``) nothing would raise it later, so cosim.log
    code (a module being imported) does not hold it. The handler calls ``on_signal``
    whenever it runs, so if something swallows the exception, the next log write
    raises it again. Once ``closing`` is set (the log is being finished), signals
    are only remembered, so a second Ctrl-C cannot cut the summary and footer; a
    signal still remembered once the log is closed is raised then
    (:func:`simulate_scenario`).
    """

    __slots__ = ("closing", "depth", "on_signal", "signum")

    def __init__(self) -> None:
        self.depth = 0
        self.signum: int | None = None
        self.closing = False
        self.on_signal: Callable[[], None] | None = None

    def handler(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
        armed = self.on_signal is not None  # a guarded log's next write will raise it
        if armed:
            self.on_signal()
        if self.depth == 0 and not self.closing and not (armed and _in_log_code(frame)):
            raise Interrupted(128 + self.signum)

    def check(self) -> None:
        """Raise the remembered signal now (after a write, and when the simulation ends)."""
        if self.signum is not None and self.depth == 0 and not self.closing:
            raise Interrupted(128 + self.signum)


class _GuardedLog:
    """A :class:`cosim.log.LogWriter` whose ``write``/``flush`` a signal cannot cut.

    Until a signal comes, ``write`` is the writer's own bound method (an instance
    slot: a logged message costs no call more than the writer's); the guard's
    handler defers a signal that lands inside the log's code and arms this log
    (``guard.on_signal``), and from then on ``write`` writes the message and then
    raises the signal. ``armed`` (a paced run: the next message may be wall seconds
    away) has every write raise a signal it held as soon as it returns, at a call
    per message.
    """

    __slots__ = ("_guard", "_writer", "write")

    def __init__(self, writer: Any, guard: _SignalGuard, *, armed: bool = False) -> None:
        self._writer = writer
        self._guard = guard
        self.write: Callable[[str, float, Any], None] = writer.write
        guard.on_signal = self._arm
        if armed:
            self._arm()

    def _arm(self) -> None:
        self.write = self._write_then_raise

    def _write_then_raise(self, topic: str, t: float, msg: Any) -> None:
        g = self._guard
        g.depth += 1
        try:
            self._writer.write(topic, t, msg)
        finally:
            g.depth -= 1
        g.check()

    def flush(self) -> None:
        g = self._guard
        g.depth += 1
        try:
            self._writer.flush()
        finally:
            g.depth -= 1
        g.check()


def default_log_path(sc: Scenario, seed: int) -> Path:
    """``runs/<scenario name>-seed<N>.mcap`` under the current directory."""
    stem = Path(sc.source).stem if sc.source else "scenario"
    return Path("runs") / f"{stem}-seed{seed}.mcap"


class Progress(ProgressBar):
    """Simulated-time progress of one run, on stderr, for runs longer than a few seconds."""

    def __init__(self, total: float, label: str = "simulating", min_wall: float = 2.0) -> None:
        super().__init__(label, min_wall=min_wall)
        self.total = total

    def __call__(self, t: float) -> None:
        if self.enabled:
            rate = t / max(self.elapsed, 1e-9)
            self.draw(t / self.total if self.total > 0 else 1.0,
                      f"{t:7.2f}/{self.total:g} s simulated ({rate:.2f} sim-s per wall-s)")


def run_scenario(sc: Scenario, **options: Any) -> dict[str, Any]:
    """:func:`simulate_scenario` (same options), returning the summary of ``cosim run
    --json``; it has ``log`` (the path) when a log was written."""
    summary = simulate_scenario(sc, **options).summary()
    if options.get("out") is not None:
        summary["log"] = str(options["out"])
    return summary


def simulate_scenario(
    sc: Scenario,
    *,
    seed: int | None = None,
    out: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    handle_signals: bool = False,
    engine: str = "simpy",
    live_port: int | None = None,
    realtime: float | None = None,
    on_live: Callable[[str], None] | None = None,
    stop_after: float | None = None,
) -> CellResult:
    """Simulate every loop of ``sc``; with ``out``, write the MCAP log there.

    ``seed`` overrides ``run.seed``; ``progress`` is called with the simulated time
    [s]; ``handle_signals``: SIGINT/SIGTERM finish the log and raise
    :class:`Interrupted`. ``engine``: "simpy" (the event-driven loop, any scenario,
    logs) or "vector" (open-loop scenarios only, no log, no progress and no signal
    handling: it is quick); :class:`~cosim.errors.EngineError` if it cannot run ``sc``.
    ``live_port``: serve the topics over the Foxglove WebSocket protocol on
    127.0.0.1 at that port (0: a free one) while the run lasts
    (:class:`cosim.log.live.LiveLog`; ``on_live`` is called with its
    ``ws://`` address once it listens); ``realtime``: simulated seconds per wall
    second (:class:`cosim.engine.pacing.Pacer`; None: unpaced). Neither changes
    the result. :class:`~cosim.errors.UsageError` naming ``--live``/``--port``
    if the server cannot start. ``stop_after`` [s]: stop at the first progress report
    past that simulated time, close the log (no record of it) and raise :class:`Stopped`
    (:func:`verify_log` of an interrupted log; the events up to there are the full run's).
    """
    from cosim import engine as engines
    from cosim.engine.cell import Cell
    from cosim.log.live import TeeLog
    from cosim.spec import loop_specs

    if engine != "simpy":
        if live_port is not None or realtime is not None:
            raise EngineError(f"--engine {engine}: no live view and no real-time pacing "
                              "(they need the simpy engine)")
        specs = loop_specs(sc, seed)
        for spec in specs:
            engines.check(spec, engine, log=out is not None)
        return engines.run_cell(specs, engine)
    seed = int(sc["run"]["seed"] if seed is None else seed)
    old: dict[int, Any] = {}
    guard = _SignalGuard()
    if handle_signals:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, guard.handler)
    writer = None
    live = None
    loop = None
    try:
        if live_port is not None:
            live = _start_live(live_port)
            if on_live is not None:
                on_live(live.url)
        if out is not None:
            from cosim.log import LogBusy, LogWriter

            try:
                Path(out).parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise LogPathError(f"--out: cannot create the folder of {out} "
                                   f"({exc.strerror or exc})") from None
            resolved = sc.canonical()
            resolved["run"] = {**resolved["run"], "seed": seed}
            guard.depth += 1  # a signal waits until the header and metadata are written
            try:
                writer = LogWriter(str(out), scenario=resolved, seed=seed,
                                   cosim_version=__version__)
            except LogBusy as exc:  # another process is writing the same path
                raise LogPathError(f"--out: {exc}") from None
            except OSError as exc:
                raise LogPathError(f"--out: cannot write {out} ({exc.strerror or exc})") \
                    from None
            finally:
                guard.depth -= 1
            guard.check()
        sink: Any = writer if live is None else live if writer is None else TeeLog(writer, live)
        log: Any = (_GuardedLog(sink, guard, armed=realtime is not None)
                    if handle_signals and sink is not None else sink)
        if stop_after is not None:
            progress = _stopping(progress, stop_after)
        loop = Cell(loop_specs(sc, seed), log=log, progress=progress, realtime=realtime)
        result = loop.run()
        guard.closing = True  # a signal from here on cannot cut the log's summary/footer
        if writer is not None:
            writer.close()
        if guard.signum is not None:  # held in the last write, or while the log closed
            raise Interrupted(128 + guard.signum)
    except (Interrupted, KeyboardInterrupt) as exc:
        guard.closing = True
        # a KeyboardInterrupt from a solve the signal cut (cosim.control.p1): its signal
        status = (exc.status if isinstance(exc, Interrupted)
                  else 128 + guard.signum if guard.signum is not None else 130)
        if writer is not None and not writer.closed:  # cut mid-run: the log says where
            writer.mark_interrupted(signal.Signals(status - 128).name, status,
                                    loop.env.now if loop is not None else 0.0)  # model.md 4.6
            writer.close()
        try:
            partial = loop.summary() if loop is not None else None
        except Exception:  # the loop was stopped at an arbitrary point
            partial = None
        raise Interrupted(status, partial) from None
    except Stopped:  # stop_after: the log closed as it stands
        guard.closing = True
        if writer is not None:
            writer.close()
        raise
    except BaseException:
        guard.closing = True
        if writer is not None:
            writer.abort()
        raise
    finally:
        if live is not None:
            live.close()
        for s, h in old.items():
            signal.signal(s, h)
    return result


def _start_live(port: int) -> Any:
    """The live server on 127.0.0.1:``port``; :class:`UsageError` if it cannot start."""
    from cosim.log.live import LiveLog, LiveUnavailable, PortInUse

    try:
        return LiveLog(port)
    except LiveUnavailable:
        raise UsageError("--live: needs foxglove-sdk, a dependency of cosim that is not "
                         "installed (pip install foxglove-sdk)") from None
    except PortInUse as exc:
        raise UsageError(f"--port {port}: {exc}") from None


# --- verification by re-run ---------------------------------------------------------------


def verify_log(path: str) -> tuple[int, str]:
    """Re-run the logged scenario and seed and compare; (exit status, one line).

    0: identical; 1: a difference, or a log from another cosim version. A log of a run
    stopped by a signal (its ``interrupted`` record, docs/model.md 4.6) is compared with
    a re-run stopped just past the recorded time: its messages must be exactly the
    re-run's up to there.
    :raises UsageError: the scenario measures compute delay (machine dependent).
    :raises LogError: a bad log, or one with no intact message (nothing to verify).
    """
    from cosim.log.accumulator import logged_value
    from cosim.log.compare import compare_logs
    from cosim.log.reader import LogReader
    from cosim.log.replay import check_has_messages, logged_scenario

    reader = LogReader(path)
    meta = reader.metadata  # a bad seed, scenario or version field: LogError naming it
    cut = reader.interrupted
    check_has_messages(reader)
    if logged_value(meta["scenario"], "control.compute_delay", 0.0) == "measured":
        raise UsageError(f"--verify: {path} was run with control.compute_delay = 'measured' "
                         "(wall-clock solve times), so a re-run cannot reproduce it")
    if meta["cosim_version"] != __version__:
        return 1, (f"not verified: {path} was written by cosim {meta['cosim_version']}, this is "
                   f"cosim {__version__} (a re-run only reproduces a log of the same version)")
    sc = logged_scenario(reader)
    measured = [n for n, lsc in sc.loop_scenarios()
                if lsc["control"]["compute_delay"] == "measured"]
    if measured:
        raise UsageError(f"--verify: {path}: loop {measured[0]} was run with "
                         "control.compute_delay = 'measured' (wall-clock solve times), so a "
                         "re-run cannot reproduce it")
    lag = max(1e-9 * float(lsc["plant"]["dt"]) for _, lsc in sc.loop_scenarios())
    # how far to re-run: to the interrupt, or past the last intact message of a truncated
    # log (it is compared as a prefix: the re-run's later messages are not looked at; by
    # the lag a message may be written after its stamp, and 1 us for the ns rounding)
    stop: float | None = None
    if cut is not None:
        stop = cut.t
    elif reader.truncated:
        stop = max(ns for _, ns, _ in reader.messages()) / 1e9 + lag + 1e-6
    with tempfile.TemporaryDirectory(prefix="cosim-verify-") as tmp:
        out = os.path.join(tmp, "rerun.mcap")
        total = float(sc["run"]["duration"]) if stop is None else min(
            stop, float(sc["run"]["duration"]))
        progress = Progress(total, label="re-running")
        try:
            simulate_scenario(sc, seed=meta["seed"], out=out, progress=progress,
                              handle_signals=True, stop_after=stop)
        except Stopped:  # past the interrupt (or the truncated log's end): the re-run's log
            # is closed, as far as it got
            pass
        except Interrupted as exc:
            return exc.status, "not verified: interrupted"
        finally:
            progress.close()
        ok, _, line = compare_logs(path, out, cut=None if cut is None else (cut.t, lag))
        if not ok:
            rerun_versions = LogReader(out).metadata["versions"]
            changed = [f"{k} {v} vs {rerun_versions.get(k)}" for k, v in
                       meta["versions"].items() if rerun_versions.get(k) != v]
            if changed:
                line += f" (package versions differ: {', '.join(changed)})"
        elif cut is not None:
            line += (f" (the run was interrupted by {cut.signal} at t = {cut.t:.9g} s; "
                     "the re-run matched it up to there)")
    return (0 if ok else 1), line
