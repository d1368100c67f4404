"""The uncertainty set of a sweep: the true plants every design point runs on.

From ``[uncertainty]``: seeded gain and time-constant draws around the scenario's
plant, an explicit list of plants, or an identification report; the scenario's plant
is always the first (the nominal one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import IdentificationError, ScenarioError, SweepError
from ..identification import Identification, plausible_plants
from ..models import Cascade, SubProcess
from ..scenarios import Scenario, _cascade, _Table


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
