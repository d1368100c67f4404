"""Performance indices of a batch: SAE (50), and RMSE and IAE beside it."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._arrays import to_float_array
from .exceptions import SimulationError

__all__ = ["iae", "rmse", "sae"]


def _errors(error: Any) -> np.ndarray:
    """``error`` as a float array with at least one sample after ``t = 0``."""
    e = to_float_array("error", error, SimulationError, "an array of numbers")
    if e.ndim == 0 or e.shape[-1] < 2:
        raise SimulationError(
            f"error must have time on its last axis with t = 0..T, T >= 1, got shape {e.shape}"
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
        One value per batch (the last axis summed away).
    """
    return np.sum(np.abs(_errors(error)[..., 1:]), axis=-1)


def rmse(error: np.ndarray) -> np.ndarray:
    """Root-mean-square error per batch over ``t = 1..T`` (the samples of (50)).

    Parameters
    ----------
    error : array_like
        ``y_r - y0`` with time on the last axis.

    Returns
    -------
    numpy.ndarray
        One value per batch.
    """
    return np.sqrt(np.mean(np.square(_errors(error)[..., 1:]), axis=-1))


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
        One value per batch.
    """
    dt = None if isinstance(sample_time, bool | str) else np.asarray(sample_time)
    if dt is None or dt.dtype.kind not in "iuf" or dt.ndim or not (np.isfinite(dt) and dt > 0):
        raise SimulationError(f"sample_time must be a positive number, got {sample_time!r}")
    return float(dt) * sae(error)
