"""Array helpers shared by the modules: numeric conversion and read-only copies."""

from __future__ import annotations

import reprlib
from typing import Any

import numpy as np

__all__ = ["frozen", "to_float_array"]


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
