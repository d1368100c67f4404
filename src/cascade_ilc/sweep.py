"""Sweeps of design points over uncertainty sets and noise, on one machine or many.

A sweep is a search over design parameters, each point judged over a set of
plausible true plants and noise seeds, over many batches: for every design point, an
ensemble of ``len(plants) x noise_seeds`` closed loops runs on the compiled engine
(:func:`~cascade_ilc.engine.simulate_fast_ensemble`), optionally with the analysis
of every plant (:func:`~cascade_ilc.analysis.robustness`).

The sweep file (TOML; :func:`load_sweep`, :class:`Sweep`)::

    scenario = "paper.toml"        # the scenario file, relative to the sweep file
    solution = "solution2"         # or "solution1"
    batches = 200                  # K of every run
    seed = 0                       # the sweep's seed: every point's noise comes from it
    noise_seeds = 2                # noise realizations per plant
    common_noise = false           # true: every point sees the same noise
    record = ["final", "best", "sae", "verdict", "constraints"]
    chunk = 4                      # points per task (default: chosen from the work)

    [grid]                         # every combination (or [random], below)
    N = [3, 5, 8]
    M = [1, 2]
    gamma = [10, 100, 1000]

    [random]                       # or: `points` seeded draws in the ranges
    points = 200
    gamma = [1, 1000]              # weights and cut-off log-uniform, N, M, order uniform

    [uncertainty]                  # the true plants (the scenario's plant first)
    samples = 19                   # draws besides the nominal plant
    seed = 1
    gain = [0.8, 1.2]              # factor on every stage's gain, or one range per stage
    time_constant = [0.9, 1.1]     # factor on every stage's time constants
    # plants = [{ stages = [...] }, ...]   # or an explicit list
    # identification = "report.json"       # or an identification report

Parameters: ``N``, ``M``, ``alpha``, ``beta`` (every stage) or ``beta1 .. beta{S-1}``
(one stage each), ``gamma``, ``cutoff`` and ``order`` of the learning filter
(Solution 2); those not varied keep the scenario's values. A point whose design does
not exist (e.g. ``M > N`` from a grid) is recorded as ``invalid`` with its message.

Reproducibility. The noise seeds of point ``i`` come from
``numpy.random.SeedSequence(seed).spawn(points)[i]`` (the same seeds for every point
with ``common_noise``), and the random design points and the uncertainty draws from
their own seeds: a point's numbers depend on nothing but the sweep file and ``i``,
never on the number of workers or the order in which points finish.

Execution. :func:`run_sweep` takes any ``concurrent.futures.Executor`` (a process
pool, or a Dask ``distributed.Client(...).get_executor()``); what runs on a worker is
:func:`run_points`, a plain function of this module (never a jitted function or a
closure). Points go in chunks large enough that scheduling costs little beside the
work, and are written to the SQLite results file (:class:`SweepResults`) as they
come back; a rerun computes only the points missing, and a chunk whose worker died is
submitted again. docs/sweep.md shows how to run one on one machine, over SSH and on
Slurm.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import sqlite3
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._executor import CHUNKS_PER_WORKER, check_executor, chunked, workers_of
from .analysis import VERDICTS, robustness
from .design import design_baseline, design_cascade
from .engine import DisturbanceDraw, sae_summary, simulate_fast_ensemble
from .exceptions import CascadeILCError, IdentificationError, ScenarioError, SweepError
from .identification import Identification, plausible_plants
from .learning_filter import LearningFilter
from .models import Cascade, SubProcess
from .scenarios import Scenario, _cascade, _Table, load_scenario

__all__ = [
    "PARAMETERS",
    "RECORD",
    "PointResult",
    "Sweep",
    "SweepResults",
    "SweepRun",
    "SweepTable",
    "load_sweep",
    "plot_pareto",
    "plot_sweep_map",
    "run_points",
    "run_sweep",
    "sweep_from_dict",
    "write_report",
]

#: Design parameters a sweep may vary (``beta1``, ``beta2``, ... name one stage's beta).
PARAMETERS = ("N", "M", "alpha", "beta", "gamma", "cutoff", "order")
#: What may be recorded per point (``final`` and ``best`` always are).
RECORD = ("final", "best", "sae", "verdict", "constraints")
_INTEGER = ("N", "M", "order")
_SOLUTIONS = ("solution1", "solution2")
#: Closed-loop samples a task should hold at least (about 0.3 s of the engine).
TASK_SAMPLES = 10_000_000
#: Quantile levels of the per-batch SAE summary.
LEVELS = (0.05, 0.5, 0.95)
_SAE_ROWS = ("mean", "std", "best", "worst", "q05", "q50", "q95", "diverged")


# -- the sweep description ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Sweep:
    """A sweep: design points, true plants, noise seeds, batches and what to record.

    Parameters
    ----------
    scenario : Scenario
        Model, plant, reference, disturbances and the settings not varied.
    parameters : tuple of (str, tuple of float)
        Each parameter varied with its values (``mode="grid"``) or its range
        ``(low, high)`` (``mode="random"``).
    plants : tuple of Cascade
        The true plants every point runs on; the first is the nominal one.
    solution : str, optional
        ``"solution2"`` (the cascade design) or ``"solution1"`` (the baseline).
    mode : str, optional
        ``"grid"`` (every combination) or ``"random"``.
    samples : int, optional
        Number of random points (``mode="random"``).
    noise_seeds : int, optional
        Noise realizations per plant, ``>= 1``.
    common_noise : bool, optional
        Every point runs on the same noise (else each on its own, from its spawned seed).
    batches : int, optional
        Batches ``K`` of every run (default: the scenario's).
    seed : int, optional
        The sweep's seed (the noise, and the random points).
    record : tuple of str, optional
        Among :data:`RECORD`.
    chunk : int, optional
        Points per task (default: chosen so that a task holds :data:`TASK_SAMPLES`).
    source : str, optional
        Where the sweep and its plants come from (for the report).
    """

    scenario: Scenario
    parameters: tuple[tuple[str, tuple[float, ...]], ...]
    plants: tuple[Cascade, ...]
    solution: str = "solution2"
    mode: str = "grid"
    samples: int = 0
    noise_seeds: int = 1
    common_noise: bool = False
    batches: int | None = None
    seed: int = 0
    record: tuple[str, ...] = ("final", "best")
    chunk: int | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.scenario, Scenario):
            raise SweepError(f"scenario must be a Scenario, got {type(self.scenario).__name__}")
        if self.solution not in _SOLUTIONS:
            raise SweepError(f"solution must be 'solution1' or 'solution2', got {self.solution!r}")
        if self.mode not in ("grid", "random"):
            raise SweepError(f"mode must be 'grid' or 'random', got {self.mode!r}")
        S = self.scenario.stages
        names = _parameter_names(S)
        params = []
        for item in self.parameters:
            name, values = item if isinstance(item, tuple | list) and len(item) == 2 else (item, ())
            if name not in names:
                raise SweepError(f"parameter {name!r} is not one of {', '.join(names)}")
            if self.solution == "solution1" and (name.startswith("beta") or name in _FILTER):
                raise SweepError(f"parameter {name!r} is an option of Solution 2 only")
            params.append((name, _values(name, values, self.mode)))
        if not params or len({n for n, _ in params}) != len(params):
            raise SweepError("parameters must name at least one parameter, each once")
        object.__setattr__(self, "parameters", tuple(params))
        plants = tuple(self.plants) if isinstance(self.plants, tuple | list) else ()
        if not plants or not all(isinstance(p, Cascade) and len(p.stages) == S for p in plants):
            raise SweepError(f"plants must be a non-empty sequence of Cascade of {S} stages")
        object.__setattr__(self, "plants", plants)
        if self.mode == "random":
            _integer("samples", self.samples, 1)
        for name, minimum in (("noise_seeds", 1), ("seed", 0)):
            object.__setattr__(self, name, _integer(name, getattr(self, name), minimum))
        K = self.scenario.batches if self.batches is None else self.batches
        object.__setattr__(self, "batches", _integer("batches", K, 1))
        if self.chunk is not None:
            object.__setattr__(self, "chunk", _integer("chunk", self.chunk, 1))
        rec = tuple(self.record) if isinstance(self.record, tuple | list) else (self.record,)
        bad = [r for r in rec if r not in RECORD]
        if bad:
            raise SweepError(f"record: {bad[0]!r} is not one of {', '.join(RECORD)}")
        object.__setattr__(self, "record", tuple(dict.fromkeys(("final", "best", *rec))))
        if not isinstance(self.common_noise, bool):
            raise SweepError(f"common_noise must be true or false, got {self.common_noise!r}")

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters varied, in the order given."""
        return tuple(n for n, _ in self.parameters)

    @property
    def members(self) -> int:
        """Closed loops per point: plants times noise seeds."""
        return len(self.plants) * self.noise_seeds

    def points(self) -> tuple[dict[str, float], ...]:
        """Every design point, in index order.

        Returns
        -------
        tuple of dict
            Parameter name to value (integers for ``N``, ``M``, ``order``).
        """
        if self.mode == "grid":
            combos = itertools.product(*(v for _, v in self.parameters))
            return tuple(dict(zip(self.names, c, strict=True)) for c in combos)
        rng = np.random.default_rng(self.seed)
        columns = []
        for name, (lo, hi) in self.parameters:
            if name in _INTEGER:
                columns.append([int(v) for v in rng.integers(int(lo), int(hi) + 1, self.samples)])
            else:  # weights and cut-off: scale parameters, drawn log-uniformly
                columns.append(np.exp(rng.uniform(np.log(lo), np.log(hi), self.samples)).tolist())
        return tuple(dict(zip(self.names, row, strict=True)) for row in zip(*columns, strict=True))

    def fingerprint(self) -> str:
        """A hash of everything that decides the numbers (the results file's identity).

        Returns
        -------
        str
            Hex SHA-256 of the scenario, plants, points, seeds, batches and record.
        """
        plants = [[[s.A.tolist(), s.B.tolist()] for s in p.stages] for p in self.plants]
        what = {
            "scenario": self.scenario.to_dict(),
            "solution": self.solution,
            "points": self.points(),
            "plants": plants,
            "noise_seeds": self.noise_seeds,
            "common_noise": self.common_noise,
            "batches": self.batches,
            "seed": self.seed,
            "record": sorted(self.record),
        }
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()

    def noise(self, index: int) -> tuple[int, ...]:
        """Noise seeds of point ``index`` (one per noise realization).

        Parameters
        ----------
        index : int
            The point.

        Returns
        -------
        tuple of int
            From ``SeedSequence(seed).spawn(...)[index]`` (``[0]`` with ``common_noise``).
        """
        key = 0 if self.common_noise else int(index)
        child = np.random.SeedSequence(self.seed, spawn_key=(key,))  # = .spawn(n)[key]
        return tuple(int(s) for s in child.generate_state(self.noise_seeds, dtype=np.uint32))


_FILTER = ("cutoff", "order")


def _parameter_names(S: int) -> tuple[str, ...]:
    return (*PARAMETERS, *(f"beta{i}" for i in range(1, S)))


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise SweepError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _values(name: str, values: Any, mode: str) -> tuple[float, ...]:
    """Grid values or a random range of one parameter, checked."""
    vals = list(values) if isinstance(values, list | tuple) else []
    ok = bool(vals) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in vals
    )
    if name in _INTEGER:
        ok = ok and all(float(v).is_integer() for v in vals)
    what = "integers" if name in _INTEGER else "numbers"
    if mode == "random":
        if not ok or len(vals) != 2 or not vals[0] <= vals[1]:
            raise SweepError(f"{name} must be a range [low, high] of {what}, got {values!r}")
        if name not in _INTEGER and vals[0] <= 0:
            raise SweepError(f"{name} is drawn log-uniformly: low must be > 0, got {vals[0]!r}")
    elif not ok:
        raise SweepError(f"{name} must be a non-empty list of {what}, got {values!r}")
    return tuple(int(v) if name in _INTEGER else float(v) for v in vals)


# -- the uncertainty set -----------------------------------------------------------------


def _scaled_stage(stage: SubProcess, gain: float, tc: float, where: str) -> SubProcess:
    """A stage with its gain times ``gain`` and its time constants times ``tc``.

    A pole ``p = exp(-Ts/τ)`` becomes ``p^(1/tc)`` (``τ -> tc τ``); ``B`` is rescaled so
    that the static gain ``B(1)/A(1)`` is multiplied by ``gain``.
    """
    A, B = stage.A, stage.B
    poles = np.roots(A).astype(complex)
    if np.any(np.isclose(poles.imag, 0.0) & (poles.real <= 0.0)) and tc != 1.0:
        raise SweepError(
            f"{where}: stage {stage.name!r} has a pole on the negative real axis or at 0, "
            "which has no time constant to scale"
        )
    A2 = np.real_if_close(np.poly(poles ** (1.0 / tc)), tol=1e6) if A.size > 1 else A
    if np.iscomplexobj(A2):
        raise SweepError(f"{where}: scaling the time constants of {stage.name!r} failed")
    scale = gain * (A2.sum() / A.sum()) if abs(A.sum()) > 1e-12 else gain
    return SubProcess(np.asarray(A2, dtype=float), B * scale, stage.name)


def _ranges(t: _Table, name: str, S: int) -> list[tuple[float, float]]:
    """``[low, high]`` for every stage, or one per stage (``1, 1`` when not given)."""
    raw = t.data.get(name, [1.0, 1.0])
    rows = raw if isinstance(raw, list) and raw and isinstance(raw[0], list) else [raw] * S
    if len(rows) != S:
        raise SweepError(f"{t.key(name)} must be [low, high] or {S} of them (one per stage)")
    out = []
    for r in rows:
        ok = isinstance(r, list) and len(r) == 2
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in r)
        if not ok or not 0 < r[0] <= r[1] < math.inf:
            raise SweepError(
                f"{t.key(name)} must be factors [low, high] with 0 < low <= high, got {r!r}"
            )
        out.append((float(r[0]), float(r[1])))
    return out


def _uncertainty(t: _Table, scenario: Scenario, base: Path) -> tuple[tuple[Cascade, ...], str]:
    """The true plants of ``[uncertainty]`` and a line saying where they come from."""
    S, nominal = scenario.stages, scenario.plant
    given = [k for k in ("plants", "identification") if k in t.data]
    if "identification" in t.data:
        return _identified(t, base), f"identification report {t.data['identification']}"
    if "plants" in t.data:
        raw = t.get("plants", None, list)
        if not raw:
            raise SweepError(f"{t.key('plants')} must list at least one plant")
        own = tuple(_listed_plant(t, i, p) for i, p in enumerate(raw))
        return (nominal, *own), f"the scenario's plant and {len(own)} listed plants"
    if given:
        raise SweepError(f"{t.key(given[0])}: give one source of plants")
    samples = t.integer("samples", minimum=0, default=0)
    rng = np.random.default_rng(t.integer("seed", minimum=0, default=0))
    gains, tcs = _ranges(t, "gain", S), _ranges(t, "time_constant", S)
    plants = [nominal]
    for j in range(samples):
        stages = []
        for i, st in enumerate(nominal.stages):
            g = rng.uniform(*gains[i])
            c = rng.uniform(*tcs[i])
            stages.append(_scaled_stage(st, g, c, f"{t.path}, plant {j + 1}"))
        plants.append(Cascade(tuple(stages)))
    return tuple(plants), f"the scenario's plant and {samples} gain/time-constant draws"


def _listed_plant(t: _Table, i: int, raw: Any) -> Cascade:
    key = f"plants[{i}]"
    return _wrap_scenario(lambda: _cascade(_Table({key: raw}, t.path, {key}), key))


def _identified(t: _Table, base: Path) -> tuple[Cascade, ...]:
    """Plants from an identification report: the identified model, then ``samples`` draws.

    The draws are :func:`~cascade_ilc.identification.plausible_plants` of the report
    (stable draws from the estimated parameter covariance, seeded by ``seed``); with
    ``samples = 0`` the identified model alone.
    """
    key = t.key("identification")
    path = base / t.get("identification", None, str)
    samples = t.integer("samples", minimum=0, default=0)
    seed = t.integer("seed", minimum=0, default=0)
    try:
        ident = Identification.load(path)
        if samples == 0 and isinstance(ident.model, Cascade):  # no draws: the model itself
            return (ident.model,)
        return tuple(plausible_plants(ident, samples, seed))
    except IdentificationError as exc:
        raise SweepError(f"{key}: {exc}") from None


def _wrap_scenario(build: Callable[[], Any]) -> Any:
    try:
        return build()
    except ScenarioError as exc:
        raise SweepError(str(exc)) from None


# -- reading sweep files -----------------------------------------------------------------

_TOP = {
    "scenario",
    "solution",
    "batches",
    "seed",
    "noise_seeds",
    "common_noise",
    "record",
    "chunk",
    "grid",
    "random",
    "uncertainty",
}


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep TOML file (format in the module docstring).

    Parameters
    ----------
    path : str or pathlib.Path
        The file; the scenario and report paths in it are relative to it.

    Returns
    -------
    Sweep
        The validated sweep.

    Raises
    ------
    SweepError
        If the file cannot be read or a key is missing, unknown or bad; the message
        names the file and the key.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SweepError(f"{path}: cannot read the sweep file ({exc.strerror})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SweepError(f"{path}: not a valid TOML file: {exc}") from None
    try:
        return sweep_from_dict(data, base_dir=path.parent)
    except (SweepError, ScenarioError) as exc:
        raise SweepError(f"{path}: {exc}") from None


def sweep_from_dict(data: Mapping[str, Any], base_dir: str | Path | None = None) -> Sweep:
    """Build a sweep from a dictionary in the layout of the TOML format.

    Parameters
    ----------
    data : mapping
        The parsed file.
    base_dir : str or pathlib.Path, optional
        Directory the scenario and report paths are relative to (default: the current one).

    Returns
    -------
    Sweep
        The validated sweep.
    """
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    top = _wrap_scenario(lambda: _Table(data, "", _TOP, required={"scenario"}))
    scenario_path = base / _wrap_scenario(lambda: top.get("scenario", None, str))
    try:
        scenario = load_scenario(scenario_path)
    except ScenarioError as exc:
        raise SweepError(f"scenario: {exc}") from None
    kinds = [k for k in ("grid", "random") if k in data]
    if len(kinds) != 1:
        raise SweepError("give exactly one of the tables [grid] and [random]")
    mode = kinds[0]
    names = set(_parameter_names(scenario.stages))
    table = _wrap_scenario(lambda: _Table(data[mode], mode, names | {"points"}))
    samples = table.integer("points", minimum=1) if mode == "random" else 0
    if mode == "grid" and "points" in table.data:
        raise SweepError("grid.points: a grid has every combination; points is for [random]")
    params = []
    for name, values in table.data.items():
        if name == "points":
            continue
        try:
            params.append((name, _values(name, values, mode)))
        except SweepError as exc:
            raise SweepError(f"{mode}.{exc}") from None
    if not params:
        raise SweepError(f"[{mode}] must vary at least one of {', '.join(sorted(names))}")
    allowed = {"samples", "seed", "gain", "time_constant", "plants", "identification"}
    unc = _wrap_scenario(lambda: top.table("uncertainty", allowed, optional=True))
    plants, source = _wrap_scenario(lambda: _uncertainty(unc, scenario, base))
    record = data.get("record", ["final", "best"])
    if not isinstance(record, list):
        raise SweepError(f"record must be a list of names among {', '.join(RECORD)}")
    fields = {}
    for key in ("batches", "seed", "noise_seeds", "chunk", "solution", "common_noise"):
        if key in data:
            fields[key] = data[key]
    return Sweep(
        scenario=scenario,
        parameters=tuple(params),
        plants=plants,
        mode=mode,
        samples=samples,
        record=tuple(record),
        source=f"{scenario_path.name}; plants: {source}",
        **fields,
    )


# -- one design point --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PointResult:
    """What was recorded for one design point.

    Attributes
    ----------
    index : int
        The point's index in :meth:`Sweep.points`.
    params : dict
        Its parameters.
    status : str
        ``"ok"``, ``"invalid"`` (no design exists) or ``"error"`` (the run failed).
    message : str
        Why, when not ``"ok"``.
    figures : dict
        ``final_sae`` (mean over every member of the last batch's SAE), ``nominal_sae``
        (the nominal plant, mean over the noise), ``worst_sae`` (the worst plant, mean
        over the noise), ``best_sae`` and ``best_batch`` (the smallest mean SAE over
        the batches), ``diverged`` (members); with ``verdict``: ``verdict`` (nominal
        plant), ``worst_verdict`` and ``growth`` (the worst spectral radius: the factor
        per batch); with ``constraints``: ``constraints`` (fraction of the last batch's
        samples where the unconstrained law goes beyond each bound, mean over members).
    sae : numpy.ndarray or None
        With ``sae``: ``(8, K)``, rows mean, std, best, worst, 5 %, 50 %, 95 % quantiles
        and diverged members of the SAE per batch (:func:`~cascade_ilc.engine.sae_summary`).
    seconds : float
        Time spent on the point.
    """

    index: int
    params: dict[str, float]
    status: str
    message: str
    figures: dict[str, Any]
    sae: np.ndarray | None
    seconds: float


def _fit(w: np.ndarray, size: int) -> Any:
    """A scenario's weight for a horizon of ``size``: as is, or as its one value."""
    return w if w.size == size or not np.all(w == w[0]) else float(w[0])


def _design(sweep: Sweep, params: Mapping[str, float]) -> Any:
    """The design of one point (raises the library's errors when none exists)."""
    sc, S = sweep.scenario, sweep.scenario.stages
    w = sc.design if sweep.solution == "solution2" else sc.baseline
    N, M = int(params.get("N", w.N)), int(params.get("M", w.M))
    alpha = params.get("alpha", _fit(w.alpha, N))
    gamma = params.get("gamma", _fit(w.gamma, M))
    if sweep.solution == "solution1":
        return design_baseline(sc.model, N, M, alpha, gamma)
    rows = [
        params.get(f"beta{i}", params.get("beta", _fit(r, N)))
        for i, r in enumerate(w.betas(S - 1), 1)
    ]
    beta = rows[0] if S == 2 else [np.atleast_1d(r) for r in rows]
    lf = sc.learning_filter
    cutoff = params.get("cutoff", lf.cutoff if lf is not None else None)
    order = int(params.get("order", lf.order if lf is not None else 2))
    if cutoff is None and "order" in params:
        raise SweepError("order is varied but there is no learning filter: vary cutoff too")
    filt = LearningFilter(float(cutoff), order) if cutoff is not None else None
    return design_cascade(sc.model, N, M, alpha, beta, gamma, filter=filt)


def _activity(sweep: Sweep, run: Any) -> dict[str, float]:
    """Fraction of the last batch's samples beyond each bound (unconstrained law)."""
    c = sweep.scenario.constraints
    if c is None:
        return {}
    T = sweep.scenario.T
    u = run.u[:, -1]  # (E, T+1)
    checks = []
    if c.u is not None:
        checks.append(("u", u, c.u))
    if c.rate is not None:
        checks.append(("rate", np.diff(u, prepend=0.0, axis=-1), c.rate))
    checks += [(f"y{i}", run.y[:, i, -1], b) for i, b in c.outputs]
    out = {}
    for name, x, b in checks:
        lo, hi = b.over(T, name)
        beyond = (x < lo - 1e-9) | (x > hi + 1e-9) | ~np.isfinite(x)
        out[name] = float(beyond.mean())
    return out


def _figures(sweep: Sweep, design: Any, sae: np.ndarray) -> dict[str, Any]:
    """The figures of one point from its ``(plants, seeds, K)`` SAE."""
    per_plant = sae[:, :, -1].mean(axis=1)  # inf where a member diverged
    batch_mean = sae.reshape(-1, sae.shape[-1]).mean(axis=0)
    k = int(np.argmin(batch_mean))
    out = {
        "final_sae": float(batch_mean[-1]),
        "nominal_sae": float(per_plant[0]),
        "worst_sae": float(per_plant.max()),
        "best_sae": float(batch_mean[k]),
        "best_batch": k + 1,
        "diverged": int(np.sum(~np.isfinite(sae[:, :, -1]))),
    }
    if "verdict" in sweep.record:
        sc = sweep.scenario
        rob = robustness(design, sweep.plants, sc.reference, sc.disturbances, transient=False)
        kinds = [v.kind for v in rob.verdicts]
        out["verdict"] = kinds[0]
        out["worst_verdict"] = min(kinds, key=VERDICTS.index)
        out["growth"] = rob.worst["spectral_radius"]
    return out


def _point(sweep: Sweep, index: int, params: dict[str, float]) -> PointResult:
    start = time.perf_counter()
    sc = sweep.scenario

    def result(status: str, message: str, figures: dict, sae: Any = None) -> PointResult:
        seconds = time.perf_counter() - start
        return PointResult(index, params, status, message, figures, sae, seconds)

    try:
        design = _design(sweep, params)
    except CascadeILCError as exc:
        return result("invalid", str(exc), {})
    seeds = sweep.noise(index)
    P, Ns = len(sweep.plants), len(seeds)
    plants = [p for p in sweep.plants for _ in seeds]  # member e = (plant e // Ns, seed e % Ns)
    draw = DisturbanceDraw(sc.disturbances, sweep.batches, seeds * P)
    try:
        run = simulate_fast_ensemble(design, sc.reference, plants, draw, keep="sae")
        figures = _figures(sweep, design, run.sae.reshape(P, Ns, -1))
    except CascadeILCError as exc:
        return result("error", str(exc), {})
    if "constraints" in sweep.record:
        figures["constraints"] = _activity(sweep, run)
    summary = None
    if "sae" in sweep.record:
        s = sae_summary(run.sae, LEVELS)
        summary = np.vstack([s.mean, s.std, s.best, s.worst, *s.quantiles, s.diverged])
    return result("ok", "", figures, summary)


def run_points(sweep: Sweep, indices: Sequence[int]) -> list[PointResult]:
    """Compute some points of a sweep: what a worker runs (a plain, importable function).

    Parameters
    ----------
    sweep : Sweep
        The sweep.
    indices : sequence of int
        Indices into :meth:`Sweep.points`.

    Returns
    -------
    list of PointResult
        One per index, in order; an invalid design or a failed run is a result too.
    """
    points = sweep.points()
    return [_point(sweep, int(i), dict(points[int(i)])) for i in indices]


# -- the results file --------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run INTEGER PRIMARY KEY, started REAL, executor TEXT, workers INTEGER,
    computed INTEGER, seconds REAL);
CREATE TABLE IF NOT EXISTS points (
    idx INTEGER PRIMARY KEY, params TEXT NOT NULL, status TEXT NOT NULL, message TEXT,
    figures TEXT NOT NULL, sae BLOB, sae_shape TEXT, run INTEGER NOT NULL, seconds REAL);
"""


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    return v


def _from_json(v: Any) -> Any:
    if v in ("inf", "-inf"):
        return float(v)
    if isinstance(v, dict):
        return {k: _from_json(x) for k, x in v.items()}
    return v


class SweepResults:
    """The SQLite results file of one sweep: points are written as they finish.

    The file is tied to the sweep's :meth:`Sweep.fingerprint`: reopening it with
    another sweep is refused, so a rerun can never mix two sweeps' numbers.

    Parameters
    ----------
    path : str or pathlib.Path
        The file (created with its directory when missing).
    sweep : Sweep
        The sweep whose results it holds.
    """

    def __init__(self, path: str | Path, sweep: Sweep):
        self.path = Path(path)
        self.sweep = sweep
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, timeout=30)
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise SweepError(f"{self.path}: not a sweep results file ({exc})") from None
        meta = dict(self._db.execute("SELECT key, value FROM meta"))
        fp = sweep.fingerprint()
        if "fingerprint" not in meta:
            with self._db:
                self._db.executemany(
                    "INSERT INTO meta VALUES (?, ?)",
                    [
                        ("fingerprint", fp),
                        ("names", json.dumps(sweep.names)),
                        ("points", str(len(sweep.points()))),
                        ("source", sweep.source),
                    ],
                )
        elif meta["fingerprint"] != fp:
            raise SweepError(
                f"{self.path} holds the results of another sweep (other scenario, points, "
                "plants, seeds, batches or record): use another --out directory"
            )

    def close(self) -> None:
        """Close the file."""
        self._db.close()

    def done(self) -> set[int]:
        """Indices of the points already recorded.

        Returns
        -------
        set of int
            The points a rerun skips.
        """
        return {r[0] for r in self._db.execute("SELECT idx FROM points")}

    def start_run(self, executor: str, workers: int) -> int:
        """Record the start of a run of the sweep.

        Parameters
        ----------
        executor : str
            What runs the points.
        workers : int
            How many at once.

        Returns
        -------
        int
            The run's number (1 for the first).
        """
        with self._db:
            cur = self._db.execute(
                "INSERT INTO runs (started, executor, workers, computed) VALUES (?, ?, ?, 0)",
                (time.time(), executor, workers),
            )
        return int(cur.lastrowid)

    def end_run(self, run: int, computed: int, seconds: float) -> None:
        """Record how many points a run computed and how long it took.

        Parameters
        ----------
        run : int
            From :meth:`start_run`.
        computed : int
            Points it wrote.
        seconds : float
            Its wall time.
        """
        with self._db:
            self._db.execute(
                "UPDATE runs SET computed = ?, seconds = ? WHERE run = ?", (computed, seconds, run)
            )

    def write(self, results: Sequence[PointResult], run: int) -> None:
        """Record points (one transaction; a point already there is kept).

        Parameters
        ----------
        results : sequence of PointResult
            The points.
        run : int
            The run that computed them.
        """
        rows = []
        for r in results:
            blob = shape = None
            if r.sae is not None:
                arr = np.ascontiguousarray(r.sae, dtype=np.float64)
                blob, shape = arr.tobytes(), json.dumps(arr.shape)
            rows.append(
                (
                    r.index,
                    json.dumps(r.params),
                    r.status,
                    r.message,
                    json.dumps(_json_value(r.figures)),
                    blob,
                    shape,
                    run,
                    r.seconds,
                )
            )
        with self._db:
            self._db.executemany(
                "INSERT OR IGNORE INTO points VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", rows
            )

    def points(self) -> list[PointResult]:
        """Every recorded point, by index.

        Returns
        -------
        list of PointResult
            As computed (``seconds`` as measured then).
        """
        out = []
        query = "SELECT idx, params, status, message, figures, sae, sae_shape, seconds FROM points"
        for idx, params, status, msg, figs, blob, shape, sec in self._db.execute(
            query + " ORDER BY idx"
        ):
            sae = None
            if blob is not None:
                sae = np.frombuffer(blob, dtype=np.float64).reshape(json.loads(shape))
            out.append(
                PointResult(
                    idx, json.loads(params), status, msg, _from_json(json.loads(figs)), sae, sec
                )
            )
        return out

    def runs(self) -> list[tuple[int, str, int, int]]:
        """``(run, executor, workers, computed)`` of every run so far.

        Returns
        -------
        list of tuple
            In order.
        """
        return list(self._db.execute("SELECT run, executor, workers, computed FROM runs"))

    def computed_by(self) -> dict[int, int]:
        """Point index to the run that computed it.

        Returns
        -------
        dict of int to int
            Every recorded point.
        """
        return dict(self._db.execute("SELECT idx, run FROM points"))


# -- running a sweep -----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SweepRun:
    """What one call of :func:`run_sweep` did.

    Attributes
    ----------
    path : pathlib.Path
        The results file.
    points : int
        Points of the sweep.
    computed : int
        Points computed by this run.
    reused : int
        Points already in the file.
    missing : int
        Points still missing (a chunk that failed every attempt).
    invalid : int
        Points recorded as invalid or failed, in all.
    chunk : int
        Points per task.
    run : int
        The run's number in the file.
    seconds : float
        Wall time.
    busy : float
        Seconds spent computing the points of this run, summed over the points: beside
        ``workers * seconds``, what scheduling and waiting left of the workers' time.
    workers : int
        Tasks the executor ran at once.
    error : str
        The last failure of a task, if any.
    """

    path: Path
    points: int
    computed: int
    reused: int
    missing: int
    invalid: int
    chunk: int
    run: int
    seconds: float
    busy: float = 0.0
    workers: int = 1
    error: str = ""


def _chunk_size(sweep: Sweep, missing: int, workers: int) -> int:
    """Points per task: a task holds at least TASK_SAMPLES, a worker gets several tasks."""
    if sweep.chunk is not None:
        return sweep.chunk
    per_point = sweep.members * sweep.batches * (sweep.scenario.T + 1)
    wanted = math.ceil(TASK_SAMPLES / per_point)
    spread = max(1, math.ceil(missing / (CHUNKS_PER_WORKER * workers)))
    return max(1, min(wanted, spread))


def run_sweep(
    sweep: Sweep,
    results: str | Path,
    *,
    executor: Executor | None = None,
    progress: Callable[[int, int], None] | None = None,
    retries: int = 2,
) -> SweepRun:
    """Compute the points of a sweep missing from its results file.

    Parameters
    ----------
    sweep : Sweep
        The sweep.
    results : str or pathlib.Path
        The SQLite results file (:class:`SweepResults`); points already in it are not
        computed again.
    executor : concurrent.futures.Executor, optional
        Where the chunks of points run (in this process when omitted).
    progress : callable, optional
        Called as ``progress(done, total)`` after every chunk written.
    retries : int, optional
        How many times a chunk whose task failed (e.g. its worker died) is submitted
        again.

    Returns
    -------
    SweepRun
        Counts, the chunk size and the last failure.
    """
    executor = check_executor(executor)
    start = time.perf_counter()
    store = SweepResults(results, sweep)
    try:
        total = len(sweep.points())
        todo = sorted(set(range(total)) - store.done())
        reused = total - len(todo)
        workers = workers_of(executor)
        size = _chunk_size(sweep, len(todo), workers)
        kind = "serial" if executor is None else type(executor).__name__
        run = store.start_run(kind, workers)
        computed, busy, error = 0, 0.0, ""
        chunks = chunked(todo, size)
        for _ in range(_integer("retries", retries, 0) + 1):
            if not chunks:
                break
            failed = []
            for part, outcome in _outcomes(executor, sweep, chunks):
                if isinstance(outcome, BaseException):
                    failed.append(part)
                    error = f"{type(outcome).__name__}: {outcome}"
                    continue
                store.write(outcome, run)
                computed += len(outcome)
                busy += sum(r.seconds for r in outcome)
                if progress is not None:
                    progress(reused + computed, total)
            chunks = failed
        seconds = time.perf_counter() - start
        store.end_run(run, computed, seconds)
        bad = sum(p.status != "ok" for p in store.points())
        missing = total - len(store.done())
    finally:
        store.close()
    return SweepRun(
        path=Path(results),
        points=total,
        computed=computed,
        reused=reused,
        missing=missing,
        invalid=bad,
        chunk=size,
        run=run,
        seconds=seconds,
        busy=busy,
        workers=workers,
        error=error,
    )


def _outcomes(executor: Executor | None, sweep: Sweep, chunks: list[list[int]]):
    """``(chunk, results or the exception)`` as chunks finish."""
    if executor is None:
        for part in chunks:
            yield part, run_points(sweep, part)
        return
    futures = {}
    for part in chunks:
        try:
            futures[executor.submit(run_points, sweep, part)] = part
        except Exception as exc:  # e.g. a broken process pool: no task can start
            yield part, exc
    for f in as_completed(futures):
        try:
            yield futures[f], f.result()
        except Exception as exc:  # the worker died or the task failed: run it again
            yield futures[f], exc


# -- results as a table, best points and figures ---------------------------------------------


@dataclass(frozen=True, eq=False)
class SweepTable:
    """Every recorded point of a sweep as columns.

    Attributes
    ----------
    names : tuple of str
        Parameters varied.
    index : numpy.ndarray
        Point indices.
    params : numpy.ndarray
        ``(points, len(names))`` parameter values.
    status : tuple of str
        Per point.
    nominal_sae, worst_sae, final_sae, best_sae : numpy.ndarray
        Per point (NaN where not ``ok``).
    results : tuple of PointResult
        The points themselves.
    """

    names: tuple[str, ...]
    index: np.ndarray
    params: np.ndarray
    status: tuple[str, ...]
    nominal_sae: np.ndarray
    worst_sae: np.ndarray
    final_sae: np.ndarray
    best_sae: np.ndarray
    results: tuple[PointResult, ...]

    @classmethod
    def of(cls, names: Sequence[str], results: Sequence[PointResult]) -> SweepTable:
        """Build the table from recorded points.

        Parameters
        ----------
        names : sequence of str
            Parameters varied.
        results : sequence of PointResult
            The points.

        Returns
        -------
        SweepTable
            The columns.
        """

        def column(key: str) -> np.ndarray:
            return np.array([r.figures.get(key, np.nan) for r in results], dtype=float)

        return cls(
            names=tuple(names),
            index=np.array([r.index for r in results], dtype=int),
            params=np.array([[r.params[n] for n in names] for r in results], dtype=float).reshape(
                len(results), len(names)
            ),
            status=tuple(r.status for r in results),
            nominal_sae=column("nominal_sae"),
            worst_sae=column("worst_sae"),
            final_sae=column("final_sae"),
            best_sae=column("best_sae"),
            results=tuple(results),
        )

    def best(self, count: int = 10) -> list[int]:
        """Rows of the best points: smallest worst-case SAE, then nominal SAE.

        Parameters
        ----------
        count : int, optional
            How many.

        Returns
        -------
        list of int
            Row numbers (finite worst-case SAE only).
        """
        ok = np.flatnonzero(np.isfinite(self.worst_sae))
        order = np.lexsort((self.nominal_sae[ok], self.worst_sae[ok]))
        return [int(i) for i in ok[order][:count]]

    def pareto(self) -> list[int]:
        """Rows on the Pareto front of nominal against worst-case SAE (both smaller).

        Returns
        -------
        list of int
            Sorted by nominal SAE.
        """
        ok = np.flatnonzero(np.isfinite(self.worst_sae) & np.isfinite(self.nominal_sae))
        front, best_worst = [], np.inf
        for i in ok[np.lexsort((self.worst_sae[ok], self.nominal_sae[ok]))]:
            if self.worst_sae[i] < best_worst:
                front.append(int(i))
                best_worst = self.worst_sae[i]
        return front


def plot_sweep_map(table: SweepTable, x: str, y: str) -> Any:
    """Worst-case SAE over two parameters, the others at the best point's values.

    With a grid, the map is the slice through the best point; with random points
    (where no two share the other values), every point is shown at its ``(x, y)``.

    Parameters
    ----------
    table : SweepTable
        The results.
    x, y : str
        Two of ``table.names``.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not shown).
    """
    import matplotlib.colors
    from matplotlib.figure import Figure

    for name in (x, y):
        if name not in table.names:
            raise SweepError(f"{name!r} is not a parameter of the sweep ({', '.join(table.names)})")
    best = table.best(1)
    if not best:
        raise SweepError("no point has a finite worst-case SAE: nothing to map")
    b = best[0]
    ix, iy = table.names.index(x), table.names.index(y)
    others = [j for j in range(len(table.names)) if j not in (ix, iy)]
    rows = np.all(table.params[:, others] == table.params[b, others], axis=1)
    if rows.sum() < 2:
        rows = np.ones(len(table.index), dtype=bool)
    fig = Figure(figsize=(5.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    v = table.worst_sae[rows]
    finite = v[np.isfinite(v)]
    norm = matplotlib.colors.LogNorm(finite.min(), max(finite.max(), finite.min() * 1.01))
    shown = np.where(np.isfinite(v), v, np.nan)
    sc = ax.scatter(
        table.params[rows, ix],
        table.params[rows, iy],
        c=shown,
        norm=norm,
        s=120,
        marker="s",
        cmap="viridis",
        plotnonfinite=True,
    )
    bad = ~np.isfinite(v)
    ax.scatter(
        table.params[rows, ix][bad],
        table.params[rows, iy][bad],
        marker="x",
        color="red",
        label="diverged or invalid",
    )
    ax.scatter(
        [table.params[b, ix]],
        [table.params[b, iy]],
        s=260,
        facecolor="none",
        edgecolor="black",
        label="best point",
    )
    for name, setter in ((x, ax.set_xscale), (y, ax.set_yscale)):
        col = table.params[:, table.names.index(name)]
        if name not in _INTEGER and np.all(col > 0) and col.max() > 10 * col.min():
            setter("log")
    fixed = ", ".join(f"{table.names[j]} = {table.params[b, j]:g}" for j in others)
    ax.set(xlabel=x, ylabel=y, title=f"worst-case SAE{' at ' + fixed if fixed else ''}")
    fig.colorbar(sc, ax=ax, label="worst-case SAE of the last batch")
    ax.legend(loc="best", fontsize="small")
    return fig


def plot_pareto(table: SweepTable) -> Any:
    """Nominal against worst-case SAE of every point, with the Pareto front.

    Parameters
    ----------
    table : SweepTable
        The results.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not shown).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    ok = np.isfinite(table.worst_sae) & np.isfinite(table.nominal_sae)
    ax.scatter(table.nominal_sae[ok], table.worst_sae[ok], s=14, color="0.6", label="points")
    front = table.pareto()
    ax.plot(
        table.nominal_sae[front], table.worst_sae[front], "o-", color="C3", label="Pareto front"
    )
    if front:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set(
        xlabel="nominal SAE (last batch)",
        ylabel="worst-case SAE (last batch)",
        title=f"{int(ok.sum())} of {len(ok)} points finite",
    )
    ax.legend(loc="best", fontsize="small")
    return fig


def write_report(results: str | Path, sweep: Sweep, out: str | Path) -> list[Path]:
    """Write the table, the best points and the figures of a sweep's results.

    ``points.csv`` (every point: parameters, status, message and figures),
    ``best.json`` (the ten best points, by worst-case SAE), ``pareto.png`` and
    ``map_<x>_<y>.png`` for the first pairs of parameters (at most three maps).

    Parameters
    ----------
    results : str or pathlib.Path
        The results file.
    sweep : Sweep
        Its sweep.
    out : str or pathlib.Path
        Directory for the files.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    from .plotting import save_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = SweepResults(results, sweep)
    try:
        table = SweepTable.of(sweep.names, store.points())
    finally:
        store.close()
    keys = ["final_sae", "nominal_sae", "worst_sae", "best_sae", "best_batch", "diverged"]
    if "verdict" in sweep.record:
        keys += ["verdict", "worst_verdict", "growth"]
    written = [out / "points.csv"]
    with open(written[0], "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["index", *sweep.names, "status", "message", *keys, "constraints"])
        for r in table.results:
            values = [r.figures.get(k, "") for k in keys]
            w.writerow(
                [
                    r.index,
                    *(r.params[n] for n in sweep.names),
                    r.status,
                    r.message,
                    *values,
                    json.dumps(r.figures.get("constraints", {})),
                ]
            )
    best = [_json_value(dataclasses.asdict(table.results[i])) for i in table.best(10)]
    for b in best:
        b.pop("sae", None)
    written.append(out / "best.json")
    written[-1].write_text(json.dumps(best, indent=2) + "\n", encoding="utf-8")
    if table.best(1):
        written.append(save_figure(plot_pareto(table), out / "pareto.png"))
        for x, y in list(itertools.combinations(sweep.names, 2))[:3]:
            written.append(save_figure(plot_sweep_map(table, x, y), out / f"map_{x}_{y}.png"))
    return written


def _worker_setup() -> str:
    """On a worker: one BLAS thread; returns the worker's numba cache directory."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    return os.environ.get("NUMBA_CACHE_DIR", "(numba's default, beside the package)")


# -- the command line ------------------------------------------------------------------------

#: Pools a ``--workers`` run starts at most (a pool whose worker died is replaced).
POOL_ATTEMPTS = 3


def _pool(workers: int) -> Executor:
    """``workers`` fresh processes with one thread each for numba, OpenMP and BLAS."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    for name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS"):  # inherited by the workers
        os.environ.setdefault(name, "1")
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that has threads
    return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_setup)


def _client(address: str) -> Any:
    """A Dask client of a running scheduler (needs the ``distributed`` extra)."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepError("--scheduler needs Dask: pip install 'cascade-ilc[distributed]'") from None
    try:
        return Client(address, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--scheduler {address}: cannot reach the scheduler ({exc})") from None


def _print_best(table: SweepTable, count: int = 5) -> None:
    rows = table.best(count)
    if not rows:
        print("no point has a finite worst-case SAE")
        return
    head = [*table.names, "nominal SAE", "worst SAE", "best SAE"]
    print("best points (smallest worst-case SAE of the last batch):")
    print("  " + "  ".join(f"{h:>12}" for h in head))
    for i in rows:
        vals = [*table.params[i], table.nominal_sae[i], table.worst_sae[i], table.best_sae[i]]
        print("  " + "  ".join(f"{v:>12.5g}" for v in vals))


def main_sweep(
    path: str | Path, out: str | Path, *, workers: int | None = None, scheduler: str | None = None
) -> int:
    """``cascade-ilc sweep``: run a sweep file into ``out`` and report on it.

    Parameters
    ----------
    path : str or pathlib.Path
        The sweep file.
    out : str or pathlib.Path
        Directory of ``results.sqlite``, ``points.csv``, ``best.json`` and the figures.
    workers : int, optional
        Local worker processes (default: this process only).
    scheduler : str, optional
        Address of a running Dask scheduler.

    Returns
    -------
    int
        0 when every point is recorded, 1 when some are still missing, 2 on bad input.
    """
    import sys

    try:
        sweep = load_sweep(path)
        results = Path(out) / "results.sqlite"
        total = len(sweep.points())
        print(
            f"sweep {path}: {total} points x {len(sweep.plants)} plants x {sweep.noise_seeds} "
            f"noise seeds x {sweep.batches} batches ({sweep.source})",
            flush=True,
        )

        def progress(done: int, total: int) -> None:
            print(f"  {done}/{total} points", file=sys.stderr, flush=True)

        if scheduler is not None:
            client = _client(scheduler)
            try:
                caches = client.run(_worker_setup)  # worker address -> its numba cache
                print(f"Dask: {len(caches)} workers; numba cache: {sorted(set(caches.values()))}")
                rep = run_sweep(sweep, results, executor=client.get_executor(), progress=progress)
            finally:
                client.close()
        elif workers is not None:
            for _ in range(POOL_ATTEMPTS):  # a pool whose worker died cannot be used again
                with _pool(workers) as pool:
                    rep = run_sweep(sweep, results, executor=pool, progress=progress)
                if rep.missing == 0:
                    break
        else:
            rep = run_sweep(sweep, results, progress=progress)
        share = rep.busy / (rep.workers * rep.seconds) if rep.computed else 0.0
        print(
            f"computed {rep.computed} points in {rep.seconds:.1f} s (chunks of {rep.chunk}; "
            f"{rep.workers} workers busy {share:.0%} of the time), {rep.reused} already in "
            f"{results}; {rep.invalid} invalid or failed, {rep.missing} missing"
        )
        files = write_report(results, sweep, out)
        store = SweepResults(results, sweep)
        try:
            _print_best(SweepTable.of(sweep.names, store.points()))
        finally:
            store.close()
        print("wrote " + ", ".join(str(f) for f in files))
    except CascadeILCError as exc:
        print(f"cascade-ilc: error: {exc}", file=sys.stderr)
        return 2
    if rep.missing:
        print(
            f"cascade-ilc: {rep.missing} points could not be computed: {rep.error}", file=sys.stderr
        )
        return 1
    return 0
