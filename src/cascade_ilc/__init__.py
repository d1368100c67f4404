"""cascade-ilc: cascade 2D model predictive iterative learning control for batch processes.

Implements "A New Design Method of a Cascade Iterative Learning Control (ILC) for the
Batch/Repetitive Processes": CARMA models (:mod:`~cascade_ilc.models`), the banded
predictors (:mod:`~cascade_ilc.prediction`), the integrated design and the
non-cascade baseline (:mod:`~cascade_ilc.design`), step-by-step controllers
(:mod:`~cascade_ilc.controllers`), batch simulation (:mod:`~cascade_ilc.simulation`),
its compiled engine for CARMA plants and ensembles (:mod:`~cascade_ilc.engine`),
performance indices (:mod:`~cascade_ilc.metrics`) and scenarios
(:mod:`~cascade_ilc.scenarios`); the 2D stability and convergence analysis
(:mod:`~cascade_ilc.analysis`) and the learning filter (:mod:`~cascade_ilc.learning_filter`).
"""

from __future__ import annotations

import importlib
from typing import Any

from .campaign import CampaignStatus, batch_disturbances, resume_campaign, run_campaign
from .constraints import Bounds, Constraints, ConstraintStatus
from .controllers import (
    BaselineController,
    BatchController,
    BatchRecord,
    IntegratedController,
    LearningState,
    LoopController,
)
from .design import BaselineDesign, CascadeDesign, Weights, design_baseline, design_cascade
from .engine import (
    DisturbanceDraw,
    SaeSummary,
    compiled_available,
    perturbed_plants,
    sae_summary,
)
from .exceptions import (
    CallOrderError,
    CascadeILCError,
    DesignError,
    ModelError,
    PlottingError,
    ScenarioError,
    SimulationError,
    StoreError,
    SweepError,
)
from .faults import BatchAborted, FaultPolicy
from .identification import (
    BatchData,
    Identification,
    IdentificationError,
    PlantSet,
    identify,
    plausible_plants,
    read_batches,
)
from .law import CollapsedLaw
from .learning_filter import LearningFilter
from .metrics import iae, rmse, sae
from .models import Cascade, SubProcess
from .scenarios import Scenario, load_scenario, make_controller, paper_scenario, run_scenario
from .simulation import (
    BatchPlant,
    CascadePlant,
    Disturbances,
    EnsembleResult,
    FaultyPlant,
    SaturatingPlant,
    SignalSpec,
    SimulationResult,
    simulate,
    simulate_ensemble,
)
from .store import LearningStore
from .supervisor import Supervisor, SupervisorSettings

__version__ = "0.1.0"

#: Loaded on first use (PEP 562): the analysis pulls in scipy.linalg, which importing the
#: package does not pay for (issue 10, tests/test_imports.py).
_LAZY = {
    **dict.fromkeys(
        (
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
        ),
        "analysis",
    ),
    **dict.fromkeys(("Sweep", "SweepRun", "load_sweep", "run_sweep"), "sweep"),
}


def __getattr__(name: str) -> Any:
    """The names of :data:`_LAZY` (and those modules), imported when first asked for."""
    module = _LAZY.get(name, name if name in _LAZY.values() else None)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = importlib.import_module(f".{module}", __name__)
    return value if name == module else getattr(value, name)


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = [
    "Analysis",
    "BaselineController",
    "BaselineDesign",
    "BatchAborted",
    "BatchController",
    "BatchData",
    "BatchDirection",
    "BatchPlant",
    "BatchRecord",
    "Bounds",
    "CallOrderError",
    "CampaignStatus",
    "Cascade",
    "CascadeDesign",
    "CascadeILCError",
    "CascadePlant",
    "CollapsedLaw",
    "ConstraintStatus",
    "Constraints",
    "DesignError",
    "DisturbanceDraw",
    "Disturbances",
    "EnsembleResult",
    "FaultPolicy",
    "FaultyPlant",
    "FilterChoice",
    "Identification",
    "IdentificationError",
    "IntegratedController",
    "LearningFilter",
    "LearningGain",
    "LearningState",
    "LearningStore",
    "LiftedMap",
    "LoopController",
    "ModelError",
    "PlantSet",
    "PlottingError",
    "Robustness",
    "SaeSummary",
    "SaturatingPlant",
    "Scenario",
    "ScenarioError",
    "SignalSpec",
    "SimulationError",
    "SimulationResult",
    "StoreError",
    "SubProcess",
    "Supervisor",
    "SupervisorSettings",
    "Sweep",
    "SweepError",
    "SweepRun",
    "TimeDirection",
    "TuningMap",
    "Verdict",
    "Weights",
    "__version__",
    "analyze",
    "analyze_scenario",
    "batch_disturbances",
    "choose_filter",
    "compiled_available",
    "design_baseline",
    "design_cascade",
    "iae",
    "identify",
    "largest_perturbation",
    "learning_gain",
    "lifted_map",
    "load_scenario",
    "load_sweep",
    "make_controller",
    "paper_scenario",
    "perturbed_plants",
    "plausible_plants",
    "read_batches",
    "resume_campaign",
    "rmse",
    "robustness",
    "run_campaign",
    "run_scenario",
    "run_sweep",
    "sae",
    "sae_summary",
    "simulate",
    "simulate_ensemble",
    "time_direction",
    "tuning_map",
    "uncertainty_set",
    "verdict",
]
