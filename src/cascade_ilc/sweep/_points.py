"""One chunk of design points: what a worker runs.

:func:`run_points` (and :func:`_worker_setup`, run once on each worker) are plain
functions of this importable module, pickled by reference (their module path and
name): never a jitted function or a closure, which Dask and process pools cannot ship
to a fresh process reliably (numba #3026, dask/distributed #7929, #4597).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..analysis import VERDICTS, robustness
from ..controllers import BaselineController, IntegratedController
from ..design import BaselineDesign, design_baseline, design_cascade
from ..engine import DisturbanceDraw, sae_summary
from ..exceptions import CascadeILCError, SweepError
from ..learning_filter import LearningFilter
from ..simulation import simulate_ensemble
from ._description import Sweep

__all__ = ["LEVELS", "PointResult", "run_points"]

#: Quantile levels of the per-batch SAE summary.
LEVELS = (0.05, 0.5, 0.95)


@dataclass(frozen=True, eq=False)
class PointResult:
    """What was recorded for one design point.

    Attributes
    ----------
    index : int
        The point's index in :meth:`Sweep.points`.
    params : dict
        Its parameters.
    status : str
        ``"ok"``, ``"invalid"`` (no design exists) or ``"error"`` (the run failed).
    message : str
        Why, when not ``"ok"``.
    figures : dict
        ``final_sae`` (mean over every member of the last batch's SAE), ``nominal_sae``
        (the nominal plant, mean over the noise), ``worst_sae`` (the worst plant, mean
        over the noise), ``best_sae`` and ``best_batch`` (the smallest mean SAE over
        the batches), ``diverged`` (members); with ``verdict``: ``verdict`` (nominal
        plant), ``worst_verdict`` and ``growth`` (the worst spectral radius: the factor
        per batch); with ``constraints``: ``constraints`` (fraction of the last batch's
        samples where the unconstrained law goes beyond each bound, mean over members).
    sae : numpy.ndarray or None
        With ``sae``: ``(8, K)``, rows mean, std, best, worst, 5 %, 50 %, 95 % quantiles
        and diverged members of the SAE per batch (:func:`~cascade_ilc.engine.sae_summary`).
    seconds : float
        Time spent on the point.
    """

    index: int
    params: dict[str, float]
    status: str
    message: str
    figures: dict[str, Any]
    sae: np.ndarray | None
    seconds: float


def _fit(w: np.ndarray, size: int) -> Any:
    """A scenario's weight for a horizon of ``size``: as is, or as its one value."""
    return w if w.size == size or not np.all(w == w[0]) else float(w[0])


def _design(sweep: Sweep, params: Mapping[str, float]) -> Any:
    """The design of one point (raises the library's errors when none exists)."""
    sc, S = sweep.scenario, sweep.scenario.stages
    w = sc.design if sweep.solution == "solution2" else sc.baseline
    N, M = int(params.get("N", w.N)), int(params.get("M", w.M))
    alpha = params.get("alpha", _fit(w.alpha, N))
    gamma = params.get("gamma", _fit(w.gamma, M))
    if sweep.solution == "solution1":
        return design_baseline(sc.model, N, M, alpha, gamma)
    rows = [
        params.get(f"beta{i}", params.get("beta", _fit(r, N)))
        for i, r in enumerate(w.betas(S - 1), 1)
    ]
    beta = rows[0] if S == 2 else [np.atleast_1d(r) for r in rows]
    lf = sc.learning_filter
    cutoff = params.get("cutoff", lf.cutoff if lf is not None else None)
    order = int(params.get("order", lf.order if lf is not None else 2))
    if cutoff is None and "order" in params:
        raise SweepError("order is varied but there is no learning filter: vary cutoff too")
    filt = LearningFilter(float(cutoff), order) if cutoff is not None else None
    return design_cascade(sc.model, N, M, alpha, beta, gamma, learning_filter=filt)


def _activity(sweep: Sweep, run: Any) -> dict[str, float]:
    """Fraction of the last batch's samples beyond each bound (unconstrained law)."""
    c = sweep.scenario.constraints
    if c is None:
        return {}
    T = sweep.scenario.T
    u = run.u[:, -1]  # (E, T+1)
    checks = []
    if c.u is not None:
        checks.append(("u", u, c.u))
    if c.rate is not None:
        checks.append(("rate", np.diff(u, prepend=0.0, axis=-1), c.rate))
    checks += [(f"y{i}", run.y[:, i, -1], b) for i, b in c.outputs]
    out = {}
    for name, x, b in checks:
        lo, hi = b.over(T, name)
        beyond = (x < lo - 1e-9) | (x > hi + 1e-9) | ~np.isfinite(x)
        out[name] = float(beyond.mean())
    return out


def _figures(sweep: Sweep, design: Any, sae: np.ndarray) -> dict[str, Any]:
    """The figures of one point from its ``(plants, seeds, K)`` SAE."""
    per_plant = sae[:, :, -1].mean(axis=1)  # inf where a member diverged
    batch_mean = sae.reshape(-1, sae.shape[-1]).mean(axis=0)
    k = int(np.argmin(batch_mean))
    out = {
        "final_sae": float(batch_mean[-1]),
        "nominal_sae": float(per_plant[0]),
        "worst_sae": float(per_plant.max()),
        "best_sae": float(batch_mean[k]),
        "best_batch": k + 1,
        "diverged": int(np.sum(~np.isfinite(sae[:, :, -1]))),
    }
    if "verdict" in sweep.record:
        out.update(_verdicts(sweep, design))
    return out


def _verdicts(sweep: Sweep, design: Any) -> dict[str, Any]:
    """The verdict of every plant, as :func:`~cascade_ilc.analysis.robustness` gives it.

    The eigenvalues alone (``transient=False``, the fast path) decide every kind but
    ``marginal``: a spectral radius within its rounding error of 1 is decided by the
    growth of ``||Φ^k||``, which they leave out (the fast path then says ``marginal``
    where the norms may say ``diverges across batches``). Only those plants are
    analysed again with the norms, so the kinds are those of ``transient=True``.
    """
    sc = sweep.scenario
    args = (sc.reference, sc.disturbances)
    rob = robustness(design, sweep.plants, *args, transient=False)
    kinds = [v.kind for v in rob.verdicts]
    unsure = [i for i, kind in enumerate(kinds) if kind == "marginal"]
    if unsure:
        full = robustness(design, [sweep.plants[i] for i in unsure], *args, transient=True)
        for i, v in zip(unsure, full.verdicts, strict=True):
            kinds[i] = v.kind
    return {
        "verdict": kinds[0],
        "worst_verdict": min(kinds, key=VERDICTS.index),
        "growth": rob.worst["spectral_radius"],  # the same with or without the norms
    }


def _point(sweep: Sweep, index: int, params: dict[str, float]) -> PointResult:
    start = time.perf_counter()
    sc = sweep.scenario

    def result(status: str, message: str, figures: dict, sae: Any = None) -> PointResult:
        seconds = time.perf_counter() - start
        return PointResult(index, params, status, message, figures, sae, seconds)

    try:
        design = _design(sweep, params)
    except CascadeILCError as exc:
        return result("invalid", str(exc), {})
    seeds = sweep.noise(index)
    P, Ns = len(sweep.plants), len(seeds)
    plants = [p for p in sweep.plants for _ in seeds]  # member e = (plant e // Ns, seed e % Ns)
    draw = DisturbanceDraw(sc.disturbances, sweep.batches, seeds * P)
    try:
        if isinstance(design, BaselineDesign):  # the unconstrained law (docs/sweep.md)
            law = BaselineController(design, sc.reference, stages=sc.stages)
        else:
            law = IntegratedController(design, sc.reference)
        run = simulate_ensemble(law, plants, draw, keep="sae")
        figures = _figures(sweep, design, run.sae.reshape(P, Ns, -1))
    except (CascadeILCError, np.linalg.LinAlgError) as exc:  # e.g. an eigensolver that fails
        return result("error", str(exc), {})
    if "constraints" in sweep.record:
        figures["constraints"] = _activity(sweep, run)
    summary = None
    if "sae" in sweep.record:
        s = sae_summary(run.sae, LEVELS)
        summary = np.vstack([s.mean, s.std, s.best, s.worst, *s.quantiles, s.diverged])
    return result("ok", "", figures, summary)


def run_points(sweep: Sweep, indices: Sequence[int]) -> list[PointResult]:
    """Compute some points of a sweep: what a worker runs (a plain, importable function).

    Parameters
    ----------
    sweep : Sweep
        The sweep.
    indices : sequence of int
        Indices into :meth:`Sweep.points`.

    Returns
    -------
    list of PointResult
        One per index, in order; an invalid design or a failed run is a result too.
    """
    points = sweep.points()
    return [_point(sweep, int(i), dict(points[int(i)])) for i in indices]


def _worker_setup() -> str:
    """On a worker: one BLAS thread; returns the worker's numba cache directory."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    return os.environ.get("NUMBA_CACHE_DIR", "(numba's default, beside the package)")
