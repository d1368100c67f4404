"""The frequency view: the long-batch learning gain ``G(ω)``."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._arrays import frozen, one_blas_thread
from ..design import BaselineDesign, CascadeDesign
from ..exceptions import DesignError
from ..models import Cascade
from ._terms import (
    _check_plant,
    _frozen_complex,
    _law_terms,
    _LawTerms,
    _placement,
    _plant_terms,
    _PlantTerms,
)

__all__ = ["LearningGain", "learning_gain"]


@dataclass(frozen=True, eq=False)
class LearningGain:
    """Batch-to-batch gain of each frequency for long batches (the symbol of ``Φ``).

    Away from the ends of a long batch every matrix above is Toeplitz, and a sinusoid of
    frequency ``ω`` in the error is multiplied each batch by ``G(ω)`` (with the filter's
    gain ``H``: ``H(ω) L(ω)``, ``L = 1 - P_0 E / D``, ``D`` the within-batch loop).
    Frequencies with ``|G| > 1`` grow from batch to batch: a long enough batch diverges
    there, whatever the finite-``T`` eigenvalues say for short ones.

    Attributes
    ----------
    omega : numpy.ndarray
        Frequencies in ``[0, π]``, radians per sample.
    response : numpy.ndarray
        ``G(e^{jω})`` (complex).
    magnitude : numpy.ndarray
        ``|G|``.
    peak : float
        ``max |G|``.
    peak_frequency : float
        Where it is reached.
    growing : tuple of tuple of float
        The bands ``(ω_lo, ω_hi)`` where ``|G| > 1``.
    """

    omega: np.ndarray
    response: np.ndarray
    magnitude: np.ndarray
    peak: float
    peak_frequency: float
    growing: tuple[tuple[float, float], ...]


def _freq(law: _LawTerms, pt: _PlantTerms, filter_on: str, points: int) -> LearningGain:
    w = np.linspace(0.0, np.pi, points)
    zi = np.exp(-1j * w)  # q^-1 on the unit circle

    def ev(p: np.ndarray) -> np.ndarray:
        return np.polyval(p[::-1], zi)

    with np.errstate(all="ignore"):
        P = [ev(n) / ev(d) for n, d in zip(pt.num, pt.den, strict=True)]
        E = sum(c * np.exp(1j * w * (j + 1)) for j, c in enumerate(law.E0))
        dt = (1 - zi) * (1 - ev(law.U))
        fb = sum(ev(poly) * P[row] for row, poly in law.Y)
        D = dt - fb
        filt_u, filt_y, filt_e = _placement(law, filter_on)
        H = law.learning_filter.gain(w) if law.learning_filter is not None else np.ones_like(w)
        qu, qe = (H if filt_u else 1.0), (H if filt_e else 1.0)
        qfb = sum(ev(poly) * P[row] * (H if filt_y else 1.0) for row, poly in law.Y)
        G = (dt * qu - qfb - E * qe * P[0]) / D
    mag = np.abs(G)
    mag = np.where(np.isfinite(mag), mag, np.inf)
    i = int(np.argmax(mag))
    return LearningGain(
        omega=frozen(w),
        response=_frozen_complex(G),
        magnitude=frozen(mag),
        peak=float(mag[i]),
        peak_frequency=float(w[i]),
        growing=_bands(w, mag > 1.0),
    )


def _bands(w: np.ndarray, mask: np.ndarray) -> tuple[tuple[float, float], ...]:
    out = []
    for key, group in itertools.groupby(range(w.size), key=lambda j: bool(mask[j])):
        idx = list(group)
        if key:
            out.append((float(w[idx[0]]), float(w[idx[-1]])))
    return tuple(out)


@one_blas_thread
def learning_gain(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    points: int = 1025,
) -> LearningGain:
    """The long-batch learning gain versus frequency: which frequencies grow.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design (with its learning filter, if any).
    plant : Cascade
        The true plant.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the filter acts, one of :data:`FILTER_PLACEMENTS`.
    points : int, optional
        Number of frequencies in ``[0, π]``.

    Returns
    -------
    LearningGain
        ``G(ω)`` and the bands where ``|G| > 1``.
    """
    plant = _check_plant(plant)
    law = _law_terms(design, observed, len(plant.stages))
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < 2:
        raise DesignError(f"points must be an integer >= 2, got {points!r}")
    return _freq(law, _plant_terms(law, plant), filter_on, int(points))
