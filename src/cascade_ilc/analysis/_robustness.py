"""Robustness: the worst case of every figure over a set of true plants."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import one_blas_thread, to_float_array
from .._executor import check_executor, map_chunked
from ..controllers import as_reference
from ..design import BaselineDesign, CascadeDesign
from ..exceptions import CascadeILCError, DesignError
from ..models import Cascade, SubProcess
from ._analysis import _analyze
from ._lifted import _prepare
from ._terms import _check_plant, _count, _law_terms, _LawTerms
from ._verdict import _NUMERICAL, VERDICTS, Verdict, _failed, _json

__all__ = ["Robustness", "largest_perturbation", "robustness", "uncertainty_set"]


_FIGURES = ("time_radius", "spectral_radius", "norm", "transient_growth", "learning_gain_peak")


def _free_coefficients(plant: Cascade) -> list[tuple[int, str, int]]:
    """(stage, "A" or "B", lag) of every coefficient that may be perturbed."""
    out = []
    for i, st in enumerate(plant.stages):
        out += [(i, "A", j) for j in range(1, st.A.size) if st.A[j] != 0.0]
        out += [(i, "B", j) for j in range(st.B.size) if st.B[j] != 0.0]
    return out


def _perturb(plant: Cascade, coefs: list, delta: np.ndarray) -> Cascade:
    A = [st.A.copy() for st in plant.stages]
    B = [st.B.copy() for st in plant.stages]
    for (i, which, j), x in zip(coefs, delta, strict=True):
        (A if which == "A" else B)[i][j] *= 1.0 + x
    return Cascade(
        tuple(SubProcess(a, b, st.name) for a, b, st in zip(A, B, plant.stages, strict=True))
    )


@one_blas_thread
def uncertainty_set(
    plant: Cascade, p: float, *, samples: int | None = None, seed: int = 0
) -> tuple[Cascade, ...]:
    """True plants around ``plant``: every coefficient times ``1 + p δ``, ``|δ| <= 1``.

    The coefficients perturbed are every ``a_j`` (``j >= 1``) and every non-zero ``b_j``
    of every stage (zeros stay zero, so delays and strict properness are kept).

    Given an :class:`~cascade_ilc.identification.Identification` instead,
    ``uncertainty_set(identification, count, seed=seed)`` draws ``count`` stable plants
    from its estimated covariance
    (:func:`~cascade_ilc.identification.plausible_plants`).

    Parameters
    ----------
    plant : Cascade or Identification
        The centre (usually the design model), or an identification.
    p : float
        Largest relative perturbation, ``>= 0`` (for an identification: the number of
        plants to draw).
    samples : int, optional
        Number of seeded Monte-Carlo draws (``δ`` uniform); when omitted, every vertex
        ``δ = ±1`` of the box (``2^m`` plants; ``m <= 12``).
    seed : int, optional
        Seed of the draws. The same seed gives the same directions ``δ`` for every
        ``p``, so that the sets are nested as ``p`` grows.

    Returns
    -------
    tuple of Cascade
        The nominal plant first, then the perturbed ones.
    """
    from ..identification import Identification, plausible_plants

    if isinstance(plant, Identification):
        return plausible_plants(plant, p, seed=seed)
    plant = _check_plant(plant)
    pv = to_float_array("p", p, DesignError, "a number")
    if pv.ndim != 0 or not (np.isfinite(pv) and pv >= 0):
        raise DesignError(f"p must be a relative perturbation >= 0, got {p!r}")
    coefs = _free_coefficients(plant)
    m = len(coefs)
    if samples is None:
        if m > 12:
            raise DesignError(
                f"the plant has {m} coefficients: 2^{m} vertices are too many, give samples="
            )
        deltas = np.array(list(itertools.product((-1.0, 1.0), repeat=m)))
    else:
        count = _count("samples", samples, 1)
        deltas = np.random.default_rng(_count("seed", seed, 0)).uniform(-1.0, 1.0, (count, m))
    return (plant, *(_perturb(plant, coefs, float(pv) * dl) for dl in deltas))


@dataclass(frozen=True, eq=False)
class Robustness:
    """Worst case of every figure over a set of true plants.

    Attributes
    ----------
    verdicts : tuple of Verdict
        One per plant, in the order given; ``kind == "failed"`` where the analysis failed
        numerically (after the fallbacks), with the error as the reason.
    worst : dict
        Figure name to its worst value: ``time_radius``, ``spectral_radius``, ``norm``,
        ``transient_growth``, ``learning_gain_peak`` (largest), ``sae_limit`` (largest
        over the converging plants, ``inf`` if one does not converge).
    worst_plant : dict
        Figure name to the index of the plant where it is reached.
    converges : bool
        Every plant converges.
    """

    verdicts: tuple[Verdict, ...]
    worst: dict[str, float]
    worst_plant: dict[str, int]
    converges: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Returns
        -------
        dict of str to Any
            Worst figures, where they are reached, and the count of each verdict.
        """
        counts = {k: sum(v.kind == k for v in self.verdicts) for k in (*VERDICTS, "failed")}
        return {
            "plants": len(self.verdicts),
            "failed": [i for i, v in enumerate(self.verdicts) if v.kind == "failed"],
            "converges": self.converges,
            "verdict_counts": counts,
            "worst": {k: _json(v) for k, v in self.worst.items()},
            "worst_plant": dict(self.worst_plant),
        }


def _robust(
    law: _LawTerms,
    plants: Sequence[Cascade],
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
    executor: Any = None,
    beyond: bool = True,
) -> Robustness:
    """The verdict on every plant and the worst figures; ``beyond=False``: decisions only.

    Plants with the same coefficients (e.g. every draw of ``uncertainty_set`` at ``p = 0``)
    are analysed once: the analysis reads nothing else of a plant.
    """
    unique, twin = _distinct(plants)
    found = map_chunked(
        executor, _plant_verdict, unique, law, ref, d, filter_on, batches, transient, beyond
    )
    verdicts = [found[i] for i in twin]
    worst, where = {}, {}
    for name in _FIGURES:
        vals = np.array([getattr(v, name) for v in verdicts], dtype=float)
        vals = np.where(np.isnan(vals), -np.inf, vals)
        i = int(np.argmax(vals))
        worst[name], where[name] = float(vals[i]), i
    saes = np.array([v.sae_limit if v.sae_limit is not None else np.inf for v in verdicts])
    i = int(np.argmax(saes))
    worst["sae_limit"], where["sae_limit"] = float(saes[i]), i
    ok = all(v.kind == "converges" for v in verdicts)
    return Robustness(verdicts=tuple(verdicts), worst=worst, worst_plant=where, converges=ok)


def _distinct(plants: Sequence[Cascade]) -> tuple[list[Cascade], list[int]]:
    """The plants of distinct coefficients, and the index among them of every plant."""
    unique: list[Cascade] = []
    index: dict[tuple, int] = {}
    twin = []
    for plant in plants:
        stages = getattr(plant, "stages", None)
        try:
            key = tuple((st.A.tobytes(), st.B.tobytes(), st.A.size) for st in stages)
        except (AttributeError, TypeError):  # not a Cascade: _plant_verdict says so
            key = ("object", id(plant))
        if key not in index:
            index[key] = len(unique)
            unique.append(plant)
        twin.append(index[key])
    return unique, twin


def _plant_verdict(
    plant: Cascade,
    law: _LawTerms,
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
    beyond: bool = True,
) -> Verdict:
    """The verdict on one plant (a plain function: what an executor's worker runs).

    Each plant on its own: a numerical failure marks it, the others go on.
    """
    plant = _check_plant(plant)
    try:
        return _analyze(law, plant, ref, d, filter_on, batches, transient, 257, beyond).verdict
    except _NUMERICAL as exc:
        return _failed(exc)


@one_blas_thread
def robustness(
    design: CascadeDesign | BaselineDesign,
    plants: Sequence[Cascade],
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 50,
    transient: bool = True,
    executor: Any = None,
) -> Robustness:
    """Analyse one design over a set of true plants and keep the worst of each figure.

    The law's parts (horizon matrix, feedback polynomials, filter matrix) are built
    once; each plant adds only its Markov parameters, its within-batch loop and the
    eigenvalues.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plants : sequence of Cascade
        The true plants, e.g. from :func:`uncertainty_set`, or a list of one's own.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts.
    batches : int, optional
        ``K`` of the transient growth.
    transient : bool, optional
        Compute the norms (off: eigenvalues, limits and poles only, much faster).
    executor : concurrent.futures.Executor, optional
        Analyse the plants on it, in chunks (e.g. a ``ProcessPoolExecutor`` or a Dask
        ``Client.get_executor()``); the same numbers as without.

    Returns
    -------
    Robustness
        The worst case of every figure.
    """
    plants = list(plants) if isinstance(plants, Sequence) else []
    if not plants:
        raise DesignError("plants must be a non-empty sequence of Cascade")
    S = len(_check_plant(plants[0]).stages)
    law = _law_terms(design, observed, S)
    ref = as_reference(reference)
    return _robust(
        law, plants, ref, disturbances, filter_on, _count("batches", batches, 1), bool(transient),
        check_executor(executor),
    )  # fmt: skip


@one_blas_thread
def largest_perturbation(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    samples: int | None = 16,
    seed: int = 0,
    p_max: float = 1.0,
    tol: float = 1e-3,
    observed: Sequence[int] | None = None,
) -> float:
    """The largest ``p`` for which every plant of :func:`uncertainty_set` converges.

    Bisection on ``p`` over the nested sets ``uncertainty_set(plant, p, samples=...,
    seed=...)`` (eigenvalues only: no norms).

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The centre of the set (usually the design model).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    samples : int or None, optional
        Monte-Carlo draws per ``p`` (``None``: every vertex).
    seed : int, optional
        Seed of the draws.
    p_max : float, optional
        Upper end of the search.
    tol : float, optional
        Width of the final bracket.
    observed : sequence of int, optional
        Plant stage each design stage reads.

    Returns
    -------
    float
        ``p`` (``0.0`` if even the centre does not converge, ``p_max`` if all of
        ``[0, p_max]`` does).
    """
    law, plant, ref = _prepare(design, plant, reference, observed)
    hi = to_float_array("p_max", p_max, DesignError, "a number")
    tl = to_float_array("tol", tol, DesignError, "a number")
    if hi.ndim or tl.ndim or not (hi > 0 and tl > 0):
        raise DesignError(f"p_max and tol must be positive numbers, got {p_max!r}, {tol!r}")

    def ok(p: float) -> bool:
        plants = uncertainty_set(plant, p, samples=samples, seed=seed)
        try:
            rob = _robust(law, plants, ref, disturbances, "record", 1, False, beyond=False)
            return rob.converges
        except CascadeILCError:
            return False  # e.g. a perturbed plant's delay beyond T

    lo, hi = 0.0, float(hi)
    if not ok(0.0):
        return 0.0
    if ok(hi):
        return hi
    while hi - lo > float(tl):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo
