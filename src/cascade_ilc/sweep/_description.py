"""The sweep description: design points, true plants, seeds, and the TOML file.

:class:`Sweep` checks everything at construction and gives the points
(:meth:`Sweep.points`, a grid or seeded random draws), each point's noise seeds
(:meth:`Sweep.noise`) and the fingerprint of the results file;
:func:`load_sweep` and :func:`sweep_from_dict` read the file format of
:mod:`cascade_ilc.sweep`. The true plants come from :mod:`._uncertainty`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import integer
from ..exceptions import ScenarioError, SweepError
from ..models import Cascade
from ..scenarios import Scenario, _Table, load_scenario
from ._uncertainty import _uncertainty, _wrap_scenario

__all__ = ["PARAMETERS", "RECORD", "Sweep", "load_sweep", "sweep_from_dict"]

#: Design parameters a sweep may vary (``beta1``, ``beta2``, ... name one stage's beta).
PARAMETERS = ("N", "M", "alpha", "beta", "gamma", "cutoff", "order")
#: What may be recorded per point (``final`` and ``best`` always are).
RECORD = ("final", "best", "sae", "verdict", "constraints")
_INTEGER = ("N", "M", "order")
_SOLUTIONS = ("solution1", "solution2")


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
    return integer(name, value, SweepError, minimum=minimum)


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
