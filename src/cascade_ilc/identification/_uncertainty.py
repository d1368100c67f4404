"""The uncertainty of an identification: plausible plants and how a design fares on them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import integer
from ..exceptions import IdentificationError
from ..models import Cascade, SubProcess
from ._fit import _ab
from ._report import Identification, _finite

__all__ = ["PlantSet", "UncertaintyReport", "assess_uncertainty", "plausible_plants"]


@dataclass(frozen=True, eq=False)
class PlantSet(Sequence):
    """Plausible plants drawn from an identification: a sequence of :class:`Cascade`.

    Attributes
    ----------
    plants : tuple of Cascade
        The identified model first, then the stable draws.
    drawn : int
        Draws made in all.
    rejected : int
        Draws rejected because a stage had a pole on or outside the unit circle.
    seed : int
        Seed of the draws.
    """

    plants: tuple[Cascade, ...]
    drawn: int
    rejected: int
    seed: int

    def __len__(self) -> int:
        return len(self.plants)

    def __getitem__(self, i: Any) -> Any:
        return self.plants[i]


def plausible_plants(identification: Identification, count: int, seed: int = 0) -> PlantSet:
    """Draw stable plants from the estimated parameter covariance of every stage.

    Each stage's ``theta`` is drawn from ``N(theta_hat, covariance)``, the stages
    independently (each is fitted on its own); a draw with a pole ``|z| >= 1`` in a stage
    is rejected and counted. Also reached as ``uncertainty_set(identification, count,
    seed)`` of :mod:`cascade_ilc.analysis`.

    Parameters
    ----------
    identification : Identification
        A cascade identification (2 or more stages).
    count : int
        Stable draws wanted (``>= 1``).
    seed : int, optional
        Seed of the draws.

    Returns
    -------
    PlantSet
        The identified model followed by ``count`` stable draws.

    Raises
    ------
    IdentificationError
        If fewer than one draw in 100 is stable (the model is too uncertain).
    """
    if not isinstance(identification, Identification):
        raise IdentificationError(
            f"identification must be an Identification, got {type(identification).__name__}"
        )
    if len(identification.stages) < 2:
        raise IdentificationError("plausible plants need a cascade of 2 or more stages, got 1")
    for name, v, lo in (("count", count, 1), ("seed", seed, 0)):
        integer(name, v, IdentificationError, minimum=lo)
    rng = np.random.default_rng(int(seed))
    nominal = identification.model
    plants, drawn, rejected = [nominal], 0, 0
    while len(plants) < count + 1:
        if drawn >= 100 * count:
            raise IdentificationError(
                f"only {len(plants) - 1} of {drawn} draws are stable: the identified model "
                "is too uncertain to draw plausible plants (record more batches)"
            )
        drawn += 1
        stages = []
        for s in identification.stages:
            theta = rng.multivariate_normal(s.theta, s.covariance, method="eigh")
            A, B = _ab(theta, *s.orders)
            if A.size > 1 and np.max(np.abs(np.roots(A))) >= 1.0:
                break
            if not np.any(B != 0):
                break
            stages.append(SubProcess(A, B, f"{s.name} (drawn)"))
        if len(stages) < len(identification.stages):
            rejected += 1
            continue
        plants.append(Cascade(tuple(stages)))
    return PlantSet(tuple(plants), drawn, rejected, int(seed))


@dataclass(frozen=True, eq=False)
class UncertaintyReport:
    """How a design fares over the plants plausible after an identification.

    Attributes
    ----------
    share : float
        Fraction of the plants for which the design converges.
    worst_plant : int
        Index (in the plant set) of the plant with the largest spectral radius.
    worst_spectral_radius : float
        That spectral radius.
    learning_filter : LearningFilter or None
        A filter making every plant converge (``None``: none found, or none needed).
    filtered_share : float
        Fraction converging with that filter (``share`` when no filter).
    plants : int
        Number of plants.
    rejected : int
        Unstable draws rejected while drawing them.
    failed : tuple of int
        Plants whose analysis failed (an SVD that did not converge): left out of the
        share.
    """

    share: float
    worst_plant: int
    worst_spectral_radius: float
    learning_filter: Any
    filtered_share: float
    plants: int
    rejected: int
    failed: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Returns
        -------
        dict of str to Any
            Every attribute, the filter as its own dict.
        """
        lf = self.learning_filter
        return {
            "plants": self.plants,
            "rejected_unstable_draws": self.rejected,
            "share_converging": self.share,
            "worst_plant": self.worst_plant,
            "worst_spectral_radius": _finite(self.worst_spectral_radius),
            "learning_filter": None if lf is None else lf.to_dict(),
            "share_converging_with_filter": self.filtered_share,
            "analysis_failed": list(self.failed),
        }


def assess_uncertainty(
    design: Any, plants: PlantSet, reference: Any, disturbances: Any = None, *, cutoffs: Any = None
) -> UncertaintyReport:
    """The share of plausible plants for which a design converges, and a filter for all.

    Runs :func:`~cascade_ilc.analysis.robustness` on each plant of ``plants``; when some plant does
    not converge and ``design`` is Solution 2, :func:`~cascade_ilc.analysis.choose_filter`
    looks for a learning filter making every one converge.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design (usually on the identified model).
    plants : PlantSet
        From :func:`plausible_plants`.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    cutoffs : array_like, optional
        Cut-offs :func:`~cascade_ilc.analysis.choose_filter` tries (its default grid of
        20 when omitted; every one costs an analysis of every plant).

    Returns
    -------
    UncertaintyReport
        The share, the worst plant and the filter.
    """
    from ..analysis import choose_filter, robustness
    from ..design import CascadeDesign

    if not isinstance(plants, PlantSet):
        raise IdentificationError(f"plants must be a PlantSet, got {type(plants).__name__}")
    verdicts, failed = [], []
    for i, plant in enumerate(plants):
        try:
            rob = robustness(design, [plant], reference, disturbances, transient=False)
            verdicts.append((i, rob.verdicts[0]))
        except np.linalg.LinAlgError:  # the analysis's SVD did not converge on this plant
            failed.append(i)
    if not verdicts:
        raise IdentificationError("the analysis failed on every plausible plant")
    ok = [v.kind == "converges" for _, v in verdicts]
    share = float(np.mean(ok))
    radius = [v.spectral_radius for _, v in verdicts]
    j = int(np.nanargmax(radius))
    lf, fshare = None, share
    if not all(ok) and isinstance(design, CascadeDesign):
        kept = [plants[i] for i, _ in verdicts]
        try:
            choice = choose_filter(design, kept, reference, disturbances, cutoffs=cutoffs)
        except np.linalg.LinAlgError:
            choice = None
        if choice is not None and choice.learning_filter is not None:
            lf = choice.learning_filter
            fr = robustness(choice.design, kept, reference, disturbances, transient=False)
            fshare = float(np.mean([v.kind == "converges" for v in fr.verdicts]))
    return UncertaintyReport(
        share=share,
        worst_plant=verdicts[j][0],
        worst_spectral_radius=float(radius[j]),
        learning_filter=lf,
        filtered_share=fshare,
        plants=len(plants),
        rejected=plants.rejected,
        failed=tuple(failed),
    )
