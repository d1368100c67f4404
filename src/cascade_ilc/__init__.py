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

from .analysis import (
    Analysis,
    BatchDirection,
    FilterChoice,
    LearningGain,
    LiftedMap,
    Robustness,
    TimeDirection,
    TuningMap,
    Verdict,
    analyze,
    analyze_scenario,
    choose_filter,
    largest_perturbation,
    learning_gain,
    lifted_map,
    robustness,
    time_direction,
    tuning_map,
    uncertainty_set,
    verdict,
)
from .campaign import CampaignStatus, batch_disturbances, resume_campaign, run_campaign
from .constraints import Bounds, Constraints, ConstraintStatus
from .controllers import (
    BaselineController,
    BatchController,
    BatchRecord,
    IntegratedController,
    LearningState,
    LoopController,
    ThreeLoopController,
)
from .design import BaselineDesign, CascadeDesign, Weights, design_baseline, design_cascade
from .engine import (
    CampaignResult,
    DisturbanceDraw,
    FastController,
    FastEnsembleResult,
    SaeSummary,
    compiled_available,
    perturbed_plants,
    sae_summary,
    simulate_fast,
    simulate_fast_ensemble,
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
from .sweep import Sweep, load_sweep, run_sweep

__version__ = "0.1.0"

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
    "CampaignResult",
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
    "FastController",
    "FastEnsembleResult",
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
    "ThreeLoopController",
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
    "simulate_fast",
    "simulate_fast_ensemble",
    "time_direction",
    "tuning_map",
    "uncertainty_set",
    "verdict",
]
