"""Learning that survives a restart: the controllers' memory in an SQLite file.

A :class:`LearningStore` keeps, for every controller attached to it under a name,

- the design it belongs to: a canonical description (:func:`describe_design`: form,
  design model, horizons, weights, reference) and its SHA-256 fingerprint;
- the batch counter and the learning state (:class:`~cascade_ilc.controllers.LearningState`):
  the last complete batch and, for the loop form, the outer ILC's reference ``y_r0``;
- the SAE (50) history, one row per batch, with a SHA-256 digest of each batch's
  signals (so two runs can be compared bitwise without keeping every signal) and the
  batch's error ``y_r - y_0`` downsampled to at most :data:`ERROR_BINS` values
  (:func:`error_bins`; read back with :meth:`LearningStore.errors`).

Every :meth:`LearningStore.save` is one SQLite transaction: a batch's history row, the
new memory and the counter change together or not at all. The journal is in WAL mode
with ``synchronous = FULL``, so a committed batch survives a killed process (and a power
cut); a process killed at any other moment leaves the store at the end of the last
committed batch. Attaching a controller to an entry made for another design is refused,
naming what differs.

Schema (``PRAGMA user_version = 3``, ``application_id`` 0x43494C43, "CILC")::

    meta(key TEXT PRIMARY KEY, value TEXT)           -- JSON, free for the caller
    controller(name TEXT PRIMARY KEY, form, fingerprint, design (JSON), stages, T, N,
               first,                                -- first batch the history records
               batches,                              -- complete batches: memory is batch `batches`
               y BLOB, u BLOB, yr0 BLOB, feedforward BLOB,   -- little-endian float64
               digest,                               -- SHA-256 of y and u
               stopped)                              -- JSON {"k", "reason"} or NULL
    history(name, k, sae REAL, digest,
            error BLOB,                              -- little-endian float32, see error_bins
            PRIMARY KEY (name, k)) WITHOUT ROWID
    events(id INTEGER PRIMARY KEY, name, k INTEGER, kind TEXT, detail TEXT)
                                                     -- JSON detail; see record_event

Schema version 2 added ``events``, version 3 ``history.error``; an older store gains them
when it is opened for writing (the table empty, the column NULL in the rows it held). Opened
read-only, an older store is read as it is (no events, no error profiles).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import reprlib
import sqlite3
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from ._arrays import frozen, integer
from .controllers import BaselineController, BatchController, BatchRecord, LearningState
from .design import CascadeDesign
from .exceptions import CallOrderError, CascadeILCError, StoreError
from .metrics import sae
from .models import fmt_number

__all__ = [
    "APPLICATION_ID",
    "ERROR_BINS",
    "EVENT_KINDS",
    "SCHEMA_VERSION",
    "ErrorProfiles",
    "Event",
    "LearningStore",
    "StoreHistory",
    "batch_digest",
    "describe_design",
    "design_differences",
    "error_bins",
    "fingerprint",
]

#: ``PRAGMA application_id`` of a store ("CILC").
APPLICATION_ID = 0x43494C43
#: ``PRAGMA user_version`` of the schema written by this version.
SCHEMA_VERSION = 3
#: Most values of a batch's error profile in ``history.error`` (:func:`error_bins`).
ERROR_BINS = 128

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE controller (
    name TEXT PRIMARY KEY,
    form TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    design TEXT NOT NULL,
    stages INTEGER NOT NULL,
    T INTEGER NOT NULL,
    N INTEGER NOT NULL,
    first INTEGER NOT NULL,
    batches INTEGER NOT NULL,
    y BLOB NOT NULL,
    u BLOB NOT NULL,
    yr0 BLOB,
    feedforward BLOB,
    digest TEXT NOT NULL,
    stopped TEXT
);
CREATE TABLE history (
    name TEXT NOT NULL,
    k INTEGER NOT NULL,
    sae REAL NOT NULL,
    digest TEXT NOT NULL,
    error BLOB,
    PRIMARY KEY (name, k)
) WITHOUT ROWID;
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    k INTEGER NOT NULL,
    kind TEXT NOT NULL,
    detail TEXT NOT NULL
);
"""

#: The kinds of :meth:`LearningStore.record_event`, and what each means.
EVENT_KINDS = {
    "aborted": "the batch was aborted (fault policy, lost connection, missed deadlines)",
    "faulted": "the batch ran with flagged samples (bad readings, late or missing inputs)",
    "warn": "a supervisor warning",
    "freeze": "the supervisor froze learning",
    "revert": "the supervisor reverted to the best memory",
    "stop": "the supervisor or the campaign stopped the entry",
    "timing": "per-cycle latency of live control (p50, p99, max, deadline misses)",
    "note": "anything else worth showing beside the batch",
}

#: Schema versions this version reads, and what of ``_SCHEMA`` each lacks of the next: a
#: table, or a ``table.column`` (its line in ``_SCHEMA`` follows the table's last column, so
#: that ``ALTER TABLE ... ADD COLUMN`` writes the statement ``_SCHEMA`` holds); an older
#: store gains them, in order, when opened for writing.
_UPGRADES = {1: ("events",), 2: ("history.error",)}

#: ``_SCHEMA``'s statements by table name: the one definition of what a store holds.
_STATEMENTS = {
    re.match(r"CREATE TABLE (\w+)", st.strip()).group(1): st.strip()
    for st in _SCHEMA.split(";")
    if st.strip()
}


def _added_since(version: int) -> set[str]:
    """The tables and ``table.column`` of ``_SCHEMA`` that a store of ``version`` lacks."""
    return {item for v, items in _UPGRADES.items() if v >= version for item in items}


def _column(item: str) -> str:
    """The definition of a ``table.column`` in ``_SCHEMA`` (e.g. ``"error BLOB"``)."""
    table, column = item.split(".")
    return re.search(rf"\n\s*({column} [^,\n]*),", _STATEMENTS[table]).group(1)


def _statement(table: str, version: int) -> str:
    """``table``'s CREATE TABLE statement in a store of ``version`` (later columns left out)."""
    statement = _STATEMENTS[table]
    for item in _added_since(version):
        if item.startswith(f"{table}."):
            statement = statement.replace(f"\n    {_column(item)},", "")
    return statement


def _upgrade(con: sqlite3.Connection, version: int) -> None:
    """Bring the schema of a store of ``version`` to :data:`SCHEMA_VERSION`."""
    for v in range(version, SCHEMA_VERSION):
        for item in _UPGRADES[v]:
            if "." in item:
                con.execute(f"ALTER TABLE {item.split('.')[0]} ADD COLUMN {_column(item)}")
            else:
                con.execute(_statement(item, v + 1))


def _tokens(sql: str | None) -> tuple[str, ...]:
    """A statement as its words and symbols (whitespace and case do not matter)."""
    return tuple(re.findall(r"\w+|[^\w\s]", (sql or "").lower()))


@functools.cache
def _expected(version: int) -> tuple[frozenset, dict[str, tuple]]:
    """The schema objects of a store of ``version``, and every table's columns.

    Built by running ``_SCHEMA`` (less the tables and columns added since ``version``)
    in memory, so that whatever the schema becomes, the check follows it. An upgraded
    store holds the same statements (an added column follows the table's last one).
    Objects are ``(type, name, table, tokens of the statement)``; columns
    ``(name, type, notnull)``.
    """
    missing = _added_since(version)
    con = sqlite3.connect(":memory:")
    try:
        for name in _STATEMENTS:
            if name not in missing:
                con.execute(_statement(name, version))
        rows = con.execute("SELECT type, name, tbl_name, sql FROM sqlite_master").fetchall()
        objects = frozenset((t, n, tb, _tokens(sql)) for t, n, tb, sql in rows)
        columns = {
            name: tuple(
                (c[1], c[2].upper(), bool(c[3]))
                for c in con.execute(f"PRAGMA table_info({name})").fetchall()
            )
            for name in _STATEMENTS
            if name not in missing
        }
    finally:
        con.close()
    return objects, columns


#: The Python type of a value in a column of each declared type (SQLite stores any).
_COLUMN_TYPES = {"TEXT": (str,), "INTEGER": (int,), "REAL": (float, int), "BLOB": (bytes,)}


def _reason(exc: sqlite3.Error) -> str:
    """SQLite's reason for an error, never the data it quotes (a text that is not UTF-8)."""
    text = str(exc)
    if "decode" in text.lower():
        return "a text value is not UTF-8 (the file is damaged)"
    hints = {
        "readonly": " (the file, or the folder that holds its -wal and -shm files, is "
        "read-only; LearningStore(path, readonly=True) reads it)",
        "full": " (the disk is full; nothing of the failed transaction was written)",
    }
    return text + next((h for key, h in hints.items() if key in text.replace("-", "")), "")


def _guarded(method: Callable) -> Callable:
    """Report any failure of SQLite or of a damaged value as a :class:`StoreError`."""

    @functools.wraps(method)
    def call(self: LearningStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as exc:
            raise StoreError(f"{self._path}: {_reason(exc)}") from None
        except StoreError as exc:  # a damaged value: name the store
            if str(exc).startswith("the store is damaged"):
                raise StoreError(f"{self._path}: {exc}") from None
            raise
        except (RecursionError, MemoryError):
            raise StoreError(f"{self._path}: a value is nested too deep or too large") from None
        except UnicodeDecodeError:  # in SQLite's own message about a damaged file
            raise StoreError(
                f"{self._path}: the file is damaged (text that is not UTF-8)"
            ) from None

    return call


def _json(text: Any, what: str, kind: type | None = None) -> Any:
    """A JSON value read from the store, or :class:`StoreError` (it never quotes the text)."""
    try:
        value = json.loads(text)
    except (TypeError, ValueError):
        raise StoreError(f"the store is damaged: {what} is not JSON") from None
    except RecursionError:
        raise StoreError(f"the store is damaged: {what} is JSON nested too deep") from None
    if kind is not None and not isinstance(value, kind):
        raise StoreError(f"the store is damaged: {what} is not a JSON {kind.__name__}")
    return value


def describe_design(controller: BatchController) -> dict[str, Any]:
    """The design a controller's learning belongs to, as plain JSON-ready values.

    Two controllers can share a learning memory exactly when these descriptions are
    equal: same form (class), number of stages (and, for Solution 2, which process
    stages the design reads and its learning filter), design model, horizons, weights,
    reference, constraints and fault policy (stage names and the true process are not
    part of it).

    Parameters
    ----------
    controller : BatchController
        Any step-by-step controller of :mod:`cascade_ilc.controllers`.

    Returns
    -------
    dict of str to Any
        ``form``, ``stages``, ``model`` (one ``{"A", "B"}`` per stage; the series model
        for Solution 1), ``N``, ``M``, ``alpha``, ``beta`` and ``observed`` (Solution 2
        only), ``gamma``, ``reference``, ``constraints`` and ``faults`` (their settings,
        or ``None``); numbers are floats, exact in JSON.
    """
    if not isinstance(controller, BatchController):
        raise StoreError(f"controller must be a BatchController, got {type(controller).__name__}")
    design = controller.design
    if isinstance(design, CascadeDesign):
        stages = design.model.stages
    else:
        stages = (design.model,)
    w = design.weights
    desc: dict[str, Any] = {
        "form": type(controller).__name__,
        "stages": controller.stages,
        "model": [{"A": st.A.tolist(), "B": st.B.tolist()} for st in stages],
        "N": w.N,
        "M": w.M,
        "alpha": w.alpha.tolist(),
        "gamma": w.gamma.tolist(),
        "reference": controller.reference.tolist(),
    }
    if not isinstance(controller, BaselineController):
        desc["beta"] = w.beta.tolist()
        desc["observed"] = list(controller.observed)
        desc["learning_filter"] = _plain(getattr(design, "learning_filter", None))
    desc["constraints"] = _plain(controller.constraints)
    desc["faults"] = _plain(controller.faults)
    return desc


def _plain(value: Any) -> Any:
    """JSON-ready form of a settings object: dataclasses by field, infinities as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bool | str) or value is None:
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else repr(float(value))
    return repr(value)


def fingerprint(description: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of a design description's canonical JSON.

    Parameters
    ----------
    description : mapping
        From :func:`describe_design`.

    Returns
    -------
    str
        64 hexadecimal digits; equal descriptions give equal fingerprints.
    """
    text = json.dumps(description, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _show(value: Any) -> str:
    if isinstance(value, float):
        return fmt_number(value)
    if isinstance(value, list) and all(isinstance(x, float) for x in value):
        return reprlib.repr([float(fmt_number(x)) for x in value]).replace("'", "")
    return reprlib.repr(value)


def design_differences(stored: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """What differs between two design descriptions, one phrase per difference.

    Parameters
    ----------
    stored : mapping
        The description kept in a store.
    current : mapping
        The description of the controller being attached.

    Returns
    -------
    list of str
        E.g. ``"N: 5 in the store, 6 here"``; empty when the designs are equal.
    """
    out = []
    for key in sorted(set(stored) | set(current)):
        a, b = stored.get(key), current.get(key)
        if a == b:
            continue
        if key == "reference" and isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                out.append(f"reference: T = {len(a) - 1} in the store, {len(b) - 1} here")
                continue
            diff = [t for t, (x, y) in enumerate(zip(a, b, strict=True)) if x != y]
            more = f" (and {len(diff) - 1} more samples)" if len(diff) > 1 else ""
            t = diff[0]
            out.append(f"reference(t={t}): {_show(a[t])} in the store, {_show(b[t])} here" + more)
        elif key == "model" and isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            for i, (sa, sb) in enumerate(zip(a, b, strict=True)):
                for poly in ("A", "B"):
                    if sa.get(poly) != sb.get(poly):
                        out.append(
                            f"model stage {i} {poly}: {_show(sa.get(poly))} in the store, "
                            f"{_show(sb.get(poly))} here"
                        )
        else:
            out.append(f"{key}: {_show(a)} in the store, {_show(b)} here")
    return out


def batch_digest(record: BatchRecord) -> str:
    """SHA-256 (hex) of a batch's signals, ``y`` then ``u`` as little-endian float64.

    Parameters
    ----------
    record : BatchRecord
        One batch.

    Returns
    -------
    str
        Equal exactly when every sample of ``y`` and ``u`` is bitwise equal.
    """
    h = hashlib.sha256(_blob(record.y))
    h.update(_blob(record.u))
    return h.hexdigest()


def _blob(arr: np.ndarray) -> bytes:
    return np.ascontiguousarray(arr, dtype="<f8").tobytes()


def error_bins(samples: int) -> np.ndarray:
    """The bins of t over which a batch's error profile averages its error.

    ``samples = T + 1`` samples make ``B = min(T + 1, ERROR_BINS)`` bins; bin ``j`` holds
    the samples ``t`` with ``edges[j] <= t < edges[j + 1]``, ``edges[j] = floor(j (T + 1)
    / B)``: consecutive, each of ``floor((T + 1) / B)`` or one more samples (T + 1 = 300:
    84 bins of 2 samples and 44 of 3, the first ``[0, 2)``, the last ``[297, 300)``).

    Parameters
    ----------
    samples : int
        ``T + 1``, at least 1.

    Returns
    -------
    numpy.ndarray
        The ``B + 1`` edges (int64), from 0 to ``T + 1``.
    """
    integer("samples", samples, StoreError, minimum=1)
    bins = min(int(samples), ERROR_BINS)
    edges = np.arange(bins + 1, dtype=np.int64) * int(samples) // bins
    edges.setflags(write=False)
    return edges


def _profile(error: np.ndarray) -> bytes:
    """The error profile stored in ``history.error``: bin means (:func:`error_bins`), float32."""
    edges = error_bins(error.size)
    means = np.add.reduceat(error, edges[:-1]) / np.diff(edges)
    with np.errstate(over="ignore"):  # a diverged batch: its profile holds inf
        return np.ascontiguousarray(means, dtype="<f4").tobytes()


def _array(blob: bytes | None, shape: tuple[int, ...], what: str) -> np.ndarray:
    if not isinstance(blob, bytes) or len(blob) != 8 * int(np.prod(shape)):
        raise StoreError(f"the store is damaged: {what} does not hold {shape} float64 values")
    return frozen(np.frombuffer(blob, dtype="<f8").reshape(shape))


@dataclass(frozen=True, eq=False)
class StoreHistory:
    """The per-batch record of one controller in a store (read-only arrays).

    Attributes
    ----------
    name : str
        The controller's entry.
    k : numpy.ndarray
        Batch numbers, increasing by one.
    sae : numpy.ndarray
        SAE (50) of each batch.
    digest : tuple of str
        :func:`batch_digest` of each batch.
    """

    name: str
    k: np.ndarray
    sae: np.ndarray
    digest: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.digest)


@dataclass(frozen=True, eq=False)
class ErrorProfiles:
    """The error profiles of one controller's batches in a store (read-only arrays).

    Attributes
    ----------
    name : str
        The controller's entry.
    k : numpy.ndarray
        Batch numbers, increasing (batches recorded before schema version 3 have no
        profile and are left out).
    profiles : numpy.ndarray
        ``(len(k), B)`` float32: row ``i`` is batch ``k[i]``'s error ``y_r - y_0``
        averaged over the bins of :attr:`edges`.
    edges : numpy.ndarray
        The ``B + 1`` bin edges in samples (:func:`error_bins` of ``T + 1``).
    """

    name: str
    k: np.ndarray
    profiles: np.ndarray
    edges: np.ndarray

    def __len__(self) -> int:
        return int(self.k.size)


@dataclass(frozen=True)
class Event:
    """Something that happened to an entry at a batch (:meth:`LearningStore.record_event`).

    Attributes
    ----------
    id : int
        Increasing with the order in which events were recorded (poll with ``after=``).
    name : str
        The entry.
    k : int
        The batch it concerns.
    kind : str
        One of :data:`EVENT_KINDS`.
    detail : dict of str to Any
        JSON values: a ``"reason"`` text and whatever the recorder adds.
    """

    id: int
    name: str
    k: int
    kind: str
    detail: dict[str, Any]


def _stopped(raw: Any, name: str) -> dict[str, Any]:
    note = _json(raw, f"{name!r} stopped", dict)
    if not isinstance(note.get("k"), int) or not isinstance(note.get("reason"), str):
        raise StoreError(f"the store is damaged: {name!r} stopped lacks its batch and reason")
    return note


def _store_path(path: Any) -> Path:
    if isinstance(path, bool) or not isinstance(path, str | PathLike):
        raise StoreError(f"path must be a file name, got {path!r}")
    p = Path(path)
    if not str(path).strip():
        raise StoreError("path must be a file name, got an empty string")
    if str(path) == ":memory:" or str(path).startswith("file:"):
        raise StoreError(
            f"path must be a file name, got {str(path)!r}: SQLite reads it as an in-memory "
            "database or a URI, and a learning store must outlive the process"
        )
    if p.is_dir():
        raise StoreError(f"path {p} is a directory, expected a store file")
    return p


class LearningStore:
    """An SQLite file holding the learning memory of named controllers.

    Use as a context manager (``with LearningStore(path) as store:``), attach each
    controller under a name with :meth:`attach` (which restores what the store holds),
    and call :meth:`save` after every batch.

    Parameters
    ----------
    path : str or os.PathLike
        The store file (``-wal`` and ``-shm`` files appear beside it while it is open).
    create : bool, optional
        Create the file when it does not exist (default); with ``False`` a missing
        file is an error.
    timeout : float, optional
        Seconds to wait for another process's lock before giving up.
    synchronous : {"FULL", "NORMAL"}, optional
        SQLite's ``synchronous`` setting. ``"FULL"`` (default): every committed batch
        survives a killed process and a power cut (one ``fsync`` per batch).
        ``"NORMAL"``: a committed batch survives a killed process; a power cut may lose
        the last batches (never half of one, and the file stays consistent).
    readonly : bool, optional
        Open for reading only (a dashboard, a report): nothing is created, upgraded or
        written, and no write lock is ever taken; writing calls raise :class:`StoreError`.

    Raises
    ------
    StoreError
        If the file cannot be opened, is not a cascade-ilc store, or was written by
        another version of the schema.
    """

    def __init__(
        self,
        path: str | PathLike,
        *,
        create: bool = True,
        timeout: float = 10.0,
        synchronous: str = "FULL",
        readonly: bool = False,
    ):
        self._path = _store_path(path)
        if not isinstance(readonly, bool):
            raise StoreError(f"readonly must be True or False, got {readonly!r}")
        self._readonly = readonly
        if synchronous not in ("FULL", "NORMAL"):
            raise StoreError(f"synchronous must be 'FULL' or 'NORMAL', got {synchronous!r}")
        self._synchronous = synchronous
        if not isinstance(create, bool):
            raise StoreError(f"create must be True or False, got {create!r}")
        if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not timeout >= 0:
            raise StoreError(f"timeout must be a number of seconds >= 0, got {timeout!r}")
        if (readonly or not create) and not self._path.exists():
            raise StoreError(f"no store at {self._path}")
        self._depth = 0
        self._con: sqlite3.Connection | None = None
        try:
            if readonly:
                uri = f"{self._path.resolve().as_uri()}?mode=ro"
                self._con = sqlite3.connect(
                    uri, timeout=float(timeout), isolation_level=None, uri=True
                )
            else:
                self._con = sqlite3.connect(
                    self._path, timeout=float(timeout), isolation_level=None
                )
            self._open()
        except sqlite3.Error as exc:
            self.close()
            folder = self._path.resolve().parent
            hint = (
                f" (the folder {folder} is read-only: SQLite creates the store's -wal and -shm "
                "files beside it)"
                if "unable to open" in str(exc) and not os.access(folder, os.W_OK)
                else ""
            )
            raise StoreError(f"{self._path}: cannot use as a store: {_reason(exc)}{hint}") from None
        except (RecursionError, MemoryError, UnicodeDecodeError):  # SQLite's message too
            self.close()
            raise StoreError(f"{self._path}: cannot use as a store: it is damaged") from None
        except StoreError:
            self.close()
            raise

    def _open(self) -> None:
        con = self._db
        app = con.execute("PRAGMA application_id").fetchone()[0]
        tables = con.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        if app == 0 and tables == 0 and not self._readonly:
            mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise StoreError(f"{self._path}: the file system does not allow WAL mode")
            with self.transaction():  # another process may have created it meanwhile
                if con.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            con.execute(statement)
                    con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            app = con.execute("PRAGMA application_id").fetchone()[0]
        if app != APPLICATION_ID:
            raise StoreError(
                f"{self._path} is an SQLite file but not a cascade-ilc learning store "
                f"(application_id {app:#x}, expected {APPLICATION_ID:#x})"
            )
        version = con.execute("PRAGMA user_version").fetchone()[0]
        self._attached: dict[str, tuple[BatchController, str]] = {}
        if self._readonly:
            if version not in (SCHEMA_VERSION, *_UPGRADES):
                raise StoreError(
                    f"{self._path} has schema version {version}; this version of cascade-ilc "
                    f"reads version {SCHEMA_VERSION}"
                )
            self._version = version
            self._check_schema(version)
            return
        if version in _UPGRADES:
            self._check_schema(version)
            with self.transaction():
                _upgrade(con, version)
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            version = SCHEMA_VERSION
        if version != SCHEMA_VERSION:
            raise StoreError(
                f"{self._path} has schema version {version}; this version of cascade-ilc "
                f"reads version {SCHEMA_VERSION}"
            )
        self._version = version
        self._check_schema(version)
        mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise StoreError(f"{self._path}: the file system does not allow WAL mode")
        con.execute(f"PRAGMA synchronous = {self._synchronous}")

    def _check_schema(self, version: int) -> None:
        """Refuse a store whose tables, indexes, triggers or views are not the library's.

        A trigger or a view the library did not create could change what is written
        or read (e.g. rewrite every SAE), so any object beyond ``_SCHEMA`` is refused.
        """
        rows = self._db.execute("SELECT type, name, tbl_name, sql FROM sqlite_master").fetchall()
        found = {(t, n, tb, _tokens(sql)) for t, n, tb, sql in rows}
        expected = _expected(version)[0]
        extra = sorted(found - expected)
        missing = sorted(expected - found)
        if extra or missing:
            what = (
                f"{extra[0][0]} {extra[0][1]!r} that cascade-ilc did not create (or changed)"
                if extra
                else f"no {missing[0][0]} {missing[0][1]!r}"
            )
            raise StoreError(
                f"{self._path}: not the schema of a learning store (version {version}): it "
                f"holds {what}; the store is damaged or was edited"
            )

    def _typed(self, table: str, row: Any, what: str) -> Any:
        """Refuse a row whose values are not of their columns' declared types."""
        columns = _expected(self._version)[1][table]
        for (name, kind, notnull), value in zip(columns, row, strict=False):
            if value is None and not notnull:
                continue
            if type(value) not in _COLUMN_TYPES[kind]:
                raise StoreError(
                    f"the store is damaged: {what} column {name} holds "
                    f"{'nothing' if value is None else type(value).__name__}, expected {kind}"
                )
        return row

    # -- plumbing ---------------------------------------------------------------------
    @property
    def path(self) -> Path:
        """The store file."""
        return self._path

    @property
    def _db(self) -> sqlite3.Connection:
        if self._con is None:
            raise StoreError(f"the store {self._path} is closed")
        return self._con

    def close(self) -> None:
        """Close the file (a transaction in progress is rolled back)."""
        if self._con is not None:
            self._con.close()
            self._con = None

    def __enter__(self) -> LearningStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Group the calls inside the ``with`` block into one transaction.

        Calls that open their own transaction (:meth:`attach`, :meth:`save`,
        :meth:`set_meta`) join this one; on an exception nothing of it is written.

        Yields
        ------
        None
            Inside the transaction.
        """
        con = self._db
        if self._readonly:
            raise StoreError(f"{self._path} was opened read-only")
        if self._depth == 0:
            try:
                con.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                raise StoreError(f"{self._path}: cannot write: {_reason(exc)}") from None
        self._depth += 1
        try:
            yield
        except BaseException as exc:
            self._depth -= 1
            if self._depth == 0:
                self._rollback()
            if isinstance(exc, sqlite3.Error):
                raise StoreError(f"{self._path}: cannot write: {_reason(exc)}") from None
            raise
        self._depth -= 1
        if self._depth == 0:
            try:
                con.execute("COMMIT")
            except sqlite3.Error as exc:
                self._rollback()
                raise StoreError(f"{self._path}: cannot commit: {_reason(exc)}") from None

    def _rollback(self) -> None:
        """Undo the open transaction; SQLite may already have (a full disk): not an error."""
        try:
            self._db.execute("ROLLBACK")
        except sqlite3.Error:
            pass

    @property
    def data_version(self) -> int:
        """A number that changes when another connection commits (``PRAGMA data_version``).

        A reader polls it to know, at the cost of one pragma, whether to read again.
        """
        return int(self._db.execute("PRAGMA data_version").fetchone()[0])

    # -- metadata ---------------------------------------------------------------------
    @_guarded
    def meta(self, key: str, default: Any = None) -> Any:
        """A value stored with :meth:`set_meta`.

        Parameters
        ----------
        key : str
            Its name.
        default : object, optional
            Returned when the key is absent.

        Returns
        -------
        object
            The JSON value.
        """
        row = self._db.execute("SELECT * FROM meta WHERE key = ?", (str(key),)).fetchone()
        if row is None:
            return default
        self._typed("meta", row, f"meta {str(key)!r}")
        return _json(row[1], f"meta {str(key)!r}")

    @_guarded
    def set_meta(self, values: Mapping[str, Any]) -> None:
        """Store JSON-serializable values by name (one transaction).

        Parameters
        ----------
        values : mapping of str to object
            Names and values (lists, dicts, strings, finite numbers).
        """
        if not isinstance(values, Mapping) or not all(isinstance(k, str) for k in values):
            raise StoreError(f"set_meta: values must be a mapping with str keys, got {values!r}")
        try:
            rows = [(k, json.dumps(v, allow_nan=False)) for k, v in values.items()]
        except (TypeError, ValueError) as exc:
            raise StoreError(f"set_meta: values must be JSON (finite numbers): {exc}") from None
        with self.transaction():
            self._db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", rows)

    # -- controllers ------------------------------------------------------------------
    @property
    @_guarded
    def names(self) -> tuple[str, ...]:
        """Names of the controllers the store holds, in creation order."""
        rows = self._db.execute("SELECT name FROM controller ORDER BY rowid").fetchall()
        if not all(isinstance(r[0], str) for r in rows):
            raise StoreError("the store is damaged: a controller name is not text")
        return tuple(r[0] for r in rows)

    def _row(self, name: str) -> sqlite3.Row | None:
        self._db.row_factory = sqlite3.Row
        try:
            row = self._db.execute("SELECT * FROM controller WHERE name = ?", (name,)).fetchone()
            return None if row is None else self._typed("controller", row, f"{name!r}")
        finally:
            self._db.row_factory = None

    def _need(self, name: Any) -> sqlite3.Row:
        if not isinstance(name, str) or not name:
            raise StoreError(f"name must be a non-empty string, got {name!r}")
        row = self._row(name)
        if row is None:
            raise StoreError(
                f"{self._path} holds no controller named {name!r} (it holds "
                f"{', '.join(map(repr, self.names)) or 'none'})"
            )
        return row

    @_guarded
    def attach(self, name: str, controller: BatchController) -> int:
        """Bind a controller to the entry ``name``, restoring what the store holds.

        A new entry records the controller's design and its current learning state (a
        fresh controller: batch 0). An existing entry must belong to the same design
        (:func:`describe_design`); the controller then continues from its last complete
        batch.

        Parameters
        ----------
        name : str
            The entry (e.g. a solution key).
        controller : BatchController
            Between batches.

        Returns
        -------
        int
            Number of complete batches the entry holds (the controller's next batch is
            this plus one).

        Raises
        ------
        StoreError
            If the entry was made for another design (the message names every
            difference) or the store is damaged.
        """
        if not isinstance(name, str) or not name:
            raise StoreError(f"name must be a non-empty string, got {name!r}")
        desc = describe_design(controller)
        fp = fingerprint(desc)
        try:
            state = controller.state()
        except CallOrderError as exc:
            raise StoreError(f"attach {name!r}: {exc}") from None
        row = self._row(name)
        if row is None:
            with self.transaction():
                row = self._row(name)  # another process may have made it meanwhile
                if row is None:
                    self._db.execute(
                        "INSERT INTO controller (name, form, fingerprint, design, stages, T, N, "
                        "first, batches, y, u, yr0, feedforward, digest) "
                        "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                        (
                            name,
                            desc["form"],
                            fp,
                            json.dumps(desc, sort_keys=True, allow_nan=False),
                            controller.stages,
                            controller.T,
                            controller.design.N,
                            state.k,
                            state.k - 1,
                            *self._state_blobs(state),
                            batch_digest(state.memory),
                        ),
                    )
                    self._attached[name] = (controller, fp)
                    return state.k - 1
        if row["fingerprint"] != fp:  # an existing entry: nothing is written
            diffs = design_differences(_json(row["design"], f"{name!r} design", dict), desc)
            raise StoreError(
                f"{self._path}: {name!r} was made for another design: "
                + ("; ".join(diffs) or "the fingerprints differ")
            )
        stored = self._load(row)
        controller.restore(stored)
        self._attached[name] = (controller, fp)
        return stored.k - 1

    @staticmethod
    def _state_blobs(state: LearningState) -> tuple[bytes | None, ...]:
        def opt(x: np.ndarray | None) -> bytes | None:
            return None if x is None else _blob(x)

        return (
            _blob(state.memory.y),
            _blob(state.memory.u),
            opt(state.outer_ilc_reference),
            opt(state.feedforward),
        )

    def _load(self, row: sqlite3.Row) -> LearningState:
        S, T, N, name = row["stages"], row["T"], row["N"], row["name"]
        y = _array(row["y"], (S, T + 1), f"{name!r} memory y")
        u = _array(row["u"], (T + 1,), f"{name!r} memory u")
        extra = {}
        if row["yr0"] is not None:
            extra["outer_ilc_reference"] = _array(row["yr0"], (T + 1, N), f"{name!r} y_r0")
        if row["feedforward"] is not None:
            extra["feedforward"] = _array(row["feedforward"], (T + 1,), f"{name!r} feedforward")
        try:
            state = LearningState(row["batches"] + 1, BatchRecord(y, u), **extra)
        except CascadeILCError as exc:
            raise StoreError(f"the store is damaged: {name!r} memory: {exc}") from None
        if batch_digest(state.memory) != row["digest"]:
            raise StoreError(f"the store is damaged: {name!r} memory does not match its digest")
        return state

    @_guarded
    def state(self, name: str) -> LearningState:
        """The learning state an entry holds (to restore a controller by hand).

        Parameters
        ----------
        name : str
            The entry.

        Returns
        -------
        LearningState
            Its next batch, last complete batch and extra memory.
        """
        return self._load(self._need(name))

    @_guarded
    def batches(self, name: str) -> int:
        """Number of complete batches an entry holds.

        Parameters
        ----------
        name : str
            The entry.

        Returns
        -------
        int
            The batch counter (0 before the first batch).
        """
        return int(self._need(name)["batches"])

    @_guarded
    def design(self, name: str) -> dict[str, Any]:
        """The design description an entry was made for.

        Parameters
        ----------
        name : str
            The entry.

        Returns
        -------
        dict of str to Any
            As :func:`describe_design` returned it.
        """
        return _json(self._need(name)["design"], f"{name!r} design", dict)

    @_guarded
    def stopped(self, name: str) -> dict[str, Any] | None:
        """Why an entry was stopped, if it was (see :meth:`save`).

        Parameters
        ----------
        name : str
            The entry.

        Returns
        -------
        dict or None
            ``{"k": batch, "reason": text}``, or ``None`` while it runs.
        """
        raw = self._need(name)["stopped"]
        return None if raw is None else _stopped(raw, name)

    @_guarded
    def history(self, name: str, *, after: int = 0) -> StoreHistory:
        """The SAE (50) and digest of every batch an entry recorded.

        Parameters
        ----------
        name : str
            The entry.
        after : int, optional
            Only batches above this one (to poll for new ones).

        Returns
        -------
        StoreHistory
            One row per batch, in order.
        """
        self._need(name)
        rows = self._db.execute(
            "SELECT name, k, sae, digest FROM history WHERE name = ? AND k > ? ORDER BY k",
            (name, int(after)),
        ).fetchall()
        rows = [self._typed("history", r, f"{name!r} history")[1:] for r in rows]
        k = np.array([r[0] for r in rows], dtype=np.int64)
        k.setflags(write=False)
        return StoreHistory(
            name=name,
            k=k,
            sae=frozen([r[1] for r in rows]),
            digest=tuple(r[2] for r in rows),
        )

    @_guarded
    def errors(self, name: str, *, after: int = 0, limit: int | None = None) -> ErrorProfiles:
        """The error profile of every batch an entry recorded one (``history.error``).

        Parameters
        ----------
        name : str
            The entry.
        after : int, optional
            Only batches above this one (to poll for new ones).
        limit : int, optional
            At most this many batches, the first ones above ``after`` (to read a long
            history in pages).

        Returns
        -------
        ErrorProfiles
            One row per batch that has a profile, in order; none for a store of schema
            version 2 or older opened read-only.
        """
        row = self._need(name)
        if limit is not None:
            integer("errors: limit", limit, StoreError, minimum=1, what="or None")
        edges = error_bins(row["T"] + 1)
        bins = edges.size - 1
        columns = self._db.execute("PRAGMA table_info(history)").fetchall()
        rows = []
        if any(c[1] == "error" for c in columns):  # not in a version-2 store read as it is
            rows = self._db.execute(
                "SELECT k, error FROM history WHERE name = ? AND k > ? AND error IS NOT NULL "
                "ORDER BY k LIMIT ?",
                (name, int(after), -1 if limit is None else int(limit)),
            ).fetchall()
        for k, blob in rows:
            if type(k) is not int or not isinstance(blob, bytes) or len(blob) != 4 * bins:
                raise StoreError(
                    f"the store is damaged: {name!r} history error of batch {k!r} does not "
                    f"hold {bins} float32 values"
                )
        k = np.array([r[0] for r in rows], dtype=np.int64)
        k.setflags(write=False)
        data = np.frombuffer(b"".join(r[1] for r in rows), dtype="<f4")  # read-only
        return ErrorProfiles(name=name, k=k, profiles=data.reshape(k.size, bins), edges=edges)

    @_guarded
    def last_sae(self, name: str) -> float:
        """SAE (50) of the last batch an entry recorded.

        Parameters
        ----------
        name : str
            The entry.

        Returns
        -------
        float
            NaN when it has recorded none.
        """
        self._need(name)
        row = self._db.execute(
            "SELECT * FROM history WHERE name = ? ORDER BY k DESC LIMIT 1", (name,)
        ).fetchone()
        return float("nan") if row is None else float(self._typed("history", row, name)[2])

    @_guarded
    def record_event(self, name: str, k: int, kind: str, detail: Mapping[str, Any]) -> int:
        """Record what happened to an entry at batch ``k`` (joins an open transaction).

        Aborted or faulted batches, supervisor actions and live-control timing are kept
        here, beside the history; :meth:`check` does not depend on them.

        Parameters
        ----------
        name : str
            An entry of the store.
        k : int
            The batch concerned (>= 0).
        kind : str
            One of :data:`EVENT_KINDS`.
        detail : mapping of str to Any
            JSON values (finite numbers), e.g. ``{"reason": "..."}``.

        Returns
        -------
        int
            The event's id.
        """
        self._need(name)
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 0:
            raise StoreError(f"record_event: k must be a batch number >= 0, got {k!r}")
        if kind not in EVENT_KINDS:
            raise StoreError(
                f"record_event: kind must be one of {', '.join(EVENT_KINDS)}, got {kind!r}"
            )
        if not isinstance(detail, Mapping) or not all(isinstance(x, str) for x in detail):
            raise StoreError("record_event: detail must be a mapping with str keys")
        try:
            text = json.dumps(dict(detail), allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"record_event: detail must be JSON (finite numbers): {exc}") from None
        with self.transaction():
            cur = self._db.execute(
                "INSERT INTO events (name, k, kind, detail) VALUES (?, ?, ?, ?)",
                (name, int(k), kind, text),
            )
        return int(cur.lastrowid)

    @_guarded
    def events(
        self, name: str | None = None, *, kinds: Iterable[str] | None = None, after: int = 0
    ) -> tuple[Event, ...]:
        """The events recorded, oldest first.

        Parameters
        ----------
        name : str, optional
            Only this entry's (all entries' when omitted).
        kinds : iterable of str, optional
            Only these kinds.
        after : int, optional
            Only events with an id above this (to poll for new ones).

        Returns
        -------
        tuple of Event
            In the order they were recorded.
        """
        has = self._db.execute(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'events'"
        ).fetchone()[0]
        if not has:  # a version-1 store opened read-only
            return ()
        sql, args = "SELECT id, name, k, kind, detail FROM events WHERE id > ?", [int(after)]
        if name is not None:
            self._need(name)
            sql += " AND name = ?"
            args.append(name)
        if kinds is not None:
            wanted = list(kinds)
            sql += f" AND kind IN ({', '.join('?' * len(wanted))})"
            args.extend(wanted)
        rows = self._db.execute(sql + " ORDER BY id", args).fetchall()
        rows = [self._typed("events", r, f"event {r[0]}") for r in rows]
        return tuple(Event(*r[:4], _json(r[4], f"event {r[0]} detail", dict)) for r in rows)

    @_guarded
    def save(
        self,
        names: Iterable[str] | None = None,
        *,
        stopped: Mapping[str, str] | None = None,
    ) -> None:
        """Record the batch each attached controller has just completed: one transaction.

        Every controller named must have completed exactly one batch since the store
        last recorded it. Its history gains that batch's SAE (50) and digest; its
        memory and counter move on.

        Parameters
        ----------
        names : iterable of str, optional
            Entries to save (attached controllers); all attached ones when omitted.
        stopped : mapping of str to str, optional
            Entries to mark as stopped, with the reason (e.g. a run that diverged in
            the middle of a batch); their memory stays at their last complete batch.
        """
        stopped = dict(stopped or {})
        names = list(self._attached if names is None else names)
        for name in [*names, *stopped]:
            if name not in self._attached:
                raise StoreError(f"save: {name!r} is not attached to this store")
        with self.transaction():
            for name in names:
                self._save_one(name)
            for name, reason in stopped.items():
                k = self._attached[name][0].k
                note = json.dumps({"k": int(k), "reason": str(reason)})
                self._db.execute("UPDATE controller SET stopped = ? WHERE name = ?", (note, name))

    def _save_one(self, name: str) -> None:
        controller, fp = self._attached[name]
        try:
            state = controller.state()
        except CallOrderError as exc:
            raise StoreError(f"save {name!r}: {exc}") from None
        row = self._need(name)
        if row["fingerprint"] != fp:  # pragma: no cover - a design cannot change
            raise StoreError(f"save {name!r}: the entry belongs to another design")
        done = state.k - 1
        if done != row["batches"] + 1:
            raise StoreError(
                f"save {name!r}: the controller has completed batch {done}, the store holds "
                f"batches up to {row['batches']}: save after every batch (or another process "
                "is writing this store)"
            )
        digest = batch_digest(state.memory)
        error = controller.reference - state.memory.y0
        self._db.execute(
            "INSERT INTO history (name, k, sae, digest, error) VALUES (?, ?, ?, ?, ?)",
            (name, done, float(sae(error)), digest, _profile(error)),  # (50)
        )
        y, u, yr0, ff = self._state_blobs(state)
        self._db.execute(
            "UPDATE controller SET batches = ?, y = ?, u = ?, yr0 = ?, feedforward = ?, "
            "digest = ? WHERE name = ?",
            (done, y, u, yr0, ff, digest, name),
        )

    @_guarded
    def check(self) -> None:
        """Verify the file and every entry: nothing lost or half-written.

        Runs SQLite's integrity check and, for every entry, checks that its history is
        a run of consecutive batches ending at its counter and that the memory it holds
        is that last batch (by digest).

        Raises
        ------
        StoreError
            Naming the first problem found.
        """
        result = self._db.execute("PRAGMA integrity_check").fetchone()[0]
        if result != "ok":
            raise StoreError(f"{self._path}: integrity check failed: {result}")
        self._check_schema(self._version)
        for name in self.names:
            row = self._need(name)
            self._load(row)
            lo, hi, count = self._db.execute(
                "SELECT min(k), max(k), count(*) FROM history WHERE name = ?", (name,)
            ).fetchone()
            first, done = row["first"], row["batches"]
            if count == 0 and done < first:
                continue
            if count == 0 or (lo, hi, count) != (first, done, done - first + 1):
                raise StoreError(
                    f"{self._path}: {name!r} history holds {count} batches "
                    f"({lo}..{hi}), expected batches {first}..{done}"
                )
            last = self._db.execute(
                "SELECT digest FROM history WHERE name = ? AND k = ?", (name, hi)
            ).fetchone()[0]
            if last != row["digest"]:
                raise StoreError(f"{self._path}: {name!r} memory is not its last batch {hi}")
            self.history(name)  # every row of the types of its columns
            self.errors(name)  # every profile of its length
            note = self.stopped(name)
            if note is not None and note["k"] != done + 1:  # save(stopped=) records k = done + 1
                raise StoreError(
                    f"{self._path}: {name!r} is marked stopped in batch {note['k']} but holds "
                    f"batches up to {done}"
                )
        self.events()
