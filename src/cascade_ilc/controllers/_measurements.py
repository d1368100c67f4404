"""Which stages a controller reads, and the checks of every measurement it is given.

A measurement must be a real number; without a fault policy also a finite one (with
one, :class:`~cascade_ilc.faults.FaultScreen` decides what a bad value becomes).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

from .._arrays import real_number
from ..exceptions import DesignError, SimulationError
from ..faults import FaultPolicy, FaultScreen, one_step_models


def observed_rows(observed: Any, count: int) -> tuple[int, ...]:
    """Validate ``observed`` against a design of ``count`` stages."""
    if observed is None:
        return tuple(range(max(count, 2)))  # the baseline's one predictor reads y0 of 2+
    try:
        rows = tuple(int(i) for i in observed) if not isinstance(observed, str | bytes) else ()
    except (TypeError, ValueError):
        rows = ()
    ok = len(rows) == count >= 2 and rows[0] == 0
    if not ok or any(b <= a for a, b in itertools.pairwise(rows)):
        raise DesignError(
            f"observed must give the process stage of each of the design's {count} stages, "
            f"increasing from 0 (the outermost), got {observed!r}"
        )
    return rows


def scalar(name: str, value: Any, t: int, k: int, finite: bool = True) -> float:
    """``value`` as a float named ``name(t, k)`` in messages; finite unless told not."""
    if type(value) is float:
        x = value
    else:
        x = real_number(f"{name}(t={t}, k={k})", value, SimulationError, finite=False)
    if finite and not math.isfinite(x):
        raise SimulationError(
            f"{name}(t={t}, k={k}) is {x}: a measurement must be finite; the controller's "
            "memory is unchanged"
        )
    return x


def measured_outputs(y: Any, stages: int, t: int, k: int, finite: bool) -> list[float]:
    """The outputs measured before ``u(t)``: ``y_0..y_{S-2}``, checked."""
    count = stages - 1
    if count == 1:
        return [scalar("y0", y, t, k, finite)]
    try:
        values = [] if isinstance(y, str | bytes) else list(y)
    except TypeError:
        values = []
    if len(values) != count:
        raise SimulationError(
            f"step() takes the {count} output(s) measured before u(t) (y0..y{count - 1}), got {y!r}"
        )
    return [scalar(f"y{i}", v, t, k, finite) for i, v in enumerate(values)]


def fault_screen(
    faults: Any, design: Any, S: int, T: int, rows: tuple[int, ...]
) -> FaultScreen | None:
    """The fault screening of a controller of ``S`` stages reading ``rows`` (checked).

    ``None`` without a policy: a non-finite measurement then raises (:func:`scalar`).
    """
    if faults is None:
        return None
    if not isinstance(faults, FaultPolicy):
        raise SimulationError(f"faults must be a FaultPolicy or None, got {type(faults).__name__}")
    return FaultScreen(faults, one_step_models(design, S, rows), S, T)
