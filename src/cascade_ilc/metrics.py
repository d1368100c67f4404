"""Performance indices of a batch: SAE (50), and RMSE and IAE beside it."""

from __future__ import annotations

import numpy as np

__all__ = ["iae", "rmse", "sae"]


def sae(error: np.ndarray) -> np.ndarray:
    """Summed absolute error per batch, ``SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|``, (50).

    Parameters
    ----------
    error : numpy.ndarray
        ``y_r - y0`` with time on the last axis (``t = 0..T``); ``t = 0`` is not counted.

    Returns
    -------
    numpy.ndarray
        One value per batch (the last axis summed away).
    """
    return np.sum(np.abs(error[..., 1:]), axis=-1)


def rmse(error: np.ndarray) -> np.ndarray:
    """Root-mean-square error per batch over ``t = 1..T`` (the samples of (50)).

    Parameters
    ----------
    error : numpy.ndarray
        ``y_r - y0`` with time on the last axis.

    Returns
    -------
    numpy.ndarray
        One value per batch.
    """
    return np.sqrt(np.mean(np.square(error[..., 1:]), axis=-1))


def iae(error: np.ndarray, sample_time: float = 1.0) -> np.ndarray:
    """Integrated absolute error per batch, ``sample_time * SAE``.

    Parameters
    ----------
    error : numpy.ndarray
        ``y_r - y0`` with time on the last axis.
    sample_time : float, optional
        Sampling period; with the default 1 the IAE equals the SAE (50).

    Returns
    -------
    numpy.ndarray
        One value per batch.
    """
    return sample_time * sae(error)
