"""The SQLite results file of a sweep: points as they finish, and what is missing."""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import SweepError
from ._description import Sweep
from ._points import PointResult

__all__ = ["SweepResults"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run INTEGER PRIMARY KEY, started REAL, executor TEXT, workers INTEGER,
    computed INTEGER, seconds REAL);
CREATE TABLE IF NOT EXISTS points (
    idx INTEGER PRIMARY KEY, params TEXT NOT NULL, status TEXT NOT NULL, message TEXT,
    figures TEXT NOT NULL, sae BLOB, sae_shape TEXT, run INTEGER NOT NULL, seconds REAL);
"""


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    return v


def _from_json(v: Any) -> Any:
    if v in ("inf", "-inf"):
        return float(v)
    if isinstance(v, dict):
        return {k: _from_json(x) for k, x in v.items()}
    return v


class SweepResults:
    """The SQLite results file of one sweep: points are written as they finish.

    The file is tied to the sweep's :meth:`Sweep.fingerprint`: reopening it with
    another sweep is refused, so a rerun can never mix two sweeps' numbers.

    Parameters
    ----------
    path : str or pathlib.Path
        The file (created with its directory when missing).
    sweep : Sweep
        The sweep whose results it holds.
    """

    def __init__(self, path: str | Path, sweep: Sweep):
        self.path = Path(path)
        self.sweep = sweep
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, timeout=30)
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise SweepError(f"{self.path}: not a sweep results file ({exc})") from None
        meta = dict(self._db.execute("SELECT key, value FROM meta"))
        fp = sweep.fingerprint()
        if "fingerprint" not in meta:
            with self._db:
                self._db.executemany(
                    "INSERT INTO meta VALUES (?, ?)",
                    [
                        ("fingerprint", fp),
                        ("names", json.dumps(sweep.names)),
                        ("points", str(len(sweep.points()))),
                        ("source", sweep.source),
                    ],
                )
        elif meta["fingerprint"] != fp:
            raise SweepError(
                f"{self.path} holds the results of another sweep (other scenario, points, "
                "plants, seeds, batches or record): use another --out directory"
            )

    def close(self) -> None:
        """Close the file."""
        self._db.close()

    def done(self) -> set[int]:
        """Indices of the points already recorded.

        Returns
        -------
        set of int
            The points a rerun skips.
        """
        return {r[0] for r in self._db.execute("SELECT idx FROM points")}

    def failed(self) -> int:
        """Number of points recorded as invalid or failed.

        Returns
        -------
        int
            Points whose status is not ``"ok"``.
        """
        return int(
            self._db.execute("SELECT COUNT(*) FROM points WHERE status != 'ok'").fetchone()[0]
        )

    def start_run(self, executor: str, workers: int) -> int:
        """Record the start of a run of the sweep.

        Parameters
        ----------
        executor : str
            What runs the points.
        workers : int
            How many at once.

        Returns
        -------
        int
            The run's number (1 for the first).
        """
        with self._db:
            cur = self._db.execute(
                "INSERT INTO runs (started, executor, workers, computed) VALUES (?, ?, ?, 0)",
                (time.time(), executor, workers),
            )
        return int(cur.lastrowid)

    def end_run(self, run: int, computed: int, seconds: float) -> None:
        """Record how many points a run computed and how long it took.

        Parameters
        ----------
        run : int
            From :meth:`start_run`.
        computed : int
            Points it wrote.
        seconds : float
            Its wall time.
        """
        with self._db:
            self._db.execute(
                "UPDATE runs SET computed = ?, seconds = ? WHERE run = ?", (computed, seconds, run)
            )

    def write(self, results: Sequence[PointResult], run: int) -> None:
        """Record points (one transaction; a point already there is kept).

        Parameters
        ----------
        results : sequence of PointResult
            The points.
        run : int
            The run that computed them.
        """
        rows = []
        for r in results:
            blob = shape = None
            if r.sae is not None:
                arr = np.ascontiguousarray(r.sae, dtype=np.float64)
                blob, shape = arr.tobytes(), json.dumps(arr.shape)
            rows.append(
                (
                    r.index,
                    json.dumps(r.params),
                    r.status,
                    r.message,
                    json.dumps(_json_value(r.figures)),
                    blob,
                    shape,
                    run,
                    r.seconds,
                )
            )
        with self._db:
            self._db.executemany(
                "INSERT OR IGNORE INTO points VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", rows
            )

    def points(self) -> list[PointResult]:
        """Every recorded point, by index.

        Returns
        -------
        list of PointResult
            As computed (``seconds`` as measured then).
        """
        out = []
        query = "SELECT idx, params, status, message, figures, sae, sae_shape, seconds FROM points"
        for idx, params, status, msg, figs, blob, shape, sec in self._db.execute(
            query + " ORDER BY idx"
        ):
            sae = None
            if blob is not None:
                sae = np.frombuffer(blob, dtype=np.float64).reshape(json.loads(shape))
            out.append(
                PointResult(
                    idx, json.loads(params), status, msg, _from_json(json.loads(figs)), sae, sec
                )
            )
        return out

    def runs(self) -> list[tuple[int, str, int, int]]:
        """``(run, executor, workers, computed)`` of every run so far.

        Returns
        -------
        list of tuple
            In order.
        """
        return list(self._db.execute("SELECT run, executor, workers, computed FROM runs"))

    def computed_by(self) -> dict[int, int]:
        """Point index to the run that computed it.

        Returns
        -------
        dict of int to int
            Every recorded point.
        """
        return dict(self._db.execute("SELECT idx, run FROM points"))
