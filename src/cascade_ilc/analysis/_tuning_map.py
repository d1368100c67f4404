"""Tuning maps: verdict and figures over a grid of two design parameters."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .._arrays import frozen, one_blas_thread, to_float_array
from .._executor import map_chunked
from ..controllers import as_reference
from ..design import Weights, design_baseline, design_cascade
from ..exceptions import CascadeILCError, DesignError
from ..learning_filter import LearningFilter
from ..models import Cascade
from ._analysis import _analyze
from ._terms import _check_plant, _count, _law_terms
from ._verdict import _NUMERICAL, _json

__all__ = ["TuningMap", "tuning_map"]


#: Parameters a tuning map may vary.
_TUNABLE = ("alpha", "beta", "gamma", "N", "M", "cutoff")


@dataclass(frozen=True, eq=False)
class TuningMap:
    """Verdict and figures over a grid of two design parameters.

    Attributes
    ----------
    x, y : str
        The parameters (``"alpha"``, ``"beta"``, ``"gamma"``, ``"N"``, ``"M"``,
        ``"cutoff"``); ``x`` varies along columns, ``y`` along rows.
    x_values, y_values : numpy.ndarray
        Their values.
    verdict : numpy.ndarray
        ``(len(y), len(x))`` of str: a :data:`VERDICTS` entry, ``"invalid"`` where no
        design exists (e.g. ``M > N``), or ``"failed"`` where the analysis failed
        numerically (after the fallbacks of the SVD).
    spectral_radius, transient_growth, sae_limit, time_radius : numpy.ndarray
        ``(len(y), len(x))`` floats (NaN where invalid; ``sae_limit`` NaN where it does
        not converge).
    failures : tuple of (float, float, str)
        ``(y value, x value, error)`` of every point that failed numerically.
    """

    x: str
    y: str
    x_values: np.ndarray
    y_values: np.ndarray
    verdict: np.ndarray
    spectral_radius: np.ndarray
    transient_growth: np.ndarray
    sae_limit: np.ndarray
    time_radius: np.ndarray
    failures: tuple[tuple[float, float, str], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready grids.

        Returns
        -------
        dict of str to Any
            Names, values and every grid as nested lists.
        """

        def grid(a: np.ndarray) -> list:
            return [[_json(float(v)) for v in row] for row in a]

        return {
            "x": self.x,
            "y": self.y,
            "x_values": [float(v) for v in self.x_values],
            "y_values": [float(v) for v in self.y_values],
            "verdict": self.verdict.tolist(),
            "spectral_radius": grid(self.spectral_radius),
            "transient_growth": grid(self.transient_growth),
            "sae_limit": grid(self.sae_limit),
            "time_radius": grid(self.time_radius),
            "failures": [list(f) for f in self.failures],
        }


def _tuning_point(
    point: tuple[tuple[str, float], tuple[str, float]],
    model: Cascade,
    plant: Cascade,
    ref: np.ndarray,
    disturbances: Any,
    weights: Weights,
    solution: str,
    learning_filter: LearningFilter | None,
    K: int,
    observed: Sequence[int] | None,
) -> tuple[str, float, float, float, float, str]:
    """Verdict, figures and failure message at one grid point.

    ``"invalid"`` and NaN where no design exists; ``"failed"``, NaN and the message where
    the analysis failed numerically (the other points go on).
    """
    params = {
        "N": weights.N,
        "M": weights.M,
        "alpha": weights.alpha,
        "beta": weights.beta,
        "gamma": weights.gamma,
    }
    cutoff = learning_filter.cutoff if learning_filter is not None else None
    for name, val in point:
        if name == "cutoff":
            cutoff = float(val)
        elif name in ("N", "M"):
            params[name] = round(val)
        else:
            params[name] = float(val)
    for name in ("alpha", "gamma", "beta"):  # a vector weight does not fit a new horizon
        size = params["M"] if name == "gamma" else params["N"]
        v = np.asarray(params[name])
        if v.ndim == 1 and v.size != size:
            params[name] = float(v[0]) if np.all(v == v[0]) else v
    try:
        if solution == "solution1":
            des = design_baseline(model, params["N"], params["M"], params["alpha"], params["gamma"])
        else:
            des = design_cascade(
                model, params["N"], params["M"], params["alpha"], params["beta"], params["gamma"]
            )
            if cutoff is not None:
                order = learning_filter.order if learning_filter is not None else 2
                des = replace(des, learning_filter=LearningFilter(cutoff, order))
        law = _law_terms(des, observed, len(plant.stages))
    except CascadeILCError:
        return ("invalid", np.nan, np.nan, np.nan, np.nan, "")
    try:
        # the decision only: the map reads no figure beyond the window
        v = _analyze(law, plant, ref, disturbances, "record", K, True, 257, beyond=False).verdict
    except _NUMERICAL as exc:
        return ("failed", np.nan, np.nan, np.nan, np.nan, f"{type(exc).__name__}: {exc}")
    limit = v.sae_limit if v.sae_limit is not None else np.nan
    return (v.kind, v.spectral_radius, v.transient_growth, limit, v.time_radius, "")


@one_blas_thread
def tuning_map(
    model: Cascade,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    weights: Weights,
    x: tuple[str, Any],
    y: tuple[str, Any],
    solution: str = "solution2",
    learning_filter: LearningFilter | None = None,
    batches: int = 30,
    observed: Sequence[int] | None = None,
    executor: Any = None,
) -> TuningMap:
    """Verdict, spectral radius, transient growth and SAE limit over two parameters.

    Parameters
    ----------
    model : Cascade
        The design model.
    plant : Cascade
        The true plant.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    weights : Weights
        The design's settings; the two parameters are replaced at each grid point.
    x, y : tuple of (str, array_like)
        Parameter name and values along the columns and the rows. ``"N"`` and ``"M"``
        take integers; ``"cutoff"`` (Solution 2 only) is the learning filter's cut-off.
    solution : str, optional
        ``"solution2"`` (the cascade design) or ``"solution1"`` (the baseline).
    learning_filter : LearningFilter, optional
        Solution 2's filter at every grid point (its cut-off varies when ``"cutoff"`` is
        a parameter; order 2 when it is and no filter is given).
    batches : int, optional
        ``K`` of the transient growth.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    executor : concurrent.futures.Executor, optional
        Analyse the grid points on it, in chunks; the same numbers as without.

    Returns
    -------
    TuningMap
        The grids.
    """
    if not isinstance(weights, Weights):
        raise DesignError(f"weights must be a Weights, got {type(weights).__name__}")
    if solution not in ("solution1", "solution2"):
        raise DesignError(f"solution must be 'solution1' or 'solution2', got {solution!r}")
    (xn, xv), (yn, yv) = _axes(x, y, solution)
    ref = as_reference(reference)
    plant = _check_plant(plant)
    K = _count("batches", batches, 1)
    grid = [((xn, xval), (yn, yval)) for yval in yv for xval in xv]
    fixed = (model, plant, ref, disturbances, weights, solution, learning_filter, K, observed)
    figures = map_chunked(executor, _tuning_point, grid, *fixed)
    shape = (yv.size, xv.size)
    kinds = np.array([f[0] for f in figures], dtype=object).reshape(shape)
    rho, growth, limit, time = np.array([f[1:5] for f in figures], dtype=float).T.reshape(4, *shape)
    failures = [  # each point on its own: a numerical failure marks it, the map goes on
        (float(p[1][1]), float(p[0][1]), f[5]) for p, f in zip(grid, figures, strict=True) if f[5]
    ]
    return TuningMap(
        x=xn,
        y=yn,
        x_values=frozen(xv),
        y_values=frozen(yv),
        verdict=kinds,
        spectral_radius=frozen(rho),
        transient_growth=frozen(growth),
        sae_limit=frozen(limit),
        time_radius=frozen(time),
        failures=tuple(failures),
    )


def _axes(x: Any, y: Any, solution: str) -> list[tuple[str, np.ndarray]]:
    """``[(name, values)]`` of the two axes of a tuning map, checked."""
    axes = []
    for what, arg in (("x", x), ("y", y)):
        if not (isinstance(arg, tuple) and len(arg) == 2 and arg[0] in _TUNABLE):
            raise DesignError(
                f"{what} must be (name, values) with name in {', '.join(_TUNABLE)}, got {arg!r}"
            )
        vals = to_float_array(f"{what} values", arg[1], DesignError, "numbers").ravel()
        if vals.size == 0:
            raise DesignError(f"{what} must give at least one value")
        if arg[0] == "cutoff" and solution != "solution2":
            raise DesignError("the learning filter (cutoff) is an option of Solution 2 only")
        axes.append((arg[0], vals))
    if axes[0][0] == axes[1][0]:
        raise DesignError(f"x and y must be different parameters, got {axes[0][0]!r} twice")
    return axes
