"""Recorded batches (:class:`BatchData`) and their readers: CSV, ``.npz``, ``signals.npz``.

Every file goes through :mod:`cascade_ilc._files`: regular files only, a size limit,
and messages naming the file, the batch and the row, never what the file holds.
"""

from __future__ import annotations

import csv
import io
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import frozen
from .._files import _DTYPE_KINDS, MAX_DATA_BYTES, _read_bytes, _read_text
from ..exceptions import IdentificationError

__all__ = ["BatchData", "read_batches"]

#: What the messages call a file of recorded batches.
WHAT = "the file of recorded batches"
#: Largest TOML column map read (bytes).
MAX_COLUMN_MAP_BYTES = 2**20
#: Longest column name of a column map (characters).
MAX_COLUMN_NAME = 200


def _signal_names(signals: Any) -> tuple[str, ...]:
    names = tuple(signals) if isinstance(signals, Sequence) else ()
    S = len(names) - 1
    expected = (*(f"y{i}" for i in range(S)), "u")
    if S < 1 or names != expected:
        raise IdentificationError(
            f"signals must be y0, ..., y(S-1), u (outermost output first, the manipulated "
            f"input last), got {signals!r}"
        )
    return names


@dataclass(frozen=True, eq=False)
class BatchData:
    """Recorded batches of every stage's output and of ``u``.

    Parameters
    ----------
    signals : tuple of str
        ``("y0", ..., "y{S-1}", "u")``: the stage outputs, outermost first, then ``u``.
    records : tuple of numpy.ndarray
        One ``(S + 1, L_k)`` array per batch (rows as ``signals``, ``L_k >= 1``
        samples from ``t = 0``); lengths may differ.
    labels : tuple of str, optional
        A label per batch for messages (default ``"1"``, ``"2"``, ...).
    source : str, optional
        Where the data came from.

    Raises
    ------
    IdentificationError
        On a non-finite sample (naming the batch, the signal and the sample) or a
        batch of the wrong shape.
    """

    signals: tuple[str, ...]
    records: tuple[np.ndarray, ...]
    labels: tuple[str, ...] = ()
    source: str = ""

    def __post_init__(self) -> None:
        names = _signal_names(self.signals)
        raw = self.records if isinstance(self.records, Sequence) else None
        if not raw:
            raise IdentificationError("records must be a non-empty sequence of arrays")
        labels = tuple(str(x) for x in self.labels) or tuple(str(k + 1) for k in range(len(raw)))
        if len(labels) != len(raw):
            raise IdentificationError(
                f"labels must give one label per batch: {len(raw)} batches, {len(labels)} labels"
            )
        out = []
        for label, b in zip(labels, raw, strict=True):
            try:
                arr = np.array(b, dtype=float)
            except (TypeError, ValueError):  # numpy's message may quote the values
                raise IdentificationError(f"batch {label}: not an array of numbers") from None
            if arr.ndim != 2 or arr.shape[0] != len(names) or arr.shape[1] < 1:
                raise IdentificationError(
                    f"batch {label}: expected an array of shape ({len(names)}, samples), "
                    f"got {arr.shape}"
                )
            bad = np.argwhere(~np.isfinite(arr))
            if bad.size:
                r, t = bad[0]
                raise IdentificationError(
                    f"batch {label}, sample t = {t}: {names[r]} is {float(arr[r, t])!r}, expected "
                    "a finite number (a missing or failed measurement)"
                )
            out.append(frozen(arr))
        object.__setattr__(self, "signals", names)
        object.__setattr__(self, "records", tuple(out))
        object.__setattr__(self, "labels", labels)

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.signals) - 1

    @property
    def lengths(self) -> tuple[int, ...]:
        """Samples of each batch."""
        return tuple(b.shape[1] for b in self.records)

    @classmethod
    def from_arrays(cls, y: Sequence[Any], u: Any, *, source: str = "") -> BatchData:
        """Batches from batch x time arrays of every output and of ``u``.

        Parameters
        ----------
        y : sequence of array_like
            ``y0, ..., y{S-1}``, each ``(K, T + 1)`` (or a list of ``K`` 1-D batches).
        u : array_like
            ``(K, T + 1)`` (or a list of ``K`` 1-D batches).
        source : str, optional
            Where the data came from.

        Returns
        -------
        BatchData
            One batch per row.
        """
        rows = [list(s) for s in (*y, u)]
        K = len(rows[0])
        if any(len(r) != K for r in rows):
            raise IdentificationError(
                f"every signal needs the same number of batches, got {[len(r) for r in rows]}"
            )
        names = (*(f"y{i}" for i in range(len(y))), "u")
        batches = []
        for k in range(K):
            lens = [np.size(r[k]) for r in rows]
            if len(set(lens)) != 1:
                got = ", ".join(f"{n} {n_}" for n, n_ in zip(names, lens, strict=True))
                raise IdentificationError(
                    f"batch {k + 1}: the signals have unequal lengths ({got} samples)"
                )
            batches.append(np.array([np.ravel(r[k]) for r in rows], dtype=float))
        return cls(names, tuple(batches), source=source)


def _csv_float(text: str, where: str) -> float:
    """A cell's number; the message names the cell, never shows it (the file may be anything)."""
    try:
        return float(text)
    except ValueError:
        raise IdentificationError(
            f"{where}: an empty cell (a missing sample)"
            if not text.strip()
            else f"{where}: not a number"
        ) from None


def _columns(columns: Mapping[str, str] | None, header: list[str], path: Path) -> dict[str, str]:
    mapping = dict(columns or {})
    bad = [k for k in mapping if k not in ("batch", "t", "u") and not re.fullmatch(r"y\d+", k)]
    if bad:
        raise IdentificationError(
            f"columns maps unknown roles {bad}: expected batch, t, y0, y1, ..., u"
        )
    for role in ("batch", "t", "u"):
        mapping.setdefault(role, role)
    ys = sorted(
        {k for k in mapping if k.startswith("y")} | {h for h in header if re.fullmatch(r"y\d+", h)}
    )
    for y in ys:
        mapping.setdefault(y, y)
    missing = [f"{role} (column {col!r})" for role, col in mapping.items() if col not in header]
    if missing:
        raise IdentificationError(
            f"{path.name}: no column for {', '.join(missing)} in the header (row 1, "
            f"{len(header)} columns)"
        )
    S = len(ys)
    if S < 1 or ys != [f"y{i}" for i in range(S)]:
        raise IdentificationError(
            f"{path.name}: the outputs must be y0, ..., y(S-1) with none missing, got {ys}"
        )
    return mapping


def _long_batches(
    batch: np.ndarray, t: np.ndarray, values: np.ndarray, names: tuple[str, ...], rows: np.ndarray
) -> tuple[list[np.ndarray], list[str]]:
    """Split long-format samples into batches, checking t = 0, 1, 2, ... in each."""
    out, labels, seen = [], [], set()
    starts = np.flatnonzero(np.r_[True, batch[1:] != batch[:-1]])
    ends = np.r_[starts[1:], batch.size]
    for s, e in zip(starts, ends, strict=True):
        label = _label(batch[s])
        if label in seen:
            raise IdentificationError(
                f"batch {label}, row {rows[s]}: the batch appears again after other batches; "
                "the rows of a batch must be contiguous"
            )
        seen.add(label)
        tt = t[s:e]
        if tt[0] != 0:
            raise IdentificationError(
                f"batch {label}, row {rows[s]}: the batch starts at t = {_label(tt[0])}, "
                "expected 0 (every batch starts from rest at t = 0)"
            )
        step = np.diff(tt)
        bad = np.flatnonzero(step != 1)
        if bad.size:
            j = bad[0]
            what = (
                "t is not increasing"
                if step[j] <= 0
                else f"samples {_label(tt[j] + 1)}..{_label(tt[j + 1] - 1)} are missing"
            )
            raise IdentificationError(
                f"batch {label}, row {rows[s + j + 1]}: t goes from {_label(tt[j])} to "
                f"{_label(tt[j + 1])}: {what}"
            )
        nan = np.argwhere(~np.isfinite(values[:, s:e]))
        if nan.size:
            r, j = nan[0]
            raise IdentificationError(
                f"batch {label}, row {rows[s + j]}: {names[r]} is {float(values[r, s + j])!r}, "
                "expected a finite number"
            )
        out.append(values[:, s:e])
        labels.append(label)
    return out, labels


def _label(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _read_csv(path: Path, columns: Mapping[str, str] | None) -> BatchData:
    text = _read_text(path, WHAT, MAX_DATA_BYTES, IdentificationError)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in next(reader, [])]
        mapping = _columns(columns, header, path)
        names = _signal_names([k for k in sorted(mapping) if k.startswith("y")] + ["u"])
        idx = {role: header.index(col) for role, col in mapping.items()}
        data = []
        for r, line in enumerate(reader, start=2):
            if not line or not any(c.strip() for c in line):
                continue
            if len(line) < len(header):
                raise IdentificationError(
                    f"{path.name}, row {r}: {len(line)} cells, the header has {len(header)} "
                    "(a missing sample)"
                )
            data.append(
                [r]
                + [
                    _csv_float(line[idx[role]], f"{path.name}, row {r}, column {mapping[role]!r}")
                    for role in ("batch", "t", *names)
                ]
            )
    except csv.Error:  # e.g. a NUL byte or a cell past the csv module's field limit
        raise IdentificationError(
            f"{path.name}, row {reader.line_num}: not readable as CSV (a binary file, or a "
            "cell too long)"
        ) from None
    if not data:
        raise IdentificationError(f"{path.name}: no samples after the header")
    a = np.array(data)
    batches, labels = _long_batches(a[:, 1], a[:, 2], a[:, 3:].T, names, a[:, 0].astype(int))
    return BatchData(names, tuple(batches), tuple(labels), source=str(path))


def _npz_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file: real numbers, unpacked size within the limit."""
    data = _read_bytes(path, WHAT, MAX_DATA_BYTES, IdentificationError)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            size = sum(info.file_size for info in z.zip.infolist())
            if size > MAX_DATA_BYTES:
                raise IdentificationError(
                    f"{path}: the arrays of {WHAT} take {size} bytes unpacked, more than the "
                    f"{MAX_DATA_BYTES} allowed"
                )
            arrays = {k: np.asarray(z[k]) for k in z.keys()}
    except IdentificationError:
        raise
    except Exception:  # numpy's and zipfile's messages may quote the file
        raise IdentificationError(
            f"{path}: not an .npz file of arrays (numpy cannot read it without pickles)"
        ) from None
    for j, (k, v) in enumerate(arrays.items(), 1):
        if v.dtype.kind not in "iuf":
            kind = _DTYPE_KINDS.get(v.dtype.kind, "non-numbers")
            name = repr(k) if re.fullmatch(r"([\w-]{1,40}_)?(y\d{1,3}|u|batch|t)", k) else str(j)
            raise IdentificationError(
                f"{path.name}: array {name} holds {kind}; expected real numbers"
            )
    return arrays


def _read_npz(path: Path, solution: str | None) -> BatchData:
    arrays = _npz_arrays(path)
    keys = list(arrays)
    if "batch" in arrays and "t" in arrays:  # long layout, as the CSV
        return _read_long_npz(path, arrays)
    prefixes = sorted({k.rsplit("_", 1)[0] for k in keys if re.fullmatch(r".+_(y\d+|u)", k)})
    if "u" not in arrays and prefixes:  # signals.npz of `cascade-ilc run`
        if solution is None and len(prefixes) > 1:
            raise IdentificationError(
                f"{path.name} holds the signals of several solutions ({', '.join(prefixes)}): "
                "choose one (solution=)"
            )
        sol = solution or prefixes[0]
        if sol not in prefixes:
            raise IdentificationError(
                f"{path.name} has no solution {sol!r}; it has {', '.join(prefixes)}"
            )
        arrays = {k[len(sol) + 1 :]: v for k, v in arrays.items() if k.startswith(sol + "_")}
    ys = sorted((k for k in arrays if re.fullmatch(r"y\d+", k)), key=lambda k: int(k[1:]))
    if "u" not in arrays or not ys:
        raise IdentificationError(
            f"{path.name}: expected arrays y0, ..., u (batch x time), a long layout with "
            f"batch and t, or a cascade-ilc signals.npz; its {len(keys)} arrays are none of these"
        )
    sigs = [np.atleast_2d(arrays[n]) for n in (*ys, "u")]
    shapes = {s.shape for s in sigs}
    if len(shapes) != 1:
        got = ", ".join(f"{n} {s.shape}" for n, s in zip((*ys, "u"), sigs, strict=True))
        raise IdentificationError(f"{path.name}: the signals have unequal shapes ({got})")
    return BatchData.from_arrays(sigs[:-1], sigs[-1], source=str(path))


def _read_long_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> BatchData:
    """An ``.npz`` of 1-D ``batch, t, y0, ..., u``: the CSV's long layout."""
    ys = sorted(k for k in arrays if re.fullmatch(r"y\d+", k))
    names = _signal_names([*ys, "u"] if "u" in arrays else ys)
    sizes = {n: np.size(arrays[n]) for n in ("batch", "t", *names)}
    if len(set(sizes.values())) != 1:
        got = ", ".join(f"{n} {s}" for n, s in sizes.items())
        raise IdentificationError(
            f"{path.name}: the arrays of the long layout have unequal lengths ({got})"
        )
    values = np.array([np.ravel(arrays[n]) for n in names], dtype=float)
    batch, t = np.ravel(arrays["batch"]).astype(float), np.ravel(arrays["t"]).astype(float)
    batches, labels = _long_batches(batch, t, values, names, np.arange(batch.size))
    return BatchData(names, tuple(batches), tuple(labels), source=str(path))


def _column_map_file(path: Path) -> dict[str, str]:
    """The ``[columns]`` table of a TOML file (``--columns FILE.toml``), read as a hostile file.

    Roles and names are checked here; messages give the key's position, never its text.
    """
    what = "the column map"
    text = _read_text(path, what, MAX_COLUMN_MAP_BYTES, IdentificationError)
    try:
        table = tomllib.loads(text).get("columns")
    except tomllib.TOMLDecodeError as exc:  # its message gives the line and column only
        raise IdentificationError(f"{path}: {what} is not valid TOML: {exc}") from None
    except (RecursionError, ValueError):  # nesting, or an integer of too many digits
        raise IdentificationError(f"{path}: {what} is not valid TOML") from None
    if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
        raise IdentificationError(f"{path}: {what} needs a [columns] table of names")
    for j, role in enumerate(table, 1):
        if role not in ("batch", "t", "u") and not re.fullmatch(r"y\d{1,3}", role):
            raise IdentificationError(
                f"{path}: key {j} of the [columns] table is not a role: expected batch, t, "
                "y0, y1, ..., u"
            )
        if len(table[role]) > MAX_COLUMN_NAME:
            raise IdentificationError(
                f"{path}: [columns] {role} has {len(table[role])} characters, more than the "
                f"{MAX_COLUMN_NAME} allowed for a column name"
            )
    return table


def read_batches(
    path: str | Path, *, columns: Mapping[str, str] | None = None, solution: str | None = None
) -> BatchData:
    """Read recorded batches from a CSV or ``.npz`` file.

    Formats:

    * CSV, one row per sample, with a header; columns for the batch, ``t`` and each
      signal (``y0, ..., y{S-1}, u``), names mapped by ``columns``. The rows of a batch
      are contiguous with ``t = 0, 1, 2, ...``.
    * ``.npz`` with arrays ``y0, ..., u`` (batch x time, equal lengths), or 1-D arrays
      ``batch, t, y0, ..., u`` in the CSV's long layout (unequal lengths).
    * ``signals.npz`` written by ``cascade-ilc run`` (arrays ``<solution>_y0``, ...).

    Parameters
    ----------
    path : str or pathlib.Path
        The file (``.csv`` or ``.npz``).
    columns : mapping of str to str, optional
        Role (``batch``, ``t``, ``y0``, ..., ``u``) to CSV column name; roles not given
        use their own name.
    solution : str, optional
        In a ``signals.npz`` of several solutions, the one to read.

    Returns
    -------
    BatchData
        The batches.

    Raises
    ------
    IdentificationError
        On a missing sample or column, a non-number, NaN, non-monotone ``t``, or
        signals of unequal lengths, naming the batch and the row; on a file that is not
        a regular file (a FIFO, a device, a folder) or is larger than
        ``MAX_DATA_BYTES`` (64 MiB), before reading it. No message shows what the
        file holds.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return _read_csv(p, columns)
    if suffix == ".npz":
        return _read_npz(p, solution)
    raise IdentificationError(
        f"{p.name}: expected a .csv or .npz file, got {suffix or 'no suffix'}"
    )
