"""The time direction: poles of the within-batch closed loop."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._arrays import frozen, one_blas_thread
from ..design import BaselineDesign, CascadeDesign
from ..models import Cascade
from ._terms import _check_plant, _frozen_complex, _law_terms, _plant_terms, _PlantTerms

__all__ = ["TIME_TOL", "TimeDirection", "time_direction"]


#: |pole| within this distance of 1 is on the unit circle (marginal in time).
TIME_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class TimeDirection:
    """The within-batch closed loop: linear and time-invariant in ``t``.

    Attributes
    ----------
    characteristic : numpy.ndarray
        ``χ`` by lag: ``(1 - q^-1)(1 - U) Π A_i - sum_i Y_i Π_{j<i} A_j Π_{j>=i} B_j``,
        with the law's ``U``, ``Y_i`` and the true plant's ``A_j``, ``B_j``.
    poles : numpy.ndarray
        Roots of ``z^n χ(1/z)`` (poles at the origin left out), by decreasing modulus.
    radius : float
        Largest ``|pole|``.
    stable : bool
        Every pole strictly inside the unit circle.
    growth : float
        ``radius^T``: how much a within-batch mode can grow over one batch.
    """

    characteristic: np.ndarray
    poles: np.ndarray
    radius: float
    stable: bool
    growth: float


def _time(pt: _PlantTerms, T: int) -> TimeDirection:
    char = np.trim_zeros(pt.char, "b")
    poles = np.roots(char) if char.size > 1 else np.zeros(0, complex)
    poles = poles[np.argsort(-np.abs(poles), kind="stable")]
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    with np.errstate(over="ignore"):
        growth = float(min(np.float64(radius) ** T, np.inf))  # a Python float raises
    return TimeDirection(
        characteristic=frozen(pt.char),
        poles=_frozen_complex(poles),
        radius=radius,
        stable=radius < 1.0 - TIME_TOL,
        growth=growth,
    )


@one_blas_thread
def time_direction(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    *,
    observed: Sequence[int] | None = None,
) -> TimeDirection:
    """Poles of the within-batch closed loop of a design on a true plant.

    Within a batch the law feeds back ``Δk y_i`` and past moves through the integrator
    ``u(t,k) = u(t-1,k) + ... + ΔkΔt u`` (34): a linear time-invariant loop whose
    characteristic polynomial is ``χ``. A pole outside the unit circle makes every
    batch grow like ``|pole|^t`` whatever was learned: Solution 1 on the paper's plant
    has a real pole near 1.21, so the first batch already reaches ``1.21^200 ≈ 1e16``.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The true plant.
    observed : sequence of int, optional
        Plant stage each design stage reads (for a design with fewer stages).

    Returns
    -------
    TimeDirection
        Poles and stability.
    """
    plant = _check_plant(plant)
    law = _law_terms(design, observed, len(plant.stages))
    return _time(_plant_terms(law, plant), 1)
