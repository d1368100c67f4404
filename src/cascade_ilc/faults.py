"""Bad measurements: what a controller does with a NaN, an infinity or an implausible value.

A measured output ``y_i(t, k)`` is *bad* when it is not finite or lies outside the
plausible range given for stage ``i``. A :class:`FaultPolicy` says what happens then:

- ``"raise"`` (the default, and what a controller without a policy does): the call
  raises :class:`~cascade_ilc.exceptions.SimulationError` and the controller's memory
  is unchanged, so the caller may retry the sample with a good value;
- ``"predict"``: the value is replaced by the design model's one-step prediction
  (:class:`OneStepModel`) from the signals stored so far;
- ``"hold"``: the value is replaced by the last value stored for that output in
  this batch (at ``t = 0``, by the previous batch's ``y_i(0, k-1)``);
- ``"abort"``: the batch is aborted (:meth:`~cascade_ilc.controllers.BatchController.abort_batch`)
  and :class:`BatchAborted` is raised.

Every replaced sample is flagged (``BatchController.replaced``, and
``SimulationResult.replaced``). With ``max_run``, a run of more than ``max_run``
consecutive replaced samples of one output aborts the batch: a value held or
predicted for long is no measurement. What a controller stores, and so what the next
batch learns from, is always finite.

Values that are not numbers at all (a string, ``None``, a list) are a programming
error, not a sensor fault: they raise whatever the policy.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._arrays import frozen, integer, to_float_array
from .design import BaselineDesign, CascadeDesign
from .exceptions import CascadeILCError, SimulationError
from .prediction import delta_t

__all__ = [
    "ACTIONS",
    "BatchAborted",
    "FaultPolicy",
    "FaultScreen",
    "OneStepModel",
    "PolicyAbort",
    "one_step_models",
]

#: The actions a policy may take on a bad measurement.
ACTIONS = ("raise", "predict", "hold", "abort")


class BatchAborted(CascadeILCError, RuntimeError):
    """A batch was aborted by a fault policy; the controller is ready for the next batch.

    Parameters
    ----------
    message : str
        What happened.
    samples : int, optional
        Number of complete samples of the aborted batch.
    learned : bool, optional
        Whether the batch was learned from (``FaultPolicy.learn_aborted``).
    """

    def __init__(self, message: str, samples: int = 0, learned: bool = False):
        super().__init__(message)
        self.samples = samples
        self.learned = learned


@dataclass(frozen=True, eq=False)
class FaultPolicy:
    """What a controller does with a bad measurement (see the module docstring).

    Parameters
    ----------
    action : {"raise", "predict", "hold", "abort"}, optional
        What to do with a bad value (default ``"raise"``).
    ranges : mapping of int to (float, float), optional
        Plausible range ``(lower, upper)`` of the output of stage ``i`` (``0`` is
        ``y0``); a finite value outside it is bad. Outputs not named have no range.
        Stored as a sorted tuple of ``(i, lower, upper)``.
    max_run : int, optional
        Abort the batch when more than ``max_run`` consecutive samples of one output
        had to be replaced (no limit when omitted).
    learn_aborted : bool, optional
        Whether a batch this policy aborts is learned from (its samples up to the
        abort, the previous batch after it); default ``False``: the next batch learns
        from the last complete one.
    """

    action: str = "raise"
    ranges: Any = field(default_factory=dict)
    max_run: int | None = None
    learn_aborted: bool = False

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise SimulationError(
                f"action must be one of {', '.join(map(repr, ACTIONS))}, got {self.action!r}"
            )
        raw = self.ranges
        items = list(raw.items()) if isinstance(raw, Mapping) else raw
        rows = []
        for item in items if isinstance(items, list | tuple) else [None]:
            if isinstance(item, tuple | list) and len(item) == 3:
                item = (item[0], (item[1], item[2]))
            if not (isinstance(item, tuple | list) and len(item) == 2):
                raise SimulationError(
                    f"ranges must map stage indices to (lower, upper), got {self.ranges!r}"
                )
            i, pair = item
            if isinstance(i, bool) or not isinstance(i, int | np.integer) or i < 0:
                raise SimulationError(f"ranges keys must be stage indices >= 0, got {i!r}")
            lo_hi = to_float_array(f"ranges[{i}]", pair, SimulationError, "(lower, upper)")
            if lo_hi.shape != (2,) or np.any(np.isnan(lo_hi)) or not lo_hi[0] < lo_hi[1]:
                raise SimulationError(
                    f"ranges[{i}] must be (lower, upper) with lower < upper, got {pair!r}"
                )
            rows.append((int(i), float(lo_hi[0]), float(lo_hi[1])))
        if len({r[0] for r in rows}) != len(rows):
            raise SimulationError(f"ranges names a stage twice: {[r[0] for r in rows]}")
        object.__setattr__(self, "ranges", tuple(sorted(rows)))
        m = self.max_run
        if m is not None:
            integer("max_run", m, SimulationError, minimum=0, what="or None")
        if not isinstance(self.learn_aborted, bool):
            raise SimulationError(
                f"learn_aborted must be True or False, got {self.learn_aborted!r}"
            )

    def plausible(self, stage: int, value: float) -> bool:
        """Whether a measured value of stage ``stage`` is good.

        Parameters
        ----------
        stage : int
            Output index ``i``.
        value : float
            The measured value.

        Returns
        -------
        bool
            Finite, and within the stage's range if it has one.
        """
        if not np.isfinite(value):
            return False
        for i, lo, hi in self.ranges:
            if i == stage:
                return lo <= value <= hi
        return True

    def check_stages(self, stages: int) -> None:
        """Refuse ranges for stages a controller does not have.

        Parameters
        ----------
        stages : int
            Number of stages ``S`` of the controller.
        """
        for i, _, _ in self.ranges:
            if i >= stages:
                raise SimulationError(
                    f"ranges names stage {i}, but the controller has stages 0..{stages - 1}"
                )


@dataclass(frozen=True, eq=False)
class OneStepModel:
    """One stage's prediction equation, one step ahead, on batch increments.

    ``Δk ŷ(t) = -sum_{l>=1} a_l Δk y(t-l) + sum_{l>=0} b_l x(t-l)``, and the
    replacement is ``ŷ(t, k) = y(t, k-1) + Δk ŷ(t)``: (8) for an outer stage
    (``x = Δk y_{i+1}``), (9) for the innermost (``a = A'_1 = Δt A_1``,
    ``x = ΔkΔt u``), the disturbance terms dropped as in the predictors (25)-(27).
    The previous batch supplies the repeatable part; the model only the change.

    Parameters
    ----------
    a : array_like
        Monic polynomial by lag.
    b : array_like
        Polynomial by lag.
    x_row : int
        Where ``x`` comes from: stage ``i + 1``'s output, or ``S`` for the input.
    integrated : bool
        ``x = ΔkΔt u`` (the input's 2D increment) rather than ``Δk`` of ``x_row``.
    """

    a: np.ndarray
    b: np.ndarray
    x_row: int
    integrated: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", frozen(self.a))
        object.__setattr__(self, "b", frozen(self.b))

    def increment(self, w_past: np.ndarray, x_recent: np.ndarray) -> float:
        """``Δk ŷ(t)`` from the stored increments.

        Parameters
        ----------
        w_past : numpy.ndarray
            ``Δk y(t-n .. t-1)``, oldest first (``n = len(a) - 1``).
        x_recent : numpy.ndarray
            ``x(t-m .. t)``, oldest first (``m = len(b) - 1``).

        Returns
        -------
        float
            The predicted batch increment.
        """
        return float(self.b[::-1] @ x_recent - self.a[:0:-1] @ w_past)


def one_step_models(
    design: Any, stages: int, observed: Any = None
) -> tuple[OneStepModel | None, ...]:
    """The one-step prediction of every process stage a design has a model of.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The controller's design.
    stages : int
        Number of stages ``S`` of the process, whose outputs are measured.
    observed : sequence of int, optional
        The process stage each design stage reads (every stage by default).

    Returns
    -------
    tuple of OneStepModel or None
        One per process stage; ``None`` where the design has no model of that output
        (Solution 1 models only ``y0``, from ``u``; a design on observed stages
        has none of the stages it skips), where ``"predict"`` falls back to ``"hold"``.
    """
    if isinstance(design, CascadeDesign):
        sts = design.model.stages
        rows = tuple(range(len(sts))) if observed is None else tuple(observed)
        out: list[OneStepModel | None] = [None] * stages
        for j, st in enumerate(sts[:-1]):
            out[rows[j]] = OneStepModel(st.A, st.B, rows[j + 1], False)  # (8)
        out[rows[-1]] = OneStepModel(delta_t(sts[-1].A), sts[-1].B, stages, True)  # (9)
        return tuple(out)
    if isinstance(design, BaselineDesign):
        m = design.model  # (48): Δt A Δk y0 = B ΔkΔt u
        return (OneStepModel(delta_t(m.A), m.B, stages, True),) + (None,) * (stages - 1)
    raise SimulationError(f"design must be a CascadeDesign or BaselineDesign, got {design!r}")


class PolicyAbort(Exception):
    """Raised by :meth:`FaultScreen.screen` when the policy aborts the batch.

    The controller catches it, aborts the batch and raises :class:`BatchAborted`.

    Parameters
    ----------
    why : str
        The bad measurement, for the message.
    """

    def __init__(self, why: str):
        super().__init__(why)
        self.why = why


class FaultScreen:
    """A controller's part that applies a :class:`FaultPolicy` to measured outputs.

    It keeps, for the current batch, which samples were replaced and the current
    run of replaced samples of every output.

    Parameters
    ----------
    policy : FaultPolicy
        What to do with a bad measurement.
    models : tuple of OneStepModel or None
        One per stage, from :func:`one_step_models` (``"predict"``).
    stages : int
        Number of stages ``S``.
    T : int
        Last sample index.
    """

    def __init__(self, policy: FaultPolicy, models: tuple, stages: int, T: int):
        policy.check_stages(stages)
        self.policy, self.models = policy, models
        self.replaced = np.zeros((stages, T + 1), dtype=bool)
        self.runs = np.zeros(stages, dtype=int)

    def clear(self) -> None:
        """Start a new batch: nothing replaced."""
        self.replaced[:] = False
        self.runs[:] = 0

    def screen(self, values: list[float], first: int, t: int, k: int, memory: Any) -> tuple:
        """The values to store for the outputs of stages ``first, first + 1, ...``.

        Parameters
        ----------
        values : list of float
            The measured values.
        first : int
            Stage of ``values[0]``.
        t, k : int
            Sample and batch, for the messages.
        memory : SignalMemory
            The stored signals (for a replacement).

        Returns
        -------
        tuple
            ``(values, runs)``: the values to store and the new run lengths, to be
            recorded by :meth:`flag` once the call succeeds.

        Raises
        ------
        SimulationError
            For ``"raise"``.
        PolicyAbort
            For ``"abort"``, or when a run exceeds ``max_run``.
        """
        policy, out, runs = self.policy, [], []
        for j, x in enumerate(values):
            i = first + j
            if policy.plausible(i, x):
                out.append(x)
                runs.append(0)
                continue
            what = "not finite" if not np.isfinite(x) else "outside its plausible range"
            if policy.action == "raise":
                raise SimulationError(
                    f"y{i}(t={t}, k={k}) is {x}, {what}: the controller's memory is unchanged"
                )
            run = int(self.runs[i]) + 1
            if policy.action == "abort" or (policy.max_run is not None and run > policy.max_run):
                why = f"y{i}(t={t}) is {x}, {what}"
                if policy.action != "abort":
                    why += f" ({run} samples in a row, max_run = {policy.max_run})"
                raise PolicyAbort(why)
            out.append(self.replacement(i, t, memory))
            runs.append(run)
        return out, runs

    def replacement(self, i: int, t: int, memory: Any) -> float:
        """A stand-in for a bad ``y_i(t)``: the model's one-step prediction, or held.

        Parameters
        ----------
        i, t : int
            Stage and sample.
        memory : SignalMemory
            The stored signals.

        Returns
        -------
        float
            The value to store.
        """
        model = self.models[i] if self.policy.action == "predict" else None
        p = memory.pad + t
        # the current batch read from the memory's lists (a few values, O(1) a sample):
        # its array is brought up to date only as a whole
        if model is not None:
            dk, n, m = memory.dk, model.a.size - 1, model.b.size
            w = np.array(dk[i][p - n : p])  # Δk y_i(t-n .. t-1)
            if model.integrated:
                x = np.diff(dk[model.x_row][p - m : p + 1])  # ΔkΔt x(t-m+1 .. t)
            else:
                x = np.array(dk[model.x_row][p - m + 1 : p + 1])  # Δk x(t-m+1 .. t)
            with np.errstate(over="ignore", invalid="ignore"):
                value = memory.prev[i, p] + model.increment(w, x)
            if np.isfinite(value):
                return float(value)
        return float(memory.cl[i][p - 1] if t > 0 else memory.prev[i, p])  # hold

    def flag(self, runs: list, first: int, t: int) -> None:
        """Record the run lengths (and replaced-sample flags) once a call succeeded.

        Parameters
        ----------
        runs : list of int
            From :meth:`screen`.
        first : int
            Stage of ``runs[0]``.
        t : int
            Sample.
        """
        for j, run in enumerate(runs):
            self.runs[first + j] = run
            self.replaced[first + j, t] = run > 0
