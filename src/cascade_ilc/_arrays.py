"""Array helpers shared by the modules: numeric conversion and read-only copies."""

from __future__ import annotations

import functools
import os
import reprlib
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "MAX_VALUES",
    "check_size",
    "finite_matrix",
    "finite_number",
    "frozen",
    "integer",
    "one_blas_thread",
    "read_only",
    "real_number",
    "single_blas_thread",
    "to_float_array",
]

#: Most values one array of the library may hold (2**31 floats, 16 GiB): a larger
#: horizon, number of stages, batches or samples is refused before numpy is asked.
MAX_VALUES = 2**31


def check_size(what: str, dims: Sequence[tuple[str, int]], error: type[Exception]) -> None:
    """Refuse sizes whose product exceeds :data:`MAX_VALUES`, naming them.

    Parameters
    ----------
    what : str
        The array, for the message.
    dims : sequence of (str, int)
        Named sizes (already checked to be integers >= 0).
    error : type of Exception
        Raised when too large.
    """
    total = 1
    for _, n in dims:
        total *= int(n)
    if total > MAX_VALUES:
        sizes = " x ".join(f"{k} = {v}" for k, v in dims)
        raise error(
            f"{sizes} needs {what} of {total} values, more than the {MAX_VALUES} this "
            "library holds in one array: reduce them"
        )


def finite_number(name: str, value: Any, error: type[Exception]) -> float:
    """A finite real number (not a bool, string or array), or ``error`` naming ``name``.

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : object
        An int, float or numpy scalar.
    error : type of Exception
        Raised on failure.

    Returns
    -------
    float
        ``float(value)``.
    """
    if type(value) is float and value - value == 0.0:  # fast path: a finite float
        return value
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise error(f"{name} must be a finite number, got {reprlib.repr(value)}")
    if isinstance(value, complex | np.complexfloating):
        raise error(f"{name} must be a real number, got {value!r}")
    x = _as_float(name, value, error)
    if not np.isfinite(x):
        raise error(f"{name} must be a finite number, got {value!r}")
    return x


def integer(
    name: str,
    value: Any,
    error: type[Exception],
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    what: str = "",
) -> int:
    """An integer (an int or numpy integer, not a bool) in range, or ``error`` naming ``name``.

    The integer twin of :func:`finite_number`. The message reads ``"<name> must be an
    integer >= <minimum> <what>, got <value>"`` (``in <minimum>..<maximum>`` when both
    bounds are given, ``<= <maximum>`` for an upper bound alone).

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : object
        The value to check.
    error : type of Exception
        Raised on failure.
    minimum, maximum : int, optional
        Inclusive bounds.
    what : str, optional
        What the integer is, added to the message (``"(prediction horizon)"``).

    Returns
    -------
    int
        ``int(value)``.
    """
    if (
        isinstance(value, bool | np.bool_)
        or not isinstance(value, int | np.integer)
        or (minimum is not None and value < minimum)
        or (maximum is not None and value > maximum)
    ):
        if minimum is not None and maximum is not None:
            span = f" in {minimum}..{maximum}"
        elif minimum is not None:
            span = f" >= {minimum}"
        else:
            span = "" if maximum is None else f" <= {maximum}"
        detail = f" {what}" if what else ""
        raise error(f"{name} must be an integer{span}{detail}, got {reprlib.repr(value)}")
    return int(value)


def _as_float(name: str, value: Any, error: type[Exception]) -> float:
    """``float(value)``, or ``error`` for an integer beyond the float range (no traceback)."""
    try:
        return float(value)
    except OverflowError:
        bits = int(value).bit_length() if isinstance(value, int | np.integer) else None
        size = f"an integer of {bits} bits" if bits else "a number"
        raise error(
            f"{name} must be a finite number, got {size}, beyond the float range (about 1.8e308)"
        ) from None


def real_number(name: str, value: Any, error: type[Exception], *, finite: bool = True) -> float:
    """A real number (an int, float or numpy scalar; not a bool or a string), or ``error``.

    The shared check of every number the library is handed: integers too large for a
    float are refused with a message, not turned into an infinity.

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : object
        The value.
    error : type of Exception
        Raised on failure.
    finite : bool, optional
        Also refuse NaN and infinities (default).

    Returns
    -------
    float
        ``float(value)``.
    """
    if finite:
        return finite_number(name, value, error)
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ):
        raise error(f"{name} must be a number, got {reprlib.repr(value)}")
    return _as_float(name, value, error)


def read_only(arr: np.ndarray) -> np.ndarray:
    """``arr`` itself, made read-only (its dtype kept; the caller hands it over)."""
    arr.setflags(write=False)
    return arr


def frozen(arr: Any) -> np.ndarray:
    """A read-only, C-contiguous float copy of ``arr`` (the caller's array is not touched)."""
    out = np.array(arr, dtype=float, order="C", copy=True)
    out.setflags(write=False)
    return out


def to_float_array(
    name: str, value: Any, error: type[Exception], what: str = "numbers"
) -> np.ndarray:
    """Convert ``value`` to a float array, or raise ``error`` naming ``name``.

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : array_like
        Integers or floats (booleans, strings, objects and ragged nestings are refused).
    error : type of Exception
        Raised on failure.
    what : str, optional
        What was expected, for the message.

    Returns
    -------
    numpy.ndarray
        A new float array (writable; shape and finiteness are the caller's to check).
    """
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":
            raise TypeError
        return np.array(raw, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name} must be {what}, got {reprlib.repr(value)}") from None


def finite_matrix(
    name: str,
    value: Any,
    rows: int | None,
    cols: int | None,
    error: type[Exception],
    *,
    finite: bool = True,
) -> np.ndarray:
    """A read-only finite 2-D float array of the given shape (``None``: any), or ``error``.

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : array_like
        The matrix.
    rows, cols : int or None
        Expected numbers of rows and columns.
    error : type of Exception
        Raised on failure.
    finite : bool, optional
        Also refuse NaN and infinities (default).

    Returns
    -------
    numpy.ndarray
        A read-only copy.
    """
    arr = to_float_array(name, value, error, "a matrix of numbers")
    want = (rows, cols)
    if arr.ndim != 2 or any(w is not None and n != w for n, w in zip(arr.shape, want, strict=True)):
        shape = tuple("any" if w is None else w for w in want)
        raise error(f"{name} must be a matrix of shape {shape}, got shape {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise error(f"{name} must be finite, got a NaN or an infinity")
    return frozen(arr)


class _OneBlasThread:
    """The process's one-BLAS-thread limit, set by the outermost user and lifted by the last.

    threadpoolctl's limit is process-wide state (the BLAS library's thread count), not a
    thread's: a flag per thread would let two threads (``analyze``'s main thread and its
    tuning-map thread) each set it and each restore it under the other. A count under a
    lock sets it once, whatever the threads.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._users = 0
        self._limit: Any = None

    def _forked(self) -> None:
        """In a forked child: a fresh lock (the parent's may have been held by another thread)."""
        self._lock = threading.Lock()

    def __enter__(self) -> None:
        with self._lock:
            if self._users == 0:
                import scipy.linalg  # noqa: F401  (loaded before the limit: its own BLAS)
                from threadpoolctl import threadpool_limits

                self._limit = threadpool_limits(limits=1, user_api="blas")
            self._users += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0:
                self._limit.restore_original_limits()
                self._limit = None


#: ``with single_blas_thread:`` runs the block with one BLAS thread (nested: no cost).
single_blas_thread = _OneBlasThread()
os.register_at_fork(after_in_child=single_blas_thread._forked)


def one_blas_thread(fn: Callable) -> Callable:
    """Run ``fn`` with one BLAS thread (:data:`single_blas_thread`), set once at the outermost call.

    The library's dense algebra is many small problems: one thread is faster than
    several competing for the cores, and much faster on a loaded machine. Nested calls
    (an analysis inside a tuning map), and calls from other threads while the limit is
    on, do not set it again.

    Parameters
    ----------
    fn : callable
        The function to wrap.

    Returns
    -------
    callable
        ``fn`` with the same signature and docstring.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with single_blas_thread:
            return fn(*args, **kwargs)

    return wrapper
