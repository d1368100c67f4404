"""Performance indices of a batch: SAE (50), and RMSE and IAE beside it."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._arrays import finite_number, to_float_array
from .exceptions import SimulationError

__all__ = ["iae", "rmse", "sae"]


def _errors(error: Any) -> np.ndarray:
    """``error`` as a finite float array with at least one sample after ``t = 0``."""
    e = to_float_array("error", error, SimulationError, "an array of numbers")
    if e.ndim == 0 or e.shape[-1] < 2:
        raise SimulationError(
            f"error must have time on its last axis with t = 0..T, T >= 1, got shape {e.shape}"
        )
    if not np.all(np.isfinite(e)):
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(e))[0])
        raise SimulationError(
            f"error must be finite, got {e[where]} at index {where} (a diverged run? "
            "SimulationResult gives such batches an index of inf)"
        )
    return e


def sae(error: np.ndarray) -> np.ndarray:
    """Summed absolute error per batch, ``SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|``, (50).

    Parameters
    ----------
    error : array_like
        ``y_r - y0`` with time on the last axis (``t = 0..T``); ``t = 0`` is not counted.

    Returns
    -------
    numpy.ndarray
        One value per batch (the last axis summed away); ``inf`` only if the sum
        exceeds the largest float.
    """
    e = _errors(error)
    with np.errstate(over="ignore"):
        return np.sum(np.abs(e[..., 1:]), axis=-1)


def rmse(error: np.ndarray) -> np.ndarray:
    """Root-mean-square error per batch over ``t = 1..T`` (the samples of (50)).

    Parameters
    ----------
    error : array_like
        ``y_r - y0`` with time on the last axis.

    Returns
    -------
    numpy.ndarray
        One value per batch (computed scaled by the largest error, so that it does not
        overflow for errors beyond ``1e154``).
    """
    e = np.abs(_errors(error)[..., 1:])
    scale = np.max(e, axis=-1, keepdims=True)
    unit = np.divide(e, scale, out=np.zeros_like(e), where=scale > 0)
    return scale[..., 0] * np.sqrt(np.mean(np.square(unit), axis=-1))


def iae(error: np.ndarray, sample_time: float = 1.0) -> np.ndarray:
    """Integrated absolute error per batch, ``sample_time * SAE``.

    Parameters
    ----------
    error : array_like
        ``y_r - y0`` with time on the last axis.
    sample_time : float, optional
        Sampling period; with the default 1 the IAE equals the SAE (50).

    Returns
    -------
    numpy.ndarray
        One value per batch (``inf`` only beyond the largest float).
    """
    try:
        dt = finite_number("sample_time", sample_time, SimulationError)
    except SimulationError:
        dt = -1.0
    if not dt > 0:
        raise SimulationError(f"sample_time must be a positive number, got {sample_time!r}")
    with np.errstate(over="ignore"):
        return float(dt) * sae(error)
