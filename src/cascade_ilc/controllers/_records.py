"""What a controller remembers and hands over: a batch's signals and the learning state.

:class:`BatchRecord` is one batch's signals (the controller's memory, a recorded batch
0); :class:`LearningState` is what a controller has learned between two batches
(:meth:`~cascade_ilc.controllers.BatchController.state`, kept by
:mod:`cascade_ilc.store`); :func:`as_reference` checks a reference trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import frozen, integer, read_only, to_float_array
from ..exceptions import SimulationError

__all__ = ["BatchRecord", "LearningState", "as_reference"]


def as_reference(reference: Any) -> np.ndarray:
    """Validate a reference trajectory ``y_r(0..T)`` and return it read-only.

    Parameters
    ----------
    reference : array_like
        ``T + 1`` finite values, ``T >= 1``.

    Returns
    -------
    numpy.ndarray
        The reference as a read-only float array.
    """
    arr = to_float_array("reference", reference, SimulationError, "a sequence of numbers")
    if arr.ndim != 1 or arr.size < 2:
        raise SimulationError(
            f"reference must hold y_r(0..T) with T >= 1 (at least 2 values), got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise SimulationError("reference must be finite, got a NaN or an infinity")
    return read_only(arr)  # a new array already (to_float_array): no second copy


def _signal(name: str, value: Any, length: int | None) -> np.ndarray:
    arr = to_float_array(name, value, SimulationError, "a sequence of numbers")
    if length is None and arr.ndim != 1:
        raise SimulationError(f"{name} must be one-dimensional, got shape {arr.shape}")
    length = arr.size if length is None else length
    if arr.shape != (length,):
        raise SimulationError(f"{name} must have shape ({length},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise SimulationError(f"{name} must be finite, got a NaN or an infinity")
    return frozen(arr)


@dataclass(frozen=True, eq=False)
class BatchRecord:
    """One batch's signals over ``t = 0..T`` (read-only arrays).

    Parameters
    ----------
    y : array_like
        Outputs of every stage, outermost first, shape ``(S, T + 1)``, ``S >= 2``:
        ``y[0]`` is ``y0``, ``y[1]`` the intermediate variable ``y1`` (the inner output
        of a two-stage cascade).
    u : array_like
        Input, length ``T + 1``.
    """

    y: np.ndarray
    u: np.ndarray

    def __post_init__(self) -> None:
        y = to_float_array("y", self.y, SimulationError, "a table of numbers, one row per stage")
        if y.ndim != 2 or y.shape[0] < 2 or y.shape[1] < 2:
            raise SimulationError(
                f"y must have shape (S, T+1) with S >= 2 stages and T >= 1, got {y.shape}"
            )
        if not np.all(np.isfinite(y)):
            raise SimulationError("y must be finite, got a NaN or an infinity")
        object.__setattr__(self, "y", frozen(y))
        object.__setattr__(self, "u", _signal("u", self.u, y.shape[1]))

    @classmethod
    def of(cls, y0: Any, y1: Any, u: Any) -> BatchRecord:
        """A two-stage record from its three signals.

        Parameters
        ----------
        y0, y1, u : array_like
            Outer output, intermediate variable and input, each of length ``T + 1``.

        Returns
        -------
        BatchRecord
            ``BatchRecord(y=[y0, y1], u=u)``.
        """
        y0 = _signal("y0", y0, None)
        return cls(np.stack([y0, _signal("y1", y1, y0.size)]), u)

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.y.shape[1] - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.y.shape[0]

    @property
    def y0(self) -> np.ndarray:
        """Outermost output."""
        return self.y[0]

    @property
    def y1(self) -> np.ndarray:
        """Output of stage 1 (the inner output of a two-stage cascade)."""
        return self.y[1]


@dataclass(frozen=True, eq=False)
class LearningState:
    """What a controller has learned, between two batches: enough to continue exactly.

    Get it with :meth:`BatchController.state` and hand it to
    :meth:`BatchController.restore` of a controller of the same design (e.g. after a
    restart; :mod:`cascade_ilc.store` keeps it in a database).

    Parameters
    ----------
    k : int
        Index of the next batch, ``>= 1`` (``k - 1`` batches are complete).
    memory : BatchRecord
        The last complete batch ``k - 1`` (batch 0: zeros or a recorded batch).
    outer_ilc_reference : array_like, optional
        ``y_r0(t, k-1)`` of the outer ILC (41), shape ``(T + 1, N)``: the loop form's
        batch-direction memory (:class:`LoopController` only).
    feedforward : array_like, optional
        The loop form's fixed feed-forward ``c(t)`` (non-zero only with a recorded batch
        0), length ``T + 1`` (:class:`LoopController` only).
    """

    k: int
    memory: BatchRecord
    outer_ilc_reference: np.ndarray | None = None
    feedforward: np.ndarray | None = None

    def __post_init__(self) -> None:
        k = integer("k", self.k, SimulationError, minimum=1, what="(the next batch)")
        if not isinstance(self.memory, BatchRecord):
            raise SimulationError(f"memory must be a BatchRecord, got {type(self.memory).__name__}")
        object.__setattr__(self, "k", k)
        T = self.memory.T
        if self.outer_ilc_reference is not None:
            yr0 = to_float_array(
                "outer_ilc_reference", self.outer_ilc_reference, SimulationError, "a table"
            )
            if yr0.ndim != 2 or yr0.shape[0] != T + 1 or not np.all(np.isfinite(yr0)):
                raise SimulationError(
                    f"outer_ilc_reference must be finite, of shape (T + 1 = {T + 1}, N), "
                    f"got shape {yr0.shape}"
                )
            object.__setattr__(self, "outer_ilc_reference", frozen(yr0))
        if self.feedforward is not None:
            object.__setattr__(self, "feedforward", _signal("feedforward", self.feedforward, T + 1))


def check_record(record: Any, stages: int, T: int) -> None:
    """Refuse a recorded batch 0 that is not a :class:`BatchRecord` of this shape."""
    if not isinstance(record, BatchRecord) or record.T != T or record.stages != stages:
        raise SimulationError(
            f"initial_batch must be a BatchRecord with {stages} stages and T = {T}, got {record!r}"
        )


def check_state(state: Any, stages: int, T: int, extra: dict, form: str) -> None:
    """Refuse a state that a controller of ``stages``, ``T`` and ``form`` cannot continue.

    ``extra`` holds the controller's own memory beyond the last batch, by field name
    (``outer_ilc_reference``, ``feedforward``), whose shapes ``state`` must match.
    """
    if not isinstance(state, LearningState):
        raise SimulationError(f"state must be a LearningState, got {type(state).__name__}")
    if state.memory.stages != stages or state.memory.T != T:
        raise SimulationError(
            f"state holds a batch of {state.memory.stages} stages and T = {state.memory.T}; "
            f"this controller has {stages} stages and T = {T}"
        )
    for name in ("outer_ilc_reference", "feedforward"):
        value = getattr(state, name)
        if (value is None) != (name not in extra) or (
            value is not None and value.shape != extra[name].shape
        ):
            want = "none" if name not in extra else f"shape {extra[name].shape}"
            got = "none" if value is None else f"shape {value.shape}"
            raise SimulationError(f"state.{name}: {form} needs {want}, got {got}")
