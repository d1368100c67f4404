"""Ensembles: ``E`` closed loops of one controller, in the kernel at once or member by member.

Every member starts from a copy of the controller's state; the controller passed is
not advanced. With an executor the members are split into chunks of consecutive
members, each run by :func:`ensemble` on a worker, and put back together.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import numpy as np

from .._arrays import read_only, to_float_array
from .._executor import check_executor, chunked, workers_of
from .._progress import Progress
from ..exceptions import SimulationError
from ..models import Cascade, SubProcess
from ..simulation import BatchPlant, Disturbances, EnsembleResult, simulate
from ._disturbances import DisturbanceDraw, disturbance_source
from ._driver import (
    cascades_of,
    compiles,
    diverged_of,
    drive,
    kept_batches,
    raise_overflow,
    resolve,
    spec_of,
)


def _plant_list(plants: Any) -> list[Any]:
    one = isinstance(plants, BatchPlant | Cascade)
    items = [plants] if one else (list(plants) if isinstance(plants, list | tuple) else [])
    if not items or not all(isinstance(p, BatchPlant | Cascade) for p in items):
        raise SimulationError(
            "plants must be a BatchPlant or Cascade, or a non-empty sequence of them, got "
            f"{type(plants).__name__}"
        )
    return items


def _copy(controller: Any) -> Any:
    """A controller in the same state that shares the design (immutable) with it."""
    return copy.deepcopy(controller, {id(controller.design): controller.design})


def ensemble(
    controller: Any,
    plants: Any,
    disturbances: Any,
    keep: Any,
    label: str,
    progress: bool,
    engine: str,
    executor: Any,
) -> EnsembleResult:
    """The body of :func:`cascade_ilc.simulation.simulate_ensemble` (arguments checked)."""
    items = _plant_list(plants)
    source = disturbance_source(disturbances, controller.T)
    E = max(len(items), source.members)
    for name, count in (("plants", len(items)), ("disturbances", source.members)):
        if count not in (1, E):
            raise SimulationError(f"{name} must have 1 or {E} members, got {count}")
    kept = kept_batches(keep, source.batches)
    executor = check_executor(executor)
    if executor is not None and E > 1:
        options = (keep, label, engine)
        return _ensemble_on(executor, controller, items, disturbances, E, options)
    compiled = resolve(engine, compiles(controller, items))
    if compiled and controller.faults is None and controller.constraints is None:
        return _compiled(controller, items, source, kept, label)
    runs = []
    with Progress(E, label or "ensemble", unit="run", enabled=progress) as bar:
        for e in range(E):
            plant = items[e if len(items) > 1 else 0]
            dist = _members(disturbances, e, e + 1)
            dist = dist[0] if isinstance(dist, list) else dist
            runs.append(simulate(_copy(controller), plant, dist, keep=keep, engine=engine))
            bar.update()
    return EnsembleResult(
        label=label,
        reference=controller.reference,
        kept=kept,
        diverged_at=tuple(r.diverged_at for r in runs),
        **{name: np.stack([getattr(r, name) for r in runs]) for name in _JOINED},
    )


_JOINED = ("y", "u", "d", "sae", "rmse")


def _compiled(controller: Any, items: list, source: Any, kept: np.ndarray, label: str):
    """Every member at once through the kernel."""
    spec = spec_of(controller, cascades_of(items), source, kept)
    run, _ = drive(spec)
    raise_overflow(run.status)
    S, E = spec.plants.stages, spec.members
    # drive() hands its arrays over read-only, so the result keeps them uncopied
    y, d = run.y, run.d
    return EnsembleResult(
        label=label,
        reference=spec.reference,
        kept=run.kept,
        y=y[:, :S],
        u=y[:, S],
        d=np.broadcast_to(d, (E, *d.shape[1:])),
        sae=run.sae,
        rmse=read_only(np.sqrt(run.ssq / spec.T)),
        diverged_at=diverged_of(run.status, controller.k),
    )


def _members(value: Any, a: int, b: int) -> Any:
    """Members ``a..b-1`` of plants or disturbances (one shared by all stays as it is)."""
    if isinstance(value, DisturbanceDraw):
        shared = len(value.seeds) == 1
        return value if shared else dataclasses.replace(value, seeds=value.seeds[a:b])
    if isinstance(value, Disturbances) or len(value) == 1:
        return value
    return list(value)[a:b]


def _ensemble_part(
    part: tuple[int, int], controller: Any, plants: Any, disturbances: Any, options: tuple
) -> EnsembleResult:
    """Members ``part[0]..part[1]-1`` of an ensemble (what an executor's worker runs)."""
    a, b = part
    keep, label, engine = options
    members = (_members(plants, a, b), _members(disturbances, a, b))
    return ensemble(controller, *members, keep, label, False, engine, None)


def _ensemble_on(
    executor: Any, controller: Any, plants: list, disturbances: Any, E: int, options: tuple
) -> EnsembleResult:
    """An ensemble run in chunks of consecutive members on an executor, put back together."""
    size = math.ceil(E / (4 * workers_of(executor)))
    parts = [(c[0], c[-1] + 1) for c in chunked(range(E), size)]
    fixed = (controller, plants, disturbances, options)
    done = [f.result() for f in [executor.submit(_ensemble_part, p, *fixed) for p in parts]]
    joined = {name: np.concatenate([getattr(r, name) for r in done]) for name in _JOINED}
    return EnsembleResult(
        label=done[0].label,
        reference=done[0].reference,
        kept=done[0].kept,
        diverged_at=tuple(x for r in done for x in r.diverged_at),
        **joined,
    )


def perturbed_plants(cascade: Cascade, count: int, scale: float, seed: int) -> tuple[Cascade, ...]:
    """True processes scattered around a cascade: every coefficient scaled by ``1 + scale n``.

    ``n`` is standard normal, drawn afresh for every coefficient of every member;
    the lag-0 coefficient of ``A`` (1) and zero coefficients (e.g. ``b_0 = 0`` of a
    strictly proper stage) are left as they are, so the structure is kept.

    Parameters
    ----------
    cascade : Cascade
        The nominal process.
    count : int
        Number of members ``E >= 1``.
    scale : float
        Relative standard deviation of the coefficients, ``>= 0``.
    seed : int
        Seed (``>= 0``) of the generator: same seed, same plants.

    Returns
    -------
    tuple of Cascade
        ``count`` cascades with the stage names of ``cascade``.
    """
    if not isinstance(cascade, Cascade):
        raise SimulationError(f"cascade must be a Cascade, got {type(cascade).__name__}")
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
        raise SimulationError(f"count must be an integer >= 1, got {count!r}")
    sc = to_float_array("scale", scale, SimulationError, "a number")
    if sc.ndim or not np.isfinite(sc) or sc < 0:
        raise SimulationError(f"scale must be a finite number >= 0, got {scale!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SimulationError(f"seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    out = []
    for _ in range(int(count)):
        stages = []
        for st in cascade.stages:
            a = st.A * (1.0 + float(sc) * rng.standard_normal(st.A.size))
            b = st.B * (1.0 + float(sc) * rng.standard_normal(st.B.size))
            a[0] = 1.0
            stages.append(SubProcess(a, b, st.name))
        out.append(Cascade(tuple(stages)))
    return tuple(out)
