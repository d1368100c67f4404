"""Reading files a user names: regular files only, a size limit, no content in messages.

Shared by the readers of scenarios (:mod:`cascade_ilc.scenarios`) and of recorded
batches (:mod:`cascade_ilc.identification`). A file is opened without blocking and
checked on its descriptor before anything is read, so a FIFO, a device or a folder is
refused at once; a file larger than the limit is refused before it is read; and no
message quotes what the file holds (it may be anything, secrets included). Each helper
raises ``error`` (the caller's exception class, :class:`ScenarioError` by default).
"""

from __future__ import annotations

import io
import math
import os
import stat
from pathlib import Path

import numpy as np

from .exceptions import CascadeILCError, ScenarioError

#: Largest data file read (bytes): disturbance data of a scenario, recorded batches.
MAX_DATA_BYTES = 64 * 2**20

#: What a numpy dtype kind holds, for the message refusing it.
_DTYPE_KINDS = {
    "b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "objects",
    "V": "records", "M": "dates", "m": "time spans",
}  # fmt: skip


def _read_bytes(
    path: Path, what: str, limit: int, error: type[CascadeILCError] = ScenarioError
) -> bytes:
    """A regular file's bytes, at most ``limit`` of them; devices and pipes are refused.

    The file is opened without blocking (a FIFO with no writer) and checked on its
    descriptor before anything is read. Messages name the file and the problem.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({_reason(exc)})") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise error(f"{path}: {what} must be a regular file, not a device, a pipe or a folder")
    with os.fdopen(fd, "rb") as f:
        if info.st_size > limit:
            raise error(f"{path}: {what} has {info.st_size} bytes, more than the {limit} allowed")
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise error(f"{path}: cannot read {what} ({_reason(exc)})") from None
    if len(data) > limit:
        raise error(f"{path}: {what} has more than the {limit} bytes allowed")
    return data


def _reason(exc: OSError) -> str:
    """An OSError's reason, without the file name it repeats (ELOOP: a symlink loop)."""
    return exc.strerror or type(exc).__name__


def _text(data: bytes, path: Path, what: str, error: type[CascadeILCError] = ScenarioError) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: {what} must be UTF-8 text; byte {exc.start} is not") from None


def _read_text(
    path: Path, what: str, limit: int, error: type[CascadeILCError] = ScenarioError
) -> str:
    """A regular file's UTF-8 text (:func:`_read_bytes` then :func:`_text`)."""
    return _text(_read_bytes(path, what, limit, error), path, what, error)


def _data_file(path: Path, error: type[CascadeILCError] = ScenarioError) -> np.ndarray:
    """Finite numbers of a ``.npy``, ``.csv`` or whitespace-separated text file.

    A value that is not a finite number is reported by its row and column (the line of
    the file, counted from 1), never shown: the file may be anything.
    """
    data = _read_bytes(path, "the data file", MAX_DATA_BYTES, error)
    if path.suffix == ".npy":
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception:  # numpy's messages quote the file's header
            raise error(
                f"{path}: not a .npy file of numbers (numpy cannot read it without pickles)"
            ) from None
        if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "iuf":
            kind = _DTYPE_KINDS.get(getattr(arr, "dtype", np.dtype(object)).kind, "non-numbers")
            raise error(f"{path}: holds {kind}; expected real numbers (integer or float)")
        arr = np.array(arr, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise error(f"{path}: holds a NaN or an infinity; expected finite numbers")
        return arr
    text = _text(data, path, "a .csv or .txt data file", error)
    sep = "," if path.suffix == ".csv" else None
    rows: list[list[float]] = []
    for line_no, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        row = []
        for col, field in enumerate(line.split(sep), 1):
            try:
                x = float(field)
            except ValueError:
                x = math.nan
            if not math.isfinite(x):
                raise error(f"{path}: line {line_no}, column {col}: expected a finite number")
            row.append(x)
        if rows and len(row) != len(rows[0]):
            raise error(
                f"{path}: line {line_no} has {len(row)} columns, the first row {len(rows[0])}: "
                "expected rows of equal length (one per batch)"
            )
        rows.append(row)
    return np.atleast_1d(np.array(rows, dtype=float).squeeze())
