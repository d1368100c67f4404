"""Choosing the learning filter's cut-off over an uncertainty set."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .._arrays import frozen, one_blas_thread, to_float_array
from .._executor import check_executor, map_chunked
from ..controllers import as_reference
from ..design import CascadeDesign
from ..exceptions import DesignError
from ..learning_filter import LearningFilter
from ..models import Cascade
from ._robustness import _robust
from ._terms import _check_plant, _law_terms

__all__ = ["FilterChoice", "choose_filter"]


@dataclass(frozen=True, eq=False)
class FilterChoice:
    """The learning filter chosen over an uncertainty set.

    Attributes
    ----------
    learning_filter : LearningFilter or None
        The chosen filter (``None`` when no cut-off makes every plant converge).
    cutoffs : numpy.ndarray
        The cut-offs tried, increasing.
    spectral_radius : numpy.ndarray
        Worst spectral radius over the plants at each cut-off.
    sae_limit : numpy.ndarray
        Worst converged SAE over the plants at each cut-off (``inf`` where one does not
        converge, or not within the margin).
    design : CascadeDesign or None
        The design with the chosen filter.
    """

    learning_filter: LearningFilter | None
    cutoffs: np.ndarray
    spectral_radius: np.ndarray
    sae_limit: np.ndarray
    design: CascadeDesign | None


@one_blas_thread
def choose_filter(
    design: CascadeDesign,
    plants: Sequence[Cascade],
    reference: Any,
    disturbances: Any = None,
    *,
    cutoffs: Any = None,
    order: int = 2,
    margin: float = 0.02,
    observed: Sequence[int] | None = None,
    executor: Any = None,
) -> FilterChoice:
    """Choose the cut-off so that every plant converges with the smallest worst SAE limit.

    Every cut-off of the grid is analysed over all plants (eigenvalues and limits);
    among those where every plant converges with a spectral radius at most
    ``1 - margin`` (so that it settles in a reasonable number of batches: about
    ``14 / margin`` for a factor ``1e-6``), the one with the smallest worst-case SAE
    limit is kept. A lower cut-off filters more of what is learned: it makes the
    learning robust but leaves more error at the limit, so the best cut-off is usually
    just inside the converging region; the edge of that region next to the best grid
    point is then located by bisection and kept if better.

    Parameters
    ----------
    design : CascadeDesign
        Solution 2 (its own filter, if any, is replaced).
    plants : sequence of Cascade
        The uncertainty set (include the nominal plant).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    cutoffs : array_like, optional
        Cut-offs to try, in ``(0, π)``; by default 20 log-spaced from ``0.02π`` to
        ``0.95π``.
    order : int, optional
        Order of the filters.
    margin : float, optional
        Required distance of the worst spectral radius from 1, in ``[0, 1)``.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    executor : concurrent.futures.Executor, optional
        Analyse the cut-offs of the grid on it (and the plants of each bisection step);
        the same numbers as without.

    Returns
    -------
    FilterChoice
        The filter and the figures of every cut-off tried.
    """
    if not isinstance(design, CascadeDesign):
        raise DesignError(
            f"the learning filter is an option of Solution 2: design must be a CascadeDesign, "
            f"got {type(design).__name__}"
        )
    plants = list(plants) if isinstance(plants, Sequence) else []
    if not plants:
        raise DesignError("plants must be a non-empty sequence of Cascade")
    ref = as_reference(reference)
    grid = (
        np.geomspace(0.02 * np.pi, 0.95 * np.pi, 20)
        if cutoffs is None
        else np.sort(to_float_array("cutoffs", cutoffs, DesignError, "frequencies").ravel())
    )
    if grid.size == 0:
        raise DesignError("cutoffs must hold at least one frequency")

    mg = to_float_array("margin", margin, DesignError, "a number")
    if mg.ndim or not 0.0 <= float(mg) < 1.0:
        raise DesignError(f"margin must be a number in [0, 1), got {margin!r}")

    executor = check_executor(executor)
    fixed = (design, order, observed, plants, ref, disturbances, float(mg))

    def evaluate(c: float) -> float:
        return _filter_figures(c, *fixed, executor)[1]

    rho, limit = np.array(map_chunked(executor, _filter_figures, grid, *fixed)).T.copy()
    best_c, _ = _best_cutoff(grid, limit, evaluate)
    chosen = LearningFilter(best_c, order) if best_c is not None else None
    return FilterChoice(
        learning_filter=chosen,
        cutoffs=frozen(grid),
        spectral_radius=frozen(rho),
        sae_limit=frozen(limit),
        design=replace(design, learning_filter=chosen) if chosen is not None else None,
    )


def _best_cutoff(grid: np.ndarray, limit: np.ndarray, evaluate: Any) -> tuple[float | None, float]:
    """The grid's best cut-off, moved by bisection towards the converging edge above it.

    ``evaluate(c)`` is the worst SAE limit at ``c`` (``inf`` outside the margin).
    """
    if not np.any(np.isfinite(limit)):
        return None, np.inf
    j = int(np.argmin(limit))
    best_c, best_sae = float(grid[j]), float(limit[j])
    if j + 1 < grid.size and not np.isfinite(limit[j + 1]):
        lo, hi = float(grid[j]), float(grid[j + 1])
        for _ in range(8):  # the converging edge above the best grid point
            mid = math.sqrt(lo * hi)
            s = evaluate(mid)
            if np.isfinite(s):
                lo = mid
                if s < best_sae:
                    best_c, best_sae = mid, s
            else:
                hi = mid
    return best_c, best_sae


def _filter_figures(
    c: float,
    design: CascadeDesign,
    order: int,
    observed: Sequence[int] | None,
    plants: Sequence[Cascade],
    ref: np.ndarray,
    disturbances: Any,
    margin: float,
    executor: Any = None,
) -> tuple[float, float]:
    """Worst spectral radius and SAE limit at one cut-off (``inf`` outside the margin)."""
    d = replace(design, learning_filter=LearningFilter(float(c), order))
    law = _law_terms(d, observed, len(_check_plant(plants[0]).stages))
    rob = _robust(law, plants, ref, disturbances, "record", 1, False, executor, beyond=False)
    rho = rob.worst["spectral_radius"]
    ok = rob.converges and rho <= 1.0 - margin
    return rho, rob.worst["sae_limit"] if ok else np.inf


# --- tuning maps --------------------------------------------------------------------------
