"""The SQLite store of a validation: scenarios, sweep points and replications.

Default file: ``runs/validate.sqlite`` (relative to the working directory).
Tables:

* ``scenario(hash, source, scenario, cosim_version, created)``: ``hash`` is
  :meth:`cosim.scenario.Scenario.digest` of the scenario with its ``--set``
  overrides (sweep table included); ``scenario`` its canonical JSON;
  ``created`` is NULL (it held the wall-clock time of the first write, but a
  wall-clock value belongs only in a ``wall_*`` field; the column stays so
  that older stores are still read). Scenarios are listed in the order they
  were first stored.
* ``point(hash, point, overrides, model)``: one row per sweep point, the
  overrides and the :func:`~cosim.montecarlo.model.point_model` (JSON) that
  every replication of the point was counted against. Written once; a
  second run reuses the stored model so that records stay comparable.
* ``replication(hash, point, rep, seed, status, attempts, record, arrays,
  error, cosim_version, wall_seconds)``, primary key (hash, point, rep):
  ``status`` "ok" or "failed"; ``record`` JSON; ``arrays`` a zlib blob
  (:func:`cosim.montecarlo.codec.pack_arrays`).

Every batch is written in one transaction as it completes (WAL journal), so
a killed sweep keeps what it finished and loses nothing else; an "ok" row is
never overwritten, so nothing is counted twice, and a "failed" row is tried
again (and replaced if it succeeds) when the sweep is run again.
"""

from __future__ import annotations

import json
import os
import sqlite3
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from cosim.atomic import temp_name
from cosim.errors import StoreError
from cosim.files import file_kind
from cosim.jsonsafe import clean
from cosim.version import __version__

DEFAULT_STORE = "runs/validate.sqlite"
#: what a store is, for the error line that refuses a path that is none
STORE_IS = f"a store is the SQLite file that cosim validate --store writes, default {DEFAULT_STORE}"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS scenario (
    hash TEXT PRIMARY KEY, source TEXT, scenario TEXT NOT NULL,
    cosim_version TEXT, created REAL);
CREATE TABLE IF NOT EXISTS point (
    hash TEXT NOT NULL, point INTEGER NOT NULL, overrides TEXT NOT NULL, model TEXT NOT NULL,
    PRIMARY KEY (hash, point));
CREATE TABLE IF NOT EXISTS replication (
    hash TEXT NOT NULL, point INTEGER NOT NULL, rep INTEGER NOT NULL, seed INTEGER NOT NULL,
    status TEXT NOT NULL, attempts INTEGER NOT NULL, record TEXT, arrays BLOB, error TEXT,
    cosim_version TEXT, wall_seconds REAL,
    PRIMARY KEY (hash, point, rep));
"""


#: the columns of each table of a cosim store (a file whose tables differ is refused)
_COLUMNS = {
    "scenario": {"hash", "source", "scenario", "cosim_version", "created"},
    "point": {"hash", "point", "overrides", "model"},
    "replication": {"hash", "point", "rep", "seed", "status", "attempts", "record", "arrays",
                    "error", "cosim_version", "wall_seconds"},
}
_MAGIC = b"SQLite format 3\x00"


def check_store_file(path: str | Path) -> None:
    """Refuse (StoreError) an existing file that is not a cosim store, writing nothing to it.

    It must be a regular file (not a directory, FIFO or device), an SQLite database
    (its 16-byte header) whose tables are exactly
    ``scenario``, ``point`` and ``replication`` with their columns. It is read
    as immutable (no lock, no journal files), so the check writes nothing at all.
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
        if not stat.S_ISREG(mode):  # a FIFO would block the read below, /dev/zero say nothing
            raise StoreError(f"{path}: {file_kind(mode)}, not a cosim validation store "
                             f"({STORE_IS})")
        with open(p, "rb") as fh:
            head = fh.read(len(_MAGIC))
    except OSError as exc:
        raise StoreError(f"{path}: cannot read store ({exc.strerror or exc})") from None
    if head != _MAGIC:
        what = "an empty file" if not head else "not an SQLite database"
        raise StoreError(f"{path}: {what}, so not a cosim validation store")
    try:
        conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
        try:
            tables = {r[0]: {c[1] for c in conn.execute(f"PRAGMA table_info('{r[0]}')")}
                      for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table' "
                                            "AND name NOT LIKE 'sqlite_%'").fetchall()}
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{path}: cannot open store ({exc})") from None
    if tables != _COLUMNS:
        raise StoreError(f"{path}: not a cosim validation store (its tables "
                         f"{sorted(tables) or 'none'} are not scenario, point, replication "
                         "with cosim's columns)")


class Store:
    """An open validation store (one SQLite connection; use as a context manager).

    An existing file must be a cosim store (:func:`check_store_file`), checked
    before anything is written to it. A new store (``create``) is only made on
    the first write: until then reads see an empty store in memory; then the
    tables are written under a temporary name beside ``path`` (WAL mode set)
    and linked to ``path`` (:mod:`cosim.atomic`), so that a file under the
    final name is always a whole cosim store, and a failure before the first
    write leaves no file at all.
    """

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        self._pending = False
        if self.path.exists():
            check_store_file(self.path)
            self.conn = self._open(self.path)
        elif not create:
            raise StoreError(f"{path}: no such store")
        else:
            self.conn = sqlite3.connect(":memory:")
            self.conn.executescript(_SCHEMA)
            self._pending = True

    @staticmethod
    def _open(path: Path) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(str(path), timeout=30.0)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{path}: cannot open store ({exc})") from None
        return conn

    def _materialise(self) -> None:
        """Create the store file (first write): tables under a temporary name, then linked."""
        if not self._pending:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_name(self.path)
        try:
            conn = sqlite3.connect(str(tmp))
            try:
                conn.executescript(_SCHEMA)
                conn.execute("PRAGMA journal_mode=WAL")  # kept in the file's header
            finally:
                conn.close()
            try:
                os.link(tmp, self.path)  # never over a store another run just created
            except FileExistsError:
                check_store_file(self.path)
        finally:
            tmp.unlink(missing_ok=True)
        self.conn.close()
        self.conn = self._open(self.path)
        self._pending = False

    def close(self) -> None:
        """Close the connection."""
        self.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- scenarios and points -------------------------------------------------------------------
    def put_scenario(self, digest: str, source: str, scenario_json: str,
                     points: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[dict[str, Any]]:
        """Register a scenario and its points (overrides, model); returns the stored models.

        Points already stored keep their first model.
        """
        self._materialise()
        with self.conn:
            self.conn.execute(
                "INSERT OR IGNORE INTO scenario VALUES (?, ?, ?, ?, ?)",
                (digest, source, scenario_json, __version__, None))
            for i, (overrides, model) in enumerate(points):
                self.conn.execute(
                    "INSERT OR IGNORE INTO point VALUES (?, ?, ?, ?)",
                    (digest, i, json.dumps(overrides, sort_keys=True),
                     json.dumps(clean(model), allow_nan=False)))
        return [p["model"] for p in self.points(digest)]

    def scenarios(self) -> list[dict[str, Any]]:
        """Stored scenarios in the order they were first stored: hash, source, scenario
        (JSON text)."""
        rows = self.conn.execute("SELECT hash, source, scenario FROM scenario ORDER BY rowid")
        return [{"hash": h, "source": s, "scenario": j} for h, s, j in rows]

    def points(self, digest: str) -> list[dict[str, Any]]:
        """The points of a scenario: index, overrides, model."""
        rows = self.conn.execute(
            "SELECT point, overrides, model FROM point WHERE hash = ? ORDER BY point", (digest,))
        return [{"point": i, "overrides": json.loads(o), "model": json.loads(m)}
                for i, o, m in rows]

    # -- replications ---------------------------------------------------------------------------
    def statuses(self, digest: str) -> dict[tuple[int, int], str]:
        """(point, rep) -> "ok" / "failed" for every stored replication of a scenario, or
        "stale" for one written by another cosim version (run again: its results are not
        this version's, for instance after a change of the random streams)."""
        rows = self.conn.execute(
            "SELECT point, rep, status, cosim_version FROM replication WHERE hash = ?",
            (digest,))
        return {(p, r): (s if v == __version__ else "stale") for p, r, s, v in rows}

    def put_outcomes(self, digest: str, outcomes: Iterable[dict[str, Any]]) -> None:
        """Write finished replications (ok or finally failed) in one transaction.

        Each outcome: point, rep, seed, attempt, ok, record, arrays, error,
        wall_seconds. An existing "ok" row of this cosim version is left as it is.
        """
        rows = []
        for o in outcomes:
            rec = json.dumps(clean(o["record"]), allow_nan=False) if o.get("record") is not None \
                else None
            rows.append((digest, o["point"], o["rep"], int(o["seed"]),
                         "ok" if o["ok"] else "failed", int(o["attempt"]), rec,
                         o.get("arrays"), o.get("error"), __version__,
                         float(o.get("wall_seconds") or 0.0)))
        self._materialise()
        with self.conn:
            self.conn.executemany(
                "INSERT INTO replication VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(hash, point, rep) DO UPDATE SET seed = excluded.seed, "
                "status = excluded.status, attempts = replication.attempts + excluded.attempts, "
                "record = excluded.record, arrays = excluded.arrays, error = excluded.error, "
                "cosim_version = excluded.cosim_version, wall_seconds = excluded.wall_seconds "
                "WHERE replication.status != 'ok' "
                "OR replication.cosim_version IS NOT excluded.cosim_version", rows)

    def records(self, digest: str, point: int, reps: int | None = None,
                with_arrays: bool = True) -> list[tuple[dict[str, Any], bytes | None]]:
        """(record, arrays blob) of the ok replications of a point, by rep (only rep < reps)."""
        col = "arrays" if with_arrays else "NULL"
        q = (f"SELECT record, {col} FROM replication WHERE hash = ? AND point = ? "
             "AND status = 'ok'")
        args: list[Any] = [digest, point]
        if reps is not None:
            q += " AND rep < ?"
            args.append(int(reps))
        rows = self.conn.execute(q + " ORDER BY rep", args)
        return [(json.loads(r), a) for r, a in rows]

    def failures(self, digest: str, reps: int | None = None) -> list[dict[str, Any]]:
        """The failed replications of a scenario: point, rep, attempts, error."""
        q = "SELECT point, rep, attempts, error FROM replication WHERE hash = ? AND status='failed'"
        args: list[Any] = [digest]
        if reps is not None:
            q += " AND rep < ?"
            args.append(int(reps))
        return [{"point": p, "rep": r, "attempts": a, "error": e}
                for p, r, a, e in self.conn.execute(q + " ORDER BY point, rep", args)]

    def count(self, digest: str | None = None, status: str = "ok") -> int:
        """Number of replications with ``status`` (of one scenario, or all)."""
        if digest is None:
            q, args = "SELECT COUNT(*) FROM replication WHERE status = ?", (status,)
        else:
            q = "SELECT COUNT(*) FROM replication WHERE hash = ? AND status = ?"
            args = (digest, status)
        return int(self.conn.execute(q, args).fetchone()[0])
