"""Scenarios: a true process, a design model, settings, a reference and disturbances.

The paper's numerical illustration (section 5) is :func:`paper_scenario`. Users write
their own as TOML files, read by :func:`load_scenario`; ``examples/paper.toml`` is the
paper's scenario in that format. The format (every key is checked; unknown keys are
errors)::

    name = "my process"          # optional
    description = "..."          # optional
    notes = ["..."]              # optional, printed with the results
    T = 200                      # last sample index, batches have T + 1 samples
    batches = 20                 # K
    seed = 0                     # seed of the non-repeatable noise
    solutions = ["solution1", "solution2"]   # also "solution2-loops", "solution2-two-stage"

    [[plant.stages]]             # the true process, outermost stage first (2 or more)
    name = "cavity pressure"     # optional
    A = [1, -1.607, 0.6086]      # coefficients by lag, monic
    B = [0, 1.239, -0.9282]      # outer stages strictly proper
    [[plant.stages]]
    A = [1, -0.85]
    B = [1]

    [[model.stages]]             # the design model, same layout and number of stages
    ...

    [design]                     # Solution 2, Table 1 (every key required)
    N = 5
    M = 2
    alpha = 1                    # a number, or a list of N numbers
    beta = 10                    # a number, or a list of N numbers; for S > 2 stages
                                 # also one row per stage below the outermost:
                                 # [[10], [5]] or [[N numbers], [N numbers]]
    gamma = 100                  # a number, or a list of M numbers
    learning_filter = { cutoff = 1.0, order = 2 }   # optional: Solution 2's learning filter
                                 # (docs/analysis.md), cut-off in rad/sample

    [baseline]                   # optional: Solution 1's N, M, alpha, gamma
                                 # (each defaults to [design]'s)

    [reference]                  # either values = [T + 1 numbers], or
    initial = 200                # a start value, then steps and ramps (which must not overlap)
    steps = [{ at = 100, value = 300 }]
    ramps = [{ start = 150, stop = 180, to = 250 }]

    [disturbance.d0]             # equation error of the outer stage
    offset = 0
    sinusoids = [{ amplitude = 5, frequency = 0.05, phase = 0 }]
    noise = 0                    # amplitude of non-repeatable noise
    noise_kind = "uniform"       # or "gaussian"
    # values = [T + 1 numbers], or [[T + 1 numbers], ...] one row per batch, or
    # file = "d0.csv" (also .txt, .npy; relative to the scenario file): explicit
    # samples added to the above, e.g. to replay measured disturbances
    [disturbance.d1]             # equation error of stage 1 (the inner stage of two)
    noise = 2
                                 # [disturbance.d2], ... for longer chains

    [constraints]                # optional: bounds over the horizon (docs/real_machine.md)
    horizon = 2                  # optional: samples bounded (default M, at most N)
    solver = "daqp"              # optional: a qpsolvers solver name
    u = { lower = 0, upper = 40 }        # either side optional; a number or T + 1 numbers
    rate = { lower = -5, upper = 5 }     # Δt u
    [constraints.y1]             # an intermediate variable, y1..y{S-1} (Solution 2 only:
    upper = 60                   # Solution 1 gets the u and rate bounds; the
                                 # solution2-two-stage key the bounds on y{S-1} only)

    [faults]                     # optional: bad measurements (docs/real_machine.md)
    action = "predict"           # "raise" (the default), "predict", "hold" or "abort"
    max_run = 5                  # optional: abort after more replaced samples in a row
    learn_aborted = false        # optional: learn from a batch the policy aborts
    [faults.ranges]              # optional: plausible [lower, upper] of each output
    y0 = [-50, 500]

    [machine]                    # optional: live control of a machine over OPC UA, read by
                                 # cascade_ilc.machine (docs/real_machine.md)
"""

from __future__ import annotations

import itertools
import math
import reprlib
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from ._arrays import check_size, integer, real_number
from ._files import _data_file, _read_bytes, _text
from .constraints import Bounds, Constraints
from .controllers import (
    BaselineController,
    BatchController,
    IntegratedController,
    LoopController,
    as_reference,
)
from .design import BaselineDesign, CascadeDesign, Weights, design_baseline, design_cascade
from .exceptions import CascadeILCError, ScenarioError
from .faults import FaultPolicy
from .learning_filter import LearningFilter
from .models import Cascade, SubProcess
from .simulation import Disturbances, SignalSpec, SimulationResult, simulate

__all__ = [
    "PAPER_NOTES",
    "SOLUTIONS",
    "Scenario",
    "load_scenario",
    "make_controller",
    "make_design",
    "paper_scenario",
    "run_scenario",
    "scenario_from_dict",
]

#: Solution keys and their labels.
SOLUTIONS = {
    "solution1": "Solution 1 (non-cascade 2D-GPILC)",
    "solution2": "Solution 2 (cascade 2D-MPC ILC)",
    "solution2-loops": "Solution 2, loop form (35)-(41)",
    "solution2-two-stage": "Solution 2, two-stage design (y0, innermost)",
}

#: What the paper does not give, and what this project uses instead (docs/conventions.md).
PAPER_NOTES = (
    "The paper gives neither T nor the reference y_r. This scenario uses T = 200 and "
    "y_r(t) = 200 for t < 100, 300 from t = 100 on (the step profile of this research "
    "group's injection molding studies), as fixed in docs/conventions.md.",
    "The noise n(t, k) of (45) is drawn from a seeded generator: numbers depend on the seed.",
)


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything needed to run the solutions on one process.

    Attributes
    ----------
    name, description : str
        Labels.
    plant, model : Cascade
        True process and design model.
    design : Weights
        Horizons and weights of Solution 2 (Table 1).
    baseline : Weights
        Horizons and weights of Solution 1 (``beta`` unused).
    reference : numpy.ndarray
        ``y_r(0..T)``.
    disturbances : tuple of SignalSpec
        Disturbances (equation errors) of every stage of the plant, outermost first
        (``d0``, ``d1``, ...).
    batches : int
        Number of batches ``K``.
    seed : int
        Seed of the non-repeatable noise.
    solutions : tuple of str
        Keys of :data:`SOLUTIONS` to run.
    notes : tuple of str
        Assumptions worth printing with the results.
    constraints : Constraints or None
        Bounds for the controllers (``None``: unconstrained).
    faults : FaultPolicy or None
        Bad-measurement policy of the controllers (``None``: a bad value raises).
    learning_filter : LearningFilter or None
        Solution 2's optional learning filter (``[design] learning_filter``); ``None`` for the
        paper's law.
    supervisor : SupervisorSettings or None
        The ``[supervisor]`` table (:mod:`cascade_ilc.supervisor`): watches every batch of
        ``run`` (step by step) and of campaigns; ``None``: not supervised.
    """

    name: str
    plant: Cascade
    model: Cascade
    design: Weights
    baseline: Weights
    reference: np.ndarray
    disturbances: tuple[SignalSpec, ...]
    batches: int
    seed: int
    solutions: tuple[str, ...] = ("solution1", "solution2")
    description: str = ""
    notes: tuple[str, ...] = ()
    constraints: Constraints | None = None
    faults: FaultPolicy | None = None
    learning_filter: LearningFilter | None = None
    supervisor: Any = None

    def __post_init__(self) -> None:
        for name in ("name", "description"):
            if not isinstance(getattr(self, name), str):
                raise ScenarioError(
                    f"{name} must be a string, got {type(getattr(self, name)).__name__}"
                )
        kinds = {"plant": Cascade, "model": Cascade, "design": Weights, "baseline": Weights}
        for name, kind in kinds.items():
            if not isinstance(getattr(self, name), kind):
                raise ScenarioError(
                    f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}"
                )
        S = len(self.plant.stages)
        if len(self.model.stages) != S:
            raise ScenarioError(
                f"model has {len(self.model.stages)} stages, the plant {S}: the controller "
                "measures every stage's output, so they must match"
            )
        dist = tuple(self.disturbances) if isinstance(self.disturbances, tuple | list) else ()
        if len(dist) != S or not all(isinstance(d, SignalSpec) for d in dist):
            raise ScenarioError(
                f"disturbances must be {S} SignalSpec (one per stage), got {self.disturbances!r}"
            )
        object.__setattr__(self, "disturbances", dist)
        _wrap("design", lambda: self.design.betas(S - 1))
        object.__setattr__(
            self, "reference", _wrap("reference", lambda: as_reference(self.reference))
        )
        object.__setattr__(
            self, "batches", integer("batches", self.batches, ScenarioError, minimum=1)
        )
        object.__setattr__(self, "seed", integer("seed", self.seed, ScenarioError, minimum=0))
        given = self.solutions
        is_seq = isinstance(given, tuple | list) and all(isinstance(s, str) for s in given)
        solutions = tuple(given) if is_seq else ()
        unknown = [s for s in solutions if s not in SOLUTIONS]
        if not solutions or unknown or len(set(solutions)) != len(solutions):
            raise ScenarioError(
                f"solutions must be distinct keys among {', '.join(map(repr, SOLUTIONS))}, "
                f"got {self.solutions!r}"
            )
        if "solution2-two-stage" in solutions and S == 2:
            raise ScenarioError(
                "solution2-two-stage drops the intermediate measurements of a chain of 3 or "
                "more stages; this process has 2 (use solution2)"
            )
        object.__setattr__(self, "solutions", solutions)
        notes = self.notes
        if not isinstance(notes, tuple | list) or not all(isinstance(n, str) for n in notes):
            raise ScenarioError(f"notes must be a sequence of strings, got {notes!r}")
        object.__setattr__(self, "notes", tuple(notes))
        for name, kind in (("constraints", Constraints), ("faults", FaultPolicy)):
            value = getattr(self, name)
            if value is not None and not isinstance(value, kind):
                raise ScenarioError(
                    f"{name} must be a {kind.__name__} or None, got {type(value).__name__}"
                )
        if self.learning_filter is not None and not isinstance(
            self.learning_filter, LearningFilter
        ):
            raise ScenarioError(
                "learning_filter must be a LearningFilter or None, "
                f"got {type(self.learning_filter).__name__}"
            )

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.reference.size - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.plant.stages)

    @property
    def d0(self) -> SignalSpec:
        """Disturbance of the outermost stage."""
        return self.disturbances[0]

    @property
    def d1(self) -> SignalSpec:
        """Disturbance of stage 1."""
        return self.disturbances[1]

    def to_dict(self) -> dict[str, Any]:
        """The scenario in the layout of the TOML format (plain lists and numbers).

        Returns
        -------
        dict of str to Any
            Every setting, with the reference as explicit ``values`` and the
            disturbances as their specifications (not a realization);
            :func:`scenario_from_dict` rebuilds the same scenario from it.
        """

        def stages(c: Cascade) -> list[dict[str, Any]]:
            return [{"name": s.name, "A": s.A.tolist(), "B": s.B.tolist()} for s in c.stages]

        def signal(s: SignalSpec) -> dict[str, Any]:
            return {
                "offset": s.offset,
                "sinusoids": [
                    {"amplitude": a, "frequency": f, "phase": p} for a, f, p in s.sinusoids
                ],
                "noise": s.noise,
                "noise_kind": s.noise_kind,
                **({} if s.values is None else {"values": s.values.tolist()}),
            }

        w, b = self.design, self.baseline
        return {
            "name": self.name,
            "description": self.description,
            "notes": list(self.notes),
            "T": self.T,
            "batches": self.batches,
            "seed": self.seed,
            "solutions": list(self.solutions),
            "plant": {"stages": stages(self.plant)},
            "model": {"stages": stages(self.model)},
            "design": {
                "N": w.N,
                "M": w.M,
                "alpha": w.alpha.tolist(),
                "beta": w.beta.tolist(),
                "gamma": w.gamma.tolist(),
                **(
                    {"learning_filter": self.learning_filter.to_dict()}
                    if self.learning_filter is not None
                    else {}
                ),
            },
            "baseline": {"N": b.N, "M": b.M, "alpha": b.alpha.tolist(), "gamma": b.gamma.tolist()},
            "reference": {"values": self.reference.tolist()},
            "disturbance": {f"d{i}": signal(d) for i, d in enumerate(self.disturbances)},
            **_machine_dict(self.constraints, self.faults),
            **({"supervisor": self.supervisor.to_dict()} if self.supervisor is not None else {}),
        }


def _machine_dict(constraints: Constraints | None, faults: FaultPolicy | None) -> dict:
    """The ``[constraints]`` and ``[faults]`` tables of :meth:`Scenario.to_dict`."""

    def bounds(b: Bounds) -> dict[str, Any]:
        out = {}
        for side in ("lower", "upper"):
            v = getattr(b, side)
            if v.ndim or np.isfinite(v):
                out[side] = v.tolist()
        return out

    out: dict[str, Any] = {}
    if constraints is not None:
        c: dict[str, Any] = {"solver": constraints.solver}
        if constraints.horizon is not None:
            c["horizon"] = constraints.horizon
        for name in ("u", "rate"):
            if getattr(constraints, name) is not None:
                c[name] = bounds(getattr(constraints, name))
        c.update({f"y{i}": bounds(b) for i, b in constraints.outputs})
        out["constraints"] = c
    if faults is not None:
        f: dict[str, Any] = {"action": faults.action, "learn_aborted": faults.learn_aborted}
        if faults.max_run is not None:
            f["max_run"] = faults.max_run
        if faults.ranges:
            f["ranges"] = {f"y{i}": [lo, hi] for i, lo, hi in faults.ranges}
        out["faults"] = f
    return out


def paper_scenario() -> Scenario:
    """The injection-molding packing-pressure study of section 5.

    Plant (42)-(43), design models (46)-(47), disturbances (44)-(45), the settings of
    Table 1, 20 batches, and the reference of docs/conventions.md (``T = 200``,
    ``y_r = 200`` then ``300`` from ``t = 100``), which the paper does not give.

    Returns
    -------
    Scenario
        The paper's scenario with seed 0.
    """
    T = 200
    plant = Cascade.of(
        SubProcess([1, -1.607, 0.6086], [0, 1.239, -0.9282], "cavity pressure (42)"),
        SubProcess([1, -0.85], [1], "hydraulic pressure (43)"),
    )
    model = Cascade.of(
        SubProcess([1, -0.995], [0, 0, 1], "cavity pressure model (46)"),
        SubProcess([1, -0.8], [1], "hydraulic pressure model (47)"),
    )
    return Scenario(
        name="paper",
        description="Packing pressure of injection molding, section 5 of the paper",
        plant=plant,
        model=model,
        design=Weights(N=5, M=2, alpha=1.0, beta=10.0, gamma=100.0),  # Table 1
        baseline=Weights(N=5, M=2, alpha=1.0, beta=0.0, gamma=100.0),  # Table 1
        reference=as_reference(np.where(np.arange(T + 1) < 100, 200.0, 300.0)),
        disturbances=(
            SignalSpec(sinusoids=((5.0, 0.05, 0.0),)),
            SignalSpec(noise=2.0),
        ),  # (44)-(45)
        batches=20,
        seed=0,
        notes=PAPER_NOTES,
    )


def _solution_of(scenario: Any, solution: Any) -> None:
    """Refuse anything but a Scenario and one of its solution keys."""
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(solution, str) or solution not in SOLUTIONS:
        raise ScenarioError(
            f"solution must be one of {', '.join(map(repr, SOLUTIONS))}, got {solution!r}"
        )


def make_controller(scenario: Scenario, solution: str) -> BatchController:
    """A fresh step-by-step controller of one solution of a scenario.

    Parameters
    ----------
    scenario : Scenario
        Where the model, weights and reference come from.
    solution : str
        A key of :data:`SOLUTIONS`.

    Returns
    -------
    BatchController
        Solution 1, the integrated law (33), or its loop form (35)-(41).
    """
    design = make_design(scenario, solution)
    machine = {"constraints": _constraints_for(scenario, solution), "faults": scenario.faults}
    if solution == "solution1":
        return BaselineController(design, scenario.reference, stages=scenario.stages, **machine)
    if solution == "solution2-two-stage":
        return IntegratedController(
            design, scenario.reference, observed=(0, scenario.stages - 1), **machine
        )
    kind = IntegratedController if solution == "solution2" else LoopController
    return kind(design, scenario.reference, **machine)


def _constraints_for(scenario: Scenario, solution: str) -> Constraints | None:
    """The scenario's constraints that a solution can apply (see the module docstring)."""
    c = scenario.constraints
    if c is None or solution in ("solution2", "solution2-loops"):
        return c
    return c.keep_outputs(() if solution == "solution1" else (scenario.stages - 1,))


def make_design(scenario: Scenario, solution: str) -> CascadeDesign | BaselineDesign:
    """Design one solution of a scenario from its model and settings.

    Parameters
    ----------
    scenario : Scenario
        Where the model and the weights come from.
    solution : str
        A key of :data:`SOLUTIONS`.

    Returns
    -------
    CascadeDesign or BaselineDesign
        The design.
    """
    _solution_of(scenario, solution)
    if solution == "solution1":
        b = scenario.baseline
        return design_baseline(scenario.model, b.N, b.M, b.alpha, b.gamma)
    w = scenario.design
    if solution == "solution2-two-stage":
        # the chain seen through y0 and the innermost output only: the inner stages merge
        # into the outer one (48); beta keeps the innermost stage's row
        model = scenario.model.observed((0, scenario.stages - 1))
        beta = w.betas(scenario.stages - 1)[-1]
        return design_cascade(
            model, w.N, w.M, w.alpha, beta, w.gamma, learning_filter=scenario.learning_filter
        )
    return design_cascade(
        scenario.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=scenario.learning_filter
    )


def run_scenario(
    scenario: Scenario,
    *,
    batches: int | None = None,
    seed: int | None = None,
    progress: bool = False,
    engine: str = "auto",
) -> dict[str, SimulationResult]:
    """Run every solution of a scenario on the same disturbance realization.

    Every solution runs through :func:`~cascade_ilc.simulation.simulate`: Solution 1
    and the integrated Solution 2 on the compiled engine (the same results as their
    step-by-step controllers to rounding) unless ``engine="python"`` or the scenario
    constrains them; the loop form ``"solution2-loops"`` always runs its own
    step-by-step controller, which is what it is there to show.

    Parameters
    ----------
    scenario : Scenario
        What to run.
    batches : int, optional
        Overrides ``scenario.batches``.
    seed : int, optional
        Overrides ``scenario.seed``.
    progress : bool, optional
        Show progress bars (of the step-by-step runs; the compiled ones are quick).
    engine : {"auto", "compiled", "python"}, optional
        ``"auto"``: compiled when numba is available, else (with a warning) the
        step-by-step controllers; ``"python"``: the step-by-step controllers.

    Returns
    -------
    dict of str to SimulationResult
        Keyed by solution, in the scenario's order.
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    K = (
        scenario.batches
        if batches is None
        else integer("batches", batches, ScenarioError, minimum=1)
    )
    s = scenario.seed if seed is None else integer("seed", seed, ScenarioError, minimum=0)
    for i, spec in enumerate(scenario.disturbances):
        values = spec.values
        if values is not None and values.ndim == 2 and values.shape[0] < K:
            raise ScenarioError(
                f"disturbance.d{i}: the explicit values have {values.shape[0]} rows (one per "
                f"batch), fewer than the {K} batches to run: give more rows or fewer batches"
            )
    if engine not in ("auto", "compiled", "python"):
        raise ScenarioError(f"engine must be 'auto', 'compiled' or 'python', got {engine!r}")
    dist = Disturbances.draw(scenario.disturbances, K, scenario.T, s)
    results = {}
    for key in scenario.solutions:
        ctrl = make_controller(scenario, key)
        sup = None
        if scenario.supervisor is not None:
            from .supervisor import Supervisor

            sup = Supervisor(scenario.supervisor, name=key)
        results[key] = simulate(
            ctrl,
            scenario.plant,
            dist,
            label=SOLUTIONS[key],
            progress=progress,
            supervisor=sup,
            engine="auto" if key == "solution2-loops" else engine,  # the loop form: its own
        )
    return results


# -- reading scenario files -------------------------------------------------------------


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario TOML file (format in the module docstring).

    Parameters
    ----------
    path : str or pathlib.Path
        The file.

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ScenarioError
        If the file is missing, empty, not TOML, or a key is missing, unknown, or has a
        bad value; the message names the file and the key.
    """
    if isinstance(path, bool) or not isinstance(path, str | PathLike):
        raise ScenarioError(f"path must be a file name, got {path!r}")
    path = Path(path)
    text = _text(
        _read_bytes(path, "the scenario file", MAX_SCENARIO_BYTES), path, "the scenario file"
    )
    if not text.strip():
        raise ScenarioError(f"{path}: the scenario file is empty")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # its message gives the line and column only
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(
            f"{path}: arrays or tables nested too deep (at most {MAX_DEPTH} levels)"
        ) from None
    except ValueError:  # Python's limit on the digits of an integer
        raise ScenarioError(
            f"{path}: not valid TOML here: an integer of more than {sys.get_int_max_str_digits()} "
            "digits"
        ) from None
    try:
        return scenario_from_dict(data, base_dir=path.parent)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


_TOP = {
    "name", "description", "notes", "T", "batches", "seed", "solutions",
    "plant", "model", "design", "baseline", "reference", "disturbance",
    "constraints", "faults", "supervisor",
    "machine",  # read and validated by cascade_ilc.machine (docs/real_machine.md)
}  # fmt: skip


def scenario_from_dict(data: Mapping[str, Any], base_dir: str | Path | None = None) -> Scenario:
    """Build a scenario from a dictionary in the layout of the TOML format.

    Parameters
    ----------
    data : mapping
        As read from a scenario file.
    base_dir : str or pathlib.Path, optional
        Where relative ``disturbance.*.file`` paths are looked up (the scenario file's
        folder when read by :func:`load_scenario`; the working directory otherwise).

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ScenarioError
        Naming the key that is missing, unknown or bad.
    """
    _limits(data)
    table = _Table(data, "", _TOP, required={"T", "plant", "model", "design", "reference"})
    T = table.integer("T", minimum=1)
    check_size("a reference", [("T + 1", T + 1)], ScenarioError)
    if base_dir is not None and not isinstance(base_dir, str | PathLike):
        raise ScenarioError(f"base_dir must be a folder name, got {base_dir!r}")
    solutions = _solution_keys(table)
    weights = {"N", "M", "alpha", "beta", "gamma"}
    design_t = table.table("design", weights | {"learning_filter"}, required=weights)
    design = _weights(design_t, defaults={})  # every key is required
    learning = _learning_filter(design_t)
    baseline = _baseline(table, design)
    plant = _cascade(table, "plant")
    model = _cascade(table, "model")
    if len(model.stages) != len(plant.stages):
        raise ScenarioError(
            f"model.stages lists {len(model.stages)} stages, plant.stages {len(plant.stages)}: "
            "they must match (the controller measures every stage)"
        )
    keys = [f"d{i}" for i in range(len(plant.stages))]
    dist = table.table("disturbance", set(keys), optional=True)
    notes = table.get("notes", [], list)
    if not all(isinstance(n, str) for n in notes):
        raise ScenarioError("notes must be a list of strings")
    specs = _disturbance_specs(dist, keys, T, Path(base_dir or "."))
    scenario = Scenario(
        name=_name(table, "name", "scenario"),
        description=table.get("description", "", str),
        notes=tuple(notes),
        plant=plant,
        model=model,
        design=design,
        baseline=baseline,
        reference=_reference(table.table("reference", {"values", "initial", "steps", "ramps"}), T),
        disturbances=specs,
        batches=table.integer("batches", minimum=1, default=20),
        seed=table.integer("seed", minimum=0, default=0),
        solutions=solutions,
        constraints=_constraints(table, len(plant.stages), T),
        faults=_faults(table, len(plant.stages)),
        learning_filter=learning,
        supervisor=_supervisor(table),
    )
    _check_solutions(scenario)
    return scenario


def _solution_keys(table: _Table) -> tuple[str, ...]:
    """The ``solutions`` list: known keys, none repeated, at least one."""
    solutions = tuple(table.get("solutions", ["solution1", "solution2"], list))
    for i, key in enumerate(solutions):
        if not isinstance(key, str):
            raise ScenarioError(f"solutions[{i}] must be a string, got {_kind(key)}")
        if key in solutions[:i]:
            raise ScenarioError(f"solutions[{i}] repeats {key!r}")
        if key not in SOLUTIONS:
            raise ScenarioError(
                f"solutions[{i}] must be one of {', '.join(map(repr, SOLUTIONS))}, got {key!r}"
            )
    if not solutions:
        raise ScenarioError("solutions must name at least one solution")
    return solutions


def _baseline(table: _Table, design: Weights) -> Weights:
    """The ``[baseline]`` weights of (49): what it leaves out is inherited from ``design``."""
    base_t = table.table("baseline", {"N", "M", "alpha", "gamma"}, optional=True)
    base_N = base_t.integer("N", minimum=1, default=design.N)
    base_M = base_t.integer("M", minimum=1, default=design.M)
    defaults = {
        "N": base_N,
        "M": base_M,
        "alpha": _inherited(design.alpha, base_N, "alpha", base_t),
        "beta": 0.0,  # no intermediate variable in (49)
        "gamma": _inherited(design.gamma, base_M, "gamma", base_t),
    }
    return _weights(base_t, defaults=defaults)


def _disturbance_specs(
    dist: _Table, keys: list[str], T: int, base_dir: Path
) -> tuple[SignalSpec, ...]:
    """One signal spec per stage, explicit values checked to be ``T + 1`` samples wide."""
    specs = tuple(_signal(dist, key, base_dir) for key in keys)
    for key, spec in zip(keys, specs, strict=True):
        width = T + 1 if spec.values is None else spec.values.shape[-1]
        if width != T + 1:
            raise ScenarioError(
                f"disturbance.{key}: explicit values need T + 1 = {T + 1} samples per batch, "
                f"got {width}"
            )
        _wrap(f"disturbance.{key}", lambda spec=spec: spec.repeatable(T))  # overflow?
    return specs


def _check_solutions(scenario: Scenario) -> None:
    """Design every listed solution now, so that a bad setting is reported with its table."""
    for key in scenario.solutions:
        design = _wrap(
            "baseline" if key == "solution1" else "design", lambda k=key: make_design(scenario, k)
        )
        if key == "solution2-loops" and design.L is None:
            raise ScenarioError(
                "design: the loop form (solution2-loops) needs G0'QG0 + R (every P_j) "
                "non-singular; use beta > 0 or the solution2 key"
            )
        if scenario.constraints is not None:  # e.g. a horizon beyond this solution's N
            _wrap("constraints", lambda k=key: make_controller(scenario, k))


class _Table:
    """A TOML table with its dotted path, for messages that name the key."""

    def __init__(
        self,
        data: Any,
        path: str,
        allowed: set[str],
        required: set[str] = frozenset(),
    ):
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{path or 'the scenario'} must be a table, got {_kind(data)}")
        self.data = data
        self.path = path
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ScenarioError(
                f"unknown key {self.key(unknown[0])!r}; expected one of: "
                + ", ".join(sorted(allowed))
            )
        missing = sorted(required - set(data))
        if missing:
            raise ScenarioError(f"missing key {self.key(missing[0])!r}")

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def get(self, name: str, default: Any, kind: type) -> Any:
        value = self.data.get(name, default)
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        if not ok:
            raise ScenarioError(f"{self.key(name)} must be {_TYPE_NAMES[kind]}, got {_kind(value)}")
        return value

    def integer(self, name: str, *, minimum: int, default: int | None = None) -> int:
        value = self.get(name, default, int)
        if value < minimum:
            shown = value if value.bit_length() <= 64 else _kind(value)
            raise ScenarioError(f"{self.key(name)} must be an integer >= {minimum}, got {shown}")
        if value > MAX_INT:
            raise ScenarioError(
                f"{self.key(name)} must be an integer <= 2**63 - 1, got {_kind(value)}"
            )
        return value

    def number(self, name: str, default: float | None = None) -> float:
        value = self.data.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(f"{self.key(name)} must be a number, got {_kind(value)}")
        x = real_number(self.key(name), value, ScenarioError, finite=False)  # huge integers
        if not math.isfinite(x):
            raise ScenarioError(f"{self.key(name)} must be finite, got {value}")
        return x

    def table(
        self, name: str, allowed: set[str], required: set[str] = frozenset(), optional: bool = False
    ) -> _Table:
        if name not in self.data and optional:
            return _Table({}, self.key(name), allowed)
        if name not in self.data:
            raise ScenarioError(f"missing key {self.key(name)!r}")
        return _Table(self.data[name], self.key(name), allowed, required)


_TYPE_NAMES = {int: "an integer", str: "a string", list: "a list", float: "a number"}


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    return f"{reprlib.repr(value)} ({type(value).__name__})"


def _inherited(w: np.ndarray, length: int, name: str, table: _Table) -> Any:
    """``[design]``'s weight as the default of ``[baseline]``: as is, or as one number."""
    if w.size == length or np.all(w == w[0]):
        return w.tolist() if w.size == length else float(w[0])
    if name in table.data:
        return None  # given explicitly; the default is not used
    raise ScenarioError(
        f"{table.key(name)} must be given: design.{name} has {w.size} different entries and "
        f"cannot be reused for a horizon of {length}"
    )


def _numbers(key: str, value: Any) -> list[float]:
    if not isinstance(value, list) or not value:
        raise ScenarioError(f"{key} must be a non-empty list of numbers, got {_kind(value)}")
    out = []
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise ScenarioError(f"{key}[{i}] must be a finite number, got {_kind(x)}")
        out.append(real_number(f"{key}[{i}]", x, ScenarioError, finite=False))  # huge integers
        if not math.isfinite(out[-1]):
            raise ScenarioError(f"{key}[{i}] must be a finite number, got {_kind(x)}")
    return out


def _cascade(table: _Table, name: str) -> Cascade:
    t = table.table(name, {"stages"}, required={"stages"})
    stages = t.data["stages"]
    if not isinstance(stages, list) or len(stages) < 2:
        raise ScenarioError(
            f"{t.key('stages')} must list at least 2 stages, outermost first "
            f"([[{t.key('stages')}]] tables), "
            f"got {_kind(stages) if not isinstance(stages, list) else len(stages)}"
        )
    out = []
    for i, raw in enumerate(stages):
        st = _Table(raw, f"{t.key('stages')}[{i}]", {"name", "A", "B"}, required={"A", "B"})
        label = _name(st, "name", f"{name} stage {i}")
        A = _numbers(st.key("A"), st.data["A"])
        B = _numbers(st.key("B"), st.data["B"])
        out.append(_wrap(st.path, lambda A=A, B=B, label=label: SubProcess(A, B, label)))
    return _wrap(t.key("stages"), lambda: Cascade(tuple(out)))


def _wrap(key: str, build: Any) -> Any:
    """Call ``build`` and re-raise the library's validation errors with the key."""
    try:
        return build()
    except CascadeILCError as exc:
        raise ScenarioError(f"{key}: {exc}") from None


def _weights(t: _Table, defaults: Mapping[str, Any]) -> Weights:
    """Horizons and weights of a ``[design]`` or ``[baseline]`` table."""

    def value(key: str) -> Any:
        if key not in t.data:
            return defaults[key]
        v = t.data[key]
        if key == "beta" and isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            return [_numbers(f"{t.key(key)}[{i}]", r) for i, r in enumerate(v)]  # per stage
        return _numbers(t.key(key), v) if isinstance(v, list) else t.number(key)

    N = t.integer("N", minimum=1, default=defaults.get("N"))
    M = t.integer("M", minimum=1, default=defaults.get("M"))
    return _wrap(t.path, lambda: Weights(N, M, value("alpha"), value("beta"), value("gamma")))


def _learning_filter(design: _Table) -> LearningFilter | None:
    """The optional ``[design] learning_filter = { cutoff = ..., order = ... }``."""
    if "learning_filter" not in design.data:
        return None
    t = design.table("learning_filter", {"cutoff", "order"}, required={"cutoff"})
    order = t.integer("order", minimum=1, default=2)
    return _wrap(t.path, lambda: LearningFilter(t.number("cutoff"), order))


def _reference(t: _Table, T: int) -> np.ndarray:
    if "values" in t.data:
        extra = sorted(set(t.data) - {"values"})
        if extra:
            raise ScenarioError(
                f"{t.key('values')} excludes {t.key(extra[0])}: give one or the other"
            )
        values = _numbers(t.key("values"), t.data["values"])
        if len(values) != T + 1:
            raise ScenarioError(
                f"{t.key('values')} must have T + 1 = {T + 1} values, got {len(values)}"
            )
        return as_reference(values)
    if "initial" not in t.data:
        raise ScenarioError(f"{t.path} needs 'values', or 'initial' with optional steps and ramps")
    y = np.full(T + 1, t.number("initial"))
    events = []
    for kind, keys in (("steps", {"at", "value"}), ("ramps", {"start", "stop", "to"})):
        items = t.get(kind, [], list)
        for i, raw in enumerate(items):
            ev = _Table(raw, f"{t.key(kind)}[{i}]", keys, required=keys)
            start = ev.integer("at" if kind == "steps" else "start", minimum=0)
            stop = start if kind == "steps" else ev.integer("stop", minimum=start + 1)
            if stop > T:
                raise ScenarioError(f"{ev.path} ends at t = {stop}, beyond T = {T}")
            target = ev.number("value" if kind == "steps" else "to")
            events.append((start, stop, target, ev.path))
    events.sort()
    for (s0, e0, _, p0), (s1, _, _, p1) in itertools.pairwise(events):
        if s1 <= e0 and not (s1 == e0 and s0 < e0):
            raise ScenarioError(
                f"{p1} (from t = {s1}) overlaps {p0} (t = {s0}..{e0}): events must not overlap"
            )
    for start, stop, target, _ in events:
        y[start : stop + 1] = (
            np.linspace(y[start], target, stop - start + 1) if stop > start else target
        )
        y[stop:] = target
    return as_reference(y)


def _bounds(t: _Table, name: str, T: int) -> Bounds:
    b = t.table(name, {"lower", "upper"})
    sides = {}
    for side in ("lower", "upper"):
        if side in b.data:
            v = b.data[side]
            sides[side] = _numbers(b.key(side), v) if isinstance(v, list) else b.number(side)
            if isinstance(v, list) and len(v) != T + 1:
                raise ScenarioError(
                    f"{b.key(side)} must be a number or T + 1 = {T + 1} numbers, got {len(v)}"
                )
    return _wrap(b.path, lambda: Bounds(**sides))


def _constraints(table: _Table, S: int, T: int) -> Constraints | None:
    """The optional ``[constraints]`` table."""
    if "constraints" not in table.data:
        return None
    outputs = {f"y{i}" for i in range(1, S)}
    t = table.table("constraints", {"horizon", "solver", "u", "rate", *outputs})
    horizon = t.integer("horizon", minimum=1) if "horizon" in t.data else None
    kw = {name: _bounds(t, name, T) for name in ("u", "rate") if name in t.data}
    ys = {int(name[1:]): _bounds(t, name, T) for name in sorted(outputs) if name in t.data}
    solver = t.get("solver", "daqp", str)
    return _wrap(t.path, lambda: Constraints(**kw, outputs=ys, horizon=horizon, solver=solver))


def _supervisor(table: _Table) -> Any:
    """The optional ``[supervisor]`` table (:class:`~cascade_ilc.supervisor.SupervisorSettings`)."""
    if "supervisor" not in table.data:
        return None
    from .supervisor import supervisor_from_table

    return supervisor_from_table(table.data["supervisor"])


def _faults(table: _Table, S: int) -> FaultPolicy | None:
    """The optional ``[faults]`` table."""
    if "faults" not in table.data:
        return None
    t = table.table("faults", {"action", "max_run", "learn_aborted", "ranges"})
    names = {f"y{i}" for i in range(S)}
    r = t.table("ranges", names, optional=True)
    ranges = {}
    for name in sorted(names):
        if name in r.data:
            pair = _numbers(r.key(name), r.data[name])
            if len(pair) != 2:
                raise ScenarioError(f"{r.key(name)} must be [lower, upper], got {pair}")
            ranges[int(name[1:])] = pair
    max_run = t.integer("max_run", minimum=0) if "max_run" in t.data else None
    learn = t.data.get("learn_aborted", False)
    if not isinstance(learn, bool):
        raise ScenarioError(f"{t.key('learn_aborted')} must be true or false, got {_kind(learn)}")
    action = t.get("action", "raise", str)
    return _wrap(
        t.path,
        lambda: FaultPolicy(action, ranges=ranges, max_run=max_run, learn_aborted=learn),
    )


def _signal(dist: _Table, name: str, base_dir: Path) -> SignalSpec:
    keys = {"offset", "sinusoids", "noise", "noise_kind", "values", "file"}
    t = dist.table(name, keys, optional=True)
    sins = []
    for i, raw in enumerate(t.get("sinusoids", [], list)):
        keys = {"amplitude", "frequency", "phase"}
        s = _Table(raw, f"{t.key('sinusoids')}[{i}]", keys, required={"amplitude", "frequency"})
        sins.append((s.number("amplitude"), s.number("frequency"), s.number("phase", 0.0)))
    noise = t.number("noise", 0.0)
    kind = t.get("noise_kind", "uniform", str)
    offset, values = t.number("offset", 0.0), _table_values(t, base_dir)
    return _wrap(
        t.path,
        lambda: SignalSpec(
            offset=offset, sinusoids=tuple(sins), noise=noise, noise_kind=kind, values=values
        ),
    )


def _table_values(t: _Table, base_dir: Path) -> np.ndarray | None:
    """Explicit disturbance samples: ``values`` inline, or ``file`` (.csv, .txt or .npy)."""
    if "values" in t.data and "file" in t.data:
        raise ScenarioError(f"{t.key('values')} excludes {t.key('file')}: give one or the other")
    if "values" in t.data:
        raw = t.data["values"]
        nested = isinstance(raw, list) and any(isinstance(r, list) for r in raw)
        for i, r in enumerate(raw if nested else []):
            if not isinstance(r, list):
                raise ScenarioError(
                    f"{t.key('values')}[{i}] must be a row (a list of numbers) like the other "
                    f"rows, got {_kind(r)}"
                )
        rows = raw if nested else [raw]
        table = [_numbers(f"{t.key('values')}[{i}]", r) for i, r in enumerate(rows)]
        if len({len(r) for r in table}) != 1:
            raise ScenarioError(f"{t.key('values')} rows must all have the same length")
        return np.array(table if rows is raw else table[0])
    if "file" not in t.data:
        return None
    path = base_dir / t.get("file", "", str)
    try:
        arr = _data_file(path)
    except ScenarioError as exc:
        raise ScenarioError(f"{t.key('file')}: {exc}") from None
    if arr.ndim not in (1, 2) or arr.size == 0:
        raise ScenarioError(
            f"{t.key('file')}: {path} must hold finite numbers, one row per batch "
            f"(or one row for all), got shape {arr.shape}"
        )
    return arr


# -- files: limits, and messages that never show what a file holds ----------------------

#: Largest scenario file read (bytes): a scenario is settings, not data.
MAX_SCENARIO_BYTES = 8 * 2**20
#: Deepest nesting of arrays and tables in a scenario (the format needs 5).
MAX_DEPTH = 16
#: Longest string of a scenario (characters); names are shorter, :data:`MAX_NAME`.
MAX_TEXT = 4096
#: Longest scenario or stage name (characters): names are labels of figures and messages.
MAX_NAME = 200
#: Largest integer of a scenario (an SQLite and numpy int64).
MAX_INT = 2**63 - 1


def _limits(data: Any) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH` and strings longer than :data:`MAX_TEXT`."""
    stack: list[tuple[Any, tuple]] = [(data, ())]
    while stack:
        node, where = stack.pop()
        if len(where) > MAX_DEPTH:
            raise ScenarioError(f"arrays or tables nested too deep (at most {MAX_DEPTH} levels)")
        if isinstance(node, str) and len(node) > MAX_TEXT:
            key = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in where)
            raise ScenarioError(
                f"{key.lstrip('.') or 'a key'} has {len(node)} characters, more than the "
                f"{MAX_TEXT} allowed"
            )
        if isinstance(node, Mapping):
            for k, v in node.items():
                stack.extend([(k, where), (v, (*where, str(k)[:40]))])
        elif isinstance(node, list | tuple):
            stack.extend((v, (*where, i)) for i, v in enumerate(node))


def _name(table: _Table, key: str, default: str) -> str:
    """A name: printable text of at most :data:`MAX_NAME` characters (it labels figures)."""
    value = table.get(key, default, str)
    if len(value) > MAX_NAME:
        raise ScenarioError(
            f"{table.key(key)} must be at most {MAX_NAME} characters, got {len(value)}"
        )
    bad = next((i for i, c in enumerate(value) if not c.isprintable()), None)
    if bad is not None:
        raise ScenarioError(
            f"{table.key(key)} must be printable text, got a control character at position {bad}"
        )
    return value
