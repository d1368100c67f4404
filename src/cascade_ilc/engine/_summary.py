"""Statistics of the SAE over the members of an ensemble, batch by batch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import frozen, to_float_array
from ..exceptions import SimulationError


@dataclass(frozen=True, eq=False)
class SaeSummary:
    """Statistics of the SAE (50) over the members of an ensemble, batch by batch.

    A member whose run diverged has ``SAE = inf`` from that batch on: it counts in
    ``diverged``, ``worst`` and the quantiles, not in ``mean`` and ``std``.

    Attributes
    ----------
    members : int
        Number of members ``E``.
    levels : numpy.ndarray
        Probability levels of :attr:`quantiles`, in ``[0, 1]``.
    mean : numpy.ndarray
        Mean over the members that had not diverged, ``(K,)`` (NaN if none).
    std : numpy.ndarray
        Sample standard deviation (``ddof = 1``) over the same members (NaN if fewer
        than 2).
    quantiles : numpy.ndarray
        ``(len(levels), K)``: the nearest-rank quantile, the smallest SAE that at
        least a fraction ``level`` of the members do not exceed (level 0: the best).
    best, worst : numpy.ndarray
        Smallest and largest SAE, ``(K,)``.
    diverged : numpy.ndarray
        Number of members whose run had diverged by each batch, ``(K,)``.
    """

    members: int
    levels: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    quantiles: np.ndarray
    best: np.ndarray
    worst: np.ndarray
    diverged: np.ndarray


def sae_summary(sae: Any, levels: Sequence[float] = (0.05, 0.5, 0.95)) -> SaeSummary:
    """Mean, spread, quantiles and extremes of the SAE per batch over an ensemble.

    Parameters
    ----------
    sae : array_like
        ``(E, K)``: the SAE of every member and batch (``inf`` where a run diverged).
    levels : sequence of float, optional
        Probability levels of the quantiles, each in ``[0, 1]``.

    Returns
    -------
    SaeSummary
        One value per batch for every statistic.
    """
    x = to_float_array("sae", sae, SimulationError, "an (E, K) table of numbers")
    if x.ndim != 2 or x.size == 0 or np.any(np.isnan(x)) or np.any(x < 0):
        raise SimulationError(
            f"sae must be a non-empty (E, K) table of SAE values >= 0 (inf where a run "
            f"diverged), got shape {x.shape}"
        )
    q = to_float_array("levels", list(levels), SimulationError, "a sequence of numbers")
    if q.ndim != 1 or not np.all((q >= 0) & (q <= 1)):
        raise SimulationError(f"levels must be numbers in [0, 1], got {list(levels)!r}")
    E = x.shape[0]
    ok = np.isfinite(x)
    count = ok.sum(axis=0)
    total = np.where(ok, x, 0.0).sum(axis=0)
    mean = np.divide(total, count, out=np.full(count.shape, np.nan), where=count > 0)
    dev2 = np.where(ok, np.square(x - np.where(ok, mean, 0.0)), 0.0).sum(axis=0)
    std = np.sqrt(np.divide(dev2, count - 1, out=np.full(count.shape, np.nan), where=count > 1))
    ranked = np.sort(x, axis=0)
    ranks = np.maximum(np.ceil(q * E).astype(int) - 1, 0)  # nearest rank
    diverged = (E - count).astype(np.int64)  # read-only like every other field
    diverged.setflags(write=False)
    return SaeSummary(
        members=E,
        levels=frozen(q),
        mean=frozen(mean),
        std=frozen(std),
        quantiles=frozen(ranked[ranks]),
        best=frozen(ranked[0]),
        worst=frozen(ranked[-1]),
        diverged=diverged,
    )
