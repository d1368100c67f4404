"""The analysis of one design on one true plant: time, batch and frequency directions, verdict."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import one_blas_thread
from ..design import BaselineDesign, CascadeDesign
from ..learning_filter import LearningFilter
from ..models import Cascade
from ._batch import BatchDirection, _batch
from ._frequency import LearningGain, _freq
from ._lifted import _build, _prepare
from ._terms import _count, _LawTerms, _repeatable
from ._time import TimeDirection, _time
from ._verdict import Verdict, _decide, _json

__all__ = ["Analysis", "analyze", "analyze_scenario", "verdict"]


@dataclass(frozen=True, eq=False)
class Analysis:
    """2D stability and convergence analysis of one design on one true plant.

    Attributes
    ----------
    T : int
        Last sample index.
    filter_on : str
        Where the learning filter acts (:data:`FILTER_PLACEMENTS`).
    learning_filter : LearningFilter or None
        The design's learning filter.
    time : TimeDirection
        Within-batch poles.
    batch : BatchDirection
        Batch-to-batch figures.
    frequency : LearningGain
        Long-batch learning gain versus frequency.
    verdict : Verdict
        The answer.
    """

    T: int
    filter_on: str
    learning_filter: LearningFilter | None
    time: TimeDirection
    batch: BatchDirection
    frequency: LearningGain
    verdict: Verdict

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (complex numbers as ``[re, im]``, non-finite as ``None``).

        Returns
        -------
        dict of str to Any
            The verdict, and the time, batch and frequency figures.
        """
        b, t, f = self.batch, self.time, self.frequency

        def cx(z: np.ndarray) -> list[list[float]]:
            return [[_json(float(v.real)), _json(float(v.imag))] for v in np.asarray(z)]

        def fl(a: Any) -> Any:
            return None if a is None else [_json(float(v)) for v in np.asarray(a)]

        return {
            "verdict": self.verdict.to_dict(),
            "T": self.T,
            "learning_filter": None
            if self.learning_filter is None
            else ({**self.learning_filter.to_dict(), "filter_on": self.filter_on}),
            "time": {
                "poles": cx(t.poles),
                "radius": _json(t.radius),
                "stable": t.stable,
                "growth_over_batch": _json(t.growth),
                "characteristic": fl(t.characteristic),
            },
            "batch": {
                "spectral_radius": _json(b.spectral_radius),
                "spectral_radius_error": _json(b.spectral_radius_error),
                "eigenvalues": cx(b.eigenvalues[:20]),
                "norm": _json(b.norm),
                "transient_growth": _json(b.transient_growth),
                "peak_batch": b.peak_batch,
                "norm_growth": _json(b.norm_growth),
                "norms": fl(b.norms),
                "invisible_inputs": list(b.invisible_inputs),
                "invisible_eigenvalues": cx(b.invisible_eigenvalues),
                "unlearned_samples": list(b.unlearned),
                "uncontrollable_samples": list(b.uncontrollable),
                "input_drift": _json(b.input_drift),
                "predicted_sae": fl(b.predicted_sae),
                "sae_limit": _json(b.sae_limit) if b.sae_limit is not None else None,
                "error_limit": fl(b.error_limit),
            },
            "frequency": {
                "peak": _json(f.peak),
                "peak_frequency": _json(f.peak_frequency),
                "growing_bands": [list(band) for band in f.growing],
            },
        }


def _analyze(
    law: _LawTerms,
    plant: Cascade,
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
    points: int = 1025,
    beyond: bool = True,
) -> Analysis:
    """:func:`analyze` on checked arguments; ``beyond=False``: the decision only (long_run)."""
    T = ref.size - 1
    b = _build(law, plant, T, filter_on)
    time = _time(b.plant, T)
    d = _repeatable(d, plant, T)
    batch = _batch(b, ref, d, batches, transient, plant, time.stable, beyond)
    freq = _freq(law, b.plant, filter_on, points)
    return Analysis(
        T=T,
        filter_on=filter_on,
        learning_filter=law.learning_filter,
        time=time,
        batch=batch,
        frequency=freq,
        verdict=_decide(time, batch, freq, batches),
    )


@one_blas_thread
def analyze(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 100,
    transient: bool = True,
) -> Analysis:
    """Analyse a design on a true plant: time direction, batch direction, frequencies.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        Solution 2 (with its learning filter, if any) or Solution 1.
    plant : Cascade
        The true plant (any orders, ``S >= 2`` stages).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        The repeatable equation errors, ``(S, T + 1)`` (the same in every batch), or one
        :class:`SignalSpec` per stage (its offset, sinusoids and one-row values; the
        noise and per-batch tables are not repeatable and are left out). Zero by default.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts (:data:`FILTER_PLACEMENTS`); ``"record"`` is what
        the controllers do.
    batches : int, optional
        ``K``: the transient ``max_k ||Φ^k||`` and the predicted SAE cover ``k = 1..K``.
    transient : bool, optional
        Compute the norms (the most expensive part, ``O(K T³)``); without them only the
        eigenvalues, the predicted SAE and the limit.

    Returns
    -------
    Analysis
        The figures and the verdict.
    """
    law, plant, ref = _prepare(design, plant, reference, observed)
    return _analyze(
        law, plant, ref, disturbances, filter_on, _count("batches", batches, 1), bool(transient)
    )


def verdict(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 100,
) -> Verdict:
    """Decide whether the learning converges, diverges in time or across batches.

    Decided in that order (docs/analysis.md): a within-batch pole outside the unit
    circle makes it diverge in time; one on it, or a spectral radius within rounding of
    1, is marginal; otherwise the spectral radius of ``Φ`` on its learning part decides.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The true plant.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors (see :func:`analyze`).
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts.
    batches : int, optional
        ``K`` of the transient growth.

    Returns
    -------
    Verdict
        With the figures behind it.
    """
    return analyze(
        design,
        plant,
        reference,
        disturbances,
        observed=observed,
        filter_on=filter_on,
        batches=batches,
    ).verdict


@one_blas_thread
def analyze_scenario(
    scenario: Any, solution: str, *, batches: int = 100, transient: bool = True
) -> Analysis:
    """Analyse one solution of a :class:`~cascade_ilc.scenarios.Scenario`.

    Its design (with the scenario's learning filter for Solution 2), true plant,
    reference and the repeatable part of its disturbances.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    solution : str
        A key of :data:`cascade_ilc.scenarios.SOLUTIONS`.
    batches : int, optional
        ``K`` of the transient growth and the predicted SAE.
    transient : bool, optional
        Compute the norms.

    Returns
    -------
    Analysis
        The analysis.
    """
    from ..scenarios import make_design

    design = make_design(scenario, solution)
    observed = (0, scenario.stages - 1) if solution == "solution2-two-stage" else None
    return analyze(
        design,
        scenario.plant,
        scenario.reference,
        scenario.disturbances,
        observed=observed,
        batches=batches,
        transient=transient,
    )
