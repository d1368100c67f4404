"""Closed-loop batch simulation: a controller against a true process, batch after batch.

The true process is any object with the step interface of :class:`BatchPlant`; a
:class:`CascadePlant` simulates a CARMA cascade of any orders, which may differ from
the design model. Disturbances are equation errors, ``A0 y0 = B0 y1 + d0`` and
``A1 y1 = B1 u + d1`` (docs/conventions.md, "Disturbances"), given per batch and sample.

The package's modules: :mod:`._plants` (the step interface and the plants),
:mod:`._signals` (disturbance specifications and realized disturbances),
:mod:`._results` (what a run returns) and :mod:`._simulate` (the driver).
"""

from ._plants import DIVERGENCE_LIMIT as DIVERGENCE_LIMIT
from ._plants import (
    BatchPlant,
    CascadePlant,
    FaultyPlant,
    SaturatingPlant,
)
from ._results import EnsembleResult, SimulationResult
from ._results import batch_indices as batch_indices
from ._signals import Disturbances, SignalSpec
from ._simulate import _Run as _Run  # the engine's step-by-step batches
from ._simulate import simulate, simulate_ensemble

__all__ = [
    "BatchPlant",
    "CascadePlant",
    "Disturbances",
    "EnsembleResult",
    "FaultyPlant",
    "SaturatingPlant",
    "SignalSpec",
    "SimulationResult",
    "simulate",
    "simulate_ensemble",
]
