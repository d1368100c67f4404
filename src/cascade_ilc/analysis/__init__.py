"""Will it converge? The closed loop as a 2D system, within a batch and across batches.

Once designed, both solutions are linear laws over known regressors
(:class:`~cascade_ilc.law.CollapsedLaw`). Against a linear true plant (a
:class:`~cascade_ilc.models.Cascade` of any orders, which may differ from the model),
one batch of the closed loop is then an affine map of the previous batch's signals::

    X_k = Φ X_{k-1} + c_k,    X = [y_0(0..T), ..., y_{S-1}(0..T), u(0..T)]

(the controller's whole memory: :class:`~cascade_ilc.controllers.BatchRecord`). In
lifted form, with lower-triangular Toeplitz matrices ``P_i`` (the true plant from ``u`` to
``y_i``), ``Y_i`` and ``U`` (the law's feedback on ``Δk y_i`` and on past moves), ``D_t``
(``1 - q^-1``) and the banded matrix ``E`` that reads the previous error over the horizon
(held beyond ``T``), the law (33)/(34) reads::

    Λ u_k = (I - U) D_t ũ_{k-1} - sum_i Y_i ỹ_{i,k-1} + E (y_r - ỹ_{0,k-1}) + sum_i Y_i y^d_i
    Λ = (I - U) D_t - sum_i Y_i P_i                    (the within-batch loop, LTI in t)

where ``ỹ``, ``ũ`` are the stored signals after the learning filter ``Q`` (identity
without one) and ``y^d`` the plant's response to this batch's disturbances. Hence
``Φ = Γ Ψ`` with ``Γ = [P_0; ...; P_{S-1}; I]`` (the plant) and ``Ψ`` (the law). Without a
filter the input map is ``Φ_u = Ψ Γ = I - Λ^-1 E P_0`` and the error obeys
``e_k = (I - P_0 Λ^-1 E) e_{k-1}`` for repeatable disturbances: the classic ILC form
with the learning operator ``Λ^-1 E``. docs/analysis.md has the derivation, the
meaning of every figure and how the verdict is decided.

- Time direction (:func:`time_direction`): the roots of the characteristic polynomial
  of ``Λ`` (times the plant's ``A``).
- Batch direction (:func:`analyze`): the spectrum and norms of ``Φ`` on the part of the
  state that reaches the measured error and that the law learns from, the modes that do
  not (reported apart), the exact transient ``max_k ||Φ^k||``, the predicted SAE of every
  batch and its limit, and the long-batch learning gain (:func:`learning_gain`).
- :func:`verdict`, :func:`robustness`, :func:`largest_perturbation`,
  :func:`choose_filter` and :func:`tuning_map` build on them.

One concept per module, every public name importable from here:

- ``_terms``: the law and the true plant as polynomials by lag (plant-independent law terms,
  the characteristic ``χ``, the causal filters, the horizon matrix ``E``).
- ``_lifted``: :class:`LiftedMap` and :func:`lifted_map` (``Φ = Γ Ψ``).
- ``_time``: :class:`TimeDirection` and :func:`time_direction`.
- ``_frequency``: :class:`LearningGain` and :func:`learning_gain`.
- ``_spectra``: eigenvalues with an error estimate, norms of powers, the SVD with fallbacks.
- ``_batch``: :class:`BatchDirection` (spectrum, limit, invisible and unlearned modes).
- ``_verdict``: :class:`Verdict` and how it is decided (:data:`VERDICTS`).
- ``_analysis``: :class:`Analysis`, :func:`analyze`, :func:`verdict`, :func:`analyze_scenario`.
- ``_robustness``: :func:`uncertainty_set`, :class:`Robustness`, :func:`robustness`,
  :func:`largest_perturbation`.
- ``_filter_choice``: :class:`FilterChoice` and :func:`choose_filter`.
- ``_tuning_map``: :class:`TuningMap` and :func:`tuning_map`.
"""

from __future__ import annotations

from ._analysis import Analysis, analyze, analyze_scenario, verdict
from ._batch import BatchDirection
from ._filter_choice import FilterChoice, choose_filter
from ._frequency import LearningGain, learning_gain
from ._lifted import LiftedMap, lifted_map
from ._robustness import Robustness, largest_perturbation, robustness, uncertainty_set
from ._terms import FILTER_PLACEMENTS
from ._time import TimeDirection, time_direction
from ._tuning_map import TuningMap, tuning_map
from ._verdict import VERDICTS, Verdict

__all__ = [
    "FILTER_PLACEMENTS",
    "VERDICTS",
    "Analysis",
    "BatchDirection",
    "FilterChoice",
    "LearningGain",
    "LiftedMap",
    "Robustness",
    "TimeDirection",
    "TuningMap",
    "Verdict",
    "analyze",
    "analyze_scenario",
    "choose_filter",
    "largest_perturbation",
    "learning_gain",
    "lifted_map",
    "robustness",
    "time_direction",
    "tuning_map",
    "uncertainty_set",
    "verdict",
]
