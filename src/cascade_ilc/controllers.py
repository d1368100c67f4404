"""Step-by-step controllers: the integrated law (33), its three-loop form (35)-(41), Solution 1.

Every controller is used as on a machine, one sample at a time, in the causal order of
docs/conventions.md, "Signals and time"::

    ctrl.start_batch()
    for t in range(T + 1):
        u = ctrl.step(y0)        # y0(t, k) measured -> u(t, k)
        ctrl.observe_inner(y1)   # u(t, k) applied  -> y1(t, k) measured
    ctrl.end_batch()

Options for a real machine (docs/real_machine.md): ``constraints=`` bounds ``u``,
``Δt u`` and the intermediate variables (:mod:`~cascade_ilc.constraints`);
:meth:`BatchController.report_applied` (or ``observe_inner(y, applied_u=...)``) stores
the input the actuator really applied, so a saturating actuator winds up neither
integral of the 2D law; ``faults=`` says what to do with a bad measurement
(:mod:`~cascade_ilc.faults`); :meth:`BatchController.abort_batch` ends a batch early.

A controller keeps only what the law needs: the current batch and the previous one
(plus, for the three-loop form, the outer ILC's reference ``y_r0``), ``O(T N)`` numbers
whatever the number of batches.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ._arrays import check_size, frozen, real_number, to_float_array
from .constraints import ConstrainedMove, Constraints, ConstraintStatus
from .design import BaselineDesign, CascadeDesign
from .exceptions import CallOrderError, DesignError, SimulationError
from .faults import BatchAborted, FaultPolicy, FaultScreen, PolicyAbort, one_step_models
from .law import StepLaw
from .memory import SignalMemory
from .prediction import BandedPredictor

__all__ = [
    "BaselineController",
    "BatchController",
    "BatchRecord",
    "IntegratedController",
    "LearningState",
    "LoopController",
    "as_reference",
]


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
    if not np.all(np.isfinite(arr)):
        raise SimulationError("reference must be finite, got a NaN or an infinity")
    return frozen(arr)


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
        k = self.k
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise SimulationError(f"k must be an integer >= 1 (the next batch), got {k!r}")
        if not isinstance(self.memory, BatchRecord):
            raise SimulationError(f"memory must be a BatchRecord, got {type(self.memory).__name__}")
        object.__setattr__(self, "k", int(k))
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


def _observed_rows(observed: Any, count: int) -> tuple[int, ...]:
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


def _scalar(name: str, value: Any, t: int, k: int, finite: bool = True) -> float:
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


class _CallOrder:
    """The call order of one batch, which raises :class:`CallOrderError` when broken.

    ``start_batch``, then ``step`` / ``observe_inner`` per sample, then ``end_batch``
    (docs/conventions.md, "Signals and time").
    """

    __slots__ = ("needs_inner", "phase", "t")

    def __init__(self, needs_inner: bool):
        self.needs_inner = needs_inner
        self.phase, self.t = "idle", -1  # phase: "idle", "y0" (next: step) or "y1"

    def begin(self, k: int) -> None:
        if self.phase != "idle":
            raise CallOrderError(f"batch {k} is in progress: call end_batch() first")
        self.phase, self.t = "y0", -1

    def next_sample(self, T: int, k: int) -> int:
        """The sample a ``step()`` call is for (raises when it is not its turn)."""
        if self.phase == "y0" and self.t < T:
            return self.t + 1
        if self.phase == "idle":
            raise CallOrderError("call start_batch() before step()")
        if self.phase == "y1" and self.needs_inner:
            raise CallOrderError(
                f"observe_inner() for t={self.t} must be called before the next step()"
            )
        if self.t >= T:
            raise CallOrderError(f"batch {k} has T + 1 = {T + 1} samples: call end_batch()")
        return self.t + 1

    def samples(self) -> int:
        """Number of complete samples so far."""
        return self.t + (0 if self.phase == "y1" and self.needs_inner else 1)

    def idle(self, k: int, what: str) -> None:
        """Refuse ``what`` while a batch is in progress."""
        if self.phase != "idle":
            raise CallOrderError(f"batch {k} is in progress: {what} between batches")


class BatchController:
    """Common part of a step-by-step batch controller, composed of small parts.

    - the signals of the current and the previous batch
      (:class:`~cascade_ilc.memory.SignalMemory`);
    - the call order of a batch (``start_batch``, ``step``, ``observe_inner``,
      ``end_batch``);
    - the law, evaluated one sample at a time from the collapsed law
      (:class:`~cascade_ilc.law.StepLaw`): ``E e(t+1..t+N, k-1)`` is computed for the
      whole batch when the previous one closes, a sample adds a few float terms and
      integrates the move by (34). Subclasses may override :meth:`_law`;
    - the fault screening (:class:`~cascade_ilc.faults.FaultScreen`) and the
      constraint projection (:class:`~cascade_ilc.constraints.ConstrainedMove`);
    - the learning state (:meth:`state`, :meth:`restore`).

    Signals before ``t = 0`` are zero in every batch; the previous batch's ``y0`` and
    the reference are held at their ``t = T`` value beyond ``T`` (docs/conventions.md,
    "Signals and time").

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design to run.
    reference : array_like
        ``y_r(0..T)``.
    initial_batch : BatchRecord, optional
        Recorded data used as batch 0; all zeros when omitted.
    observed : sequence of int, optional
        For a cascade design with fewer stages than the process: the process stage
        whose output each design stage reads, increasing from 0 to ``S - 1`` (e.g.
        ``(0, 2)`` for a two-stage design on a three-stage chain, designed on
        ``Cascade.observed((0, 2))``). Every stage by default.
    constraints : Constraints, optional
        Bounds on ``u``, ``Δt u`` and the intermediate variables; each sample then
        solves the QP of :mod:`~cascade_ilc.constraints` (only when the closed-form
        move breaks a bound). Unconstrained when omitted.
    faults : FaultPolicy, optional
        What to do with a bad measurement (:mod:`~cascade_ilc.faults`); without one a
        non-finite measurement raises (the ``"raise"`` policy).
    """

    needs_inner: ClassVar[bool] = True
    design_kind: ClassVar[type] = object
    form: ClassVar[str] = "a batch controller"
    #: Whether the law reads the memory as arrays at every sample (the matrix forms):
    #: then every value is written to the arrays at once, not only when they are read.
    eager_arrays: ClassVar[bool] = False

    def __init__(
        self,
        design: Any,
        reference: Any,
        initial_batch: BatchRecord | None = None,
        *,
        observed: Sequence[int] | None = None,
        constraints: Constraints | None = None,
        faults: FaultPolicy | None = None,
    ):
        if not isinstance(design, self.design_kind):
            raise DesignError(
                f"{self.form} needs a {self.design_kind.__name__}, got {type(design).__name__}"
            )
        self._rows = _observed_rows(observed, len(design.predictors))
        self._design = design
        self._reference = as_reference(reference)
        N, S, T = design.N, self.stages, self.T
        self._yr_ext = np.concatenate([self.reference, np.full(N, self.reference[-1])])
        # Longest past window any predictor reads, plus one for a Δt.
        pad = max(max(p.n_w_past, p.n_x_past) for p in design.predictors) + 3
        check_size(
            "its signal memory",
            [("stages + 1", S + 1), ("samples (T + 1, padded)", pad + T + 1)],
            SimulationError,
        )
        self._S = S
        self._mem = SignalMemory(S + 1, T, pad, eager=self.eager_arrays)
        self._step_law = StepLaw.of(design.law, self._rows, S)
        self._order = _CallOrder(self.needs_inner)
        self._k = 1
        self._machine_options(constraints, faults)
        if initial_batch is not None:
            if (
                not isinstance(initial_batch, BatchRecord)
                or initial_batch.T != T
                or initial_batch.stages != S
            ):
                raise SimulationError(
                    f"initial_batch must be a BatchRecord with {S} stages and T = {T}, "
                    f"got {initial_batch!r}"
                )
            self._store_memory(initial_batch)
            self._filter_memory()
        self._load_previous()

    def _machine_options(self, constraints: Any, faults: Any) -> None:
        """Constraints, fault policy and their per-sample flags (docs/real_machine.md)."""
        if constraints is not None and not isinstance(constraints, Constraints):
            raise DesignError(
                f"constraints must be Constraints or None, got {type(constraints).__name__}"
            )
        if faults is not None and not isinstance(faults, FaultPolicy):
            raise SimulationError(
                f"faults must be a FaultPolicy or None, got {type(faults).__name__}"
            )
        S, T = self.stages, self.T
        move = None
        if constraints is not None:
            move = ConstrainedMove(constraints, self.design, T, observed=self._rows, u_row=S)
        self._move = None if move is None or constraints.empty else move
        self._faults = faults
        self._screen = None
        if faults is not None:
            models = one_step_models(self.design, S, self._rows)
            self._screen = FaultScreen(faults, models, S, T)
        self._status = np.zeros(T + 1, dtype=np.int8)
        self._aborted = 0
        self._u_free = [0.0] * (T + 1)  # the law's u(t, k) before constraints and actuator

    @property
    def design(self) -> Any:
        """The design this controller runs (read-only)."""
        return self._design

    @property
    def stages(self) -> int:
        """Number of stages ``S`` of the process, whose outputs are recorded."""
        return self._rows[-1] + 1

    @property
    def step_law(self) -> StepLaw:
        """The law this controller evaluates, laid out per sample (and for the engine)."""
        return self._step_law

    @property
    def observed(self) -> tuple[int, ...]:
        """The process stage each design stage reads."""
        return self._rows

    @property
    def reference(self) -> np.ndarray:
        """``y_r(0..T)`` (read-only)."""
        return self._reference

    @property
    def k(self) -> int:
        """Index of the current batch (or of the next one, between batches).

        The learning iteration: one more than the number of batches learned from. A
        batch aborted without learning (:meth:`abort_batch`) does not advance it.
        """
        return self._k

    @property
    def T(self) -> int:
        """Last sample index of a batch."""
        return self.reference.size - 1

    @property
    def t(self) -> int:
        """Index of the last sample whose outputs were given (``-1`` before the first)."""
        return self._order.t

    # -- the memory as arrays, and the call order (for the engine's runners) -----------
    @property
    def _pad(self) -> int:
        return self._mem.pad

    @property
    def _cur(self) -> np.ndarray:
        return self._mem.cur

    @property
    def _prev(self) -> np.ndarray:
        return self._mem.prev

    @property
    def _phase(self) -> str:
        return self._order.phase

    @_phase.setter
    def _phase(self, value: str) -> None:
        self._order.phase = value

    @property
    def _t(self) -> int:
        return self._order.t

    @_t.setter
    def _t(self, value: int) -> None:
        self._order.t = value

    def _held(self, padded: np.ndarray) -> np.ndarray:
        sig = padded[self._mem.pad :]
        return np.concatenate([sig, np.full(self.design.N, sig[-1])])

    def _store_memory(self, record: BatchRecord) -> None:
        """Make ``record`` the previous batch (then :meth:`_load_previous`)."""
        S, p = self.stages, self._mem.pad
        self._mem.prev[:S, p:] = record.y
        self._mem.prev[S, p:] = record.u

    def _load_previous(self) -> None:
        """Everything fixed by the previous batch, once it is in ``prev``.

        ``E e(t+1..t+N, k-1)`` of the law (and of the bounded quantities) for every
        ``t`` of the next batch.
        """
        mem = self._mem
        mem.reload()
        self._y0p_ext = mem.held(0, self.design.N)
        with np.errstate(over="ignore", invalid="ignore"):  # step() refuses what overflows
            e = self._yr_ext - self._y0p_ext  # y_r - y0(., k-1), held beyond T
        self._previous = self._step_law.previous_batch(e, self.T)
        if self._move is not None:
            self._previous_all = self._step_law.previous_batch(e, self.T, every=True)
            self._move.load(mem.prev, mem.pad)

    # -- hooks ------------------------------------------------------------------------
    def _law(self, t: int) -> float:
        """``u(t, k)`` from the collapsed law (32), integrated by (34)."""
        mem = self._mem
        p = mem.pad + t
        cu, pu = mem.cl[self._S], mem.pl[self._S]
        return cu[p - 1] + pu[p] - pu[p - 1] + (self._previous[t] + self._step_law.first(mem.dk, p))

    def _on_end_batch(self) -> None:
        """Roll any extra memory over to the next batch."""

    def _filter_memory(self) -> None:
        """Apply the design's learning filter to the whole stored record (docs/analysis.md)."""
        q = getattr(self.design, "learning_filter", None)
        if q is not None:
            p = self._mem.pad
            self._mem.prev[:, p:] = q.apply(self._mem.prev[:, p:], axis=1)

    def _on_learn_partial(self, samples: int) -> None:
        """Roll extra memory of samples ``0..samples-1`` over (a learned aborted batch)."""

    def _commit(self, t: int) -> None:
        """Store what the law needs to remember of sample ``t`` once ``u(t)`` is accepted."""

    def _integrate(self, t: int, v: float) -> float:
        """``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + ΔkΔt u(t,k)``, (34)."""
        mem, S = self._mem, self._S
        p = mem.pad + t
        prev = mem.pl[S]
        return mem.cl[S][p - 1] + prev[p] - prev[p - 1] + v

    # -- windows of the matrix forms (the loop form, the reference) --------------------
    def _win(self, sig: np.ndarray, last: int, count: int) -> np.ndarray:
        """``sig(last-count+1 .. last)``, oldest first."""
        return self._mem.win(sig, last, count)

    def _dk(self, row: int, last: int, count: int) -> np.ndarray:
        """Batch increment ``Δk f(last-count+1 .. last)`` of signal row ``row``."""
        return self._mem.dk_window(row, last, count)

    def _dkdt_u(self, last: int, count: int) -> np.ndarray:
        """``ΔkΔt u(last-count+1 .. last)``."""
        return self._mem.dkdt(self.stages, last, count)

    @staticmethod
    def _past(pred: BandedPredictor, t: int) -> tuple[tuple[int, int], tuple[int, int]]:
        """(last, count) of the past w and x blocks of a predictor at time ``t``."""
        return (t + pred.shift - 1, pred.n_w_past), (t + pred.x_shift - 1, pred.n_x_past)

    def _free(self, j: int, t: int, batch: np.ndarray | None) -> np.ndarray:
        """Free response of stage ``j``'s predictor at ``t``.

        With ``batch=None`` it reads batch increments (``F_j`` of (21), (24)); given a
        batch's signal rows it reads that batch's own signals, as the loops (38)-(40)
        do (for the innermost stage, ``x = Δt u``).
        """
        pred = self.design.predictors[j]
        (wl, wc), (xl, xc) = self._past(pred, t)
        last_stage = j == len(self.design.predictors) - 1
        w_row = self._rows[j]
        x_row = self.stages if last_stage else self._rows[j + 1]  # u drives the innermost
        if batch is None:
            w = self._dk(w_row, wl, wc)
            x = self._dkdt_u(xl, xc) if last_stage else self._dk(x_row, xl, xc)
        else:
            w = self._win(batch[w_row], wl, wc)
            x = self._win(batch[x_row], xl, xc + last_stage)
            x = np.diff(x) if last_stage else x
        return pred._free_response(w, x)

    def _future(self, sig_ext: np.ndarray, t: int) -> np.ndarray:
        """``f(t+1 .. t+N)`` of a signal extended by holding beyond ``T``."""
        return sig_ext[t + 1 : t + 1 + self.design.N]

    # -- the step-by-step interface ---------------------------------------------------
    @property
    def memory(self) -> BatchRecord:
        """The previous batch, from which the current batch learns."""
        p, S = self._mem.pad, self.stages
        return BatchRecord(self._mem.prev[:S, p:], self._mem.prev[S, p:])

    def start_batch(self) -> None:
        """Begin batch ``k``: every signal of the new batch starts from rest."""
        self._order.begin(self.k)
        self._mem.clear()
        if self._screen is not None:
            self._screen.clear()
        self._status[:] = ConstraintStatus.FREE

    def _measured(self, y: Any, t: int) -> list[float]:
        """The outputs measured before ``u(t)``: ``y_0..y_{S-2}``, checked."""
        count, finite = self.stages - 1, self._faults is None
        if count == 1:
            return [_scalar("y0", y, t, self.k, finite)]
        try:
            values = [] if isinstance(y, str | bytes) else list(y)
        except TypeError:
            values = []
        if len(values) != count:
            raise SimulationError(
                f"step() takes the {count} output(s) measured before u(t) (y0..y{count - 1}), "
                f"got {y!r}"
            )
        return [_scalar(f"y{i}", v, t, self.k, finite) for i, v in enumerate(values)]

    def _screened(self, values: list[float], first: int, t: int) -> tuple[list[float], list]:
        """``values`` after the fault policy (aborting the batch when it says so)."""
        if self._screen is None:
            return values, []
        try:
            return self._screen.screen(values, first, t, self.k, self._mem)
        except PolicyAbort as stop:
            k = self.k
            kept = self.abort_batch(learn=self._faults.learn_aborted)
            learned = "learned from" if self.k > k else "not learned from"
            raise BatchAborted(
                f"batch {k} aborted by the fault policy: {stop.why}; {kept} complete "
                f"sample(s), {learned}",
                samples=kept,
                learned=self.k > k,
            ) from None

    def step(self, y: Any) -> float:
        """Take the outputs measured at the current sample and return ``u(t, k)``.

        Parameters
        ----------
        y : float or sequence of float
            ``y0(t, k)``; for a chain of ``S > 2`` stages, ``y_0(t)..y_{S-2}(t)``
            (every stage but the innermost, which responds to ``u(t)``).

        Returns
        -------
        float
            ``u(t, k)``.
        """
        t = self._order.next_sample(self.T, self._k)
        S, mem = self._S, self._mem
        if S == 2 and type(y) is float and self._screen is None and math.isfinite(y):
            values, runs = (y,), ()  # the common case, checked
        else:
            values, runs = self._screened(self._measured(y, t), 0, t)
        for i, x in enumerate(values):
            mem.set(i, t, x)
        u = u_free = self._law(t)
        if self._move is not None and math.isfinite(u):
            u = self._constrained(t, u)
        if not math.isfinite(u):
            for i in range(len(values)):
                mem.unset(i, t)  # as if this step had not been called
            raise SimulationError(
                f"u(t={t}, k={self.k}) is {u}: the measurements are too large for the law "
                "(overflow); the controller's memory is unchanged"
            )
        mem.set(S, t, u)
        self._u_free[t] = u_free
        self._commit(t)
        self._order.t, self._order.phase = t, "y1"
        if runs:
            self._screen.flag(runs, 0, t)
        return u

    def observe_inner(self, y: float, *, applied_u: float | None = None) -> None:
        """Take the innermost output ``y_{S-1}(t, k)``, measured after ``u(t, k)``.

        Parameters
        ----------
        y : float
            Innermost output at the current sample (``y1`` of a two-stage cascade).
        applied_u : float, optional
            The input the actuator really applied at ``t``, as for
            :meth:`report_applied` (given first, so that a model prediction of a bad
            ``y`` uses it).
        """
        order, mem = self._order, self._mem
        if order.phase != "y1":
            raise CallOrderError("observe_inner() must follow step() within a sample")
        S, t = self.stages, order.t
        commanded = mem.cl[S][mem.pad + t]
        if applied_u is not None:
            self.report_applied(applied_u)
        if type(y) is float and self._screen is None and math.isfinite(y):
            values, runs = (y,), ()
        else:
            try:
                value = _scalar(f"y{S - 1}", y, t, self.k, self._faults is None)
                values, runs = self._screened([value], S - 1, t)
            except SimulationError:
                mem.set(S, t, commanded)  # the memory is as before the call
                raise
        mem.set(S - 1, t, values[0])
        order.phase = "y0"
        if runs:
            self._screen.flag(runs, S - 1, t)

    def report_applied(self, u: float) -> None:
        """Store the input the actuator really applied at the current sample.

        When an actuator clips (or rate-limits) ``u(t, k)``, the law must integrate,
        along ``t`` and along ``k`` (34), the input that was applied, not the one it
        asked for: otherwise both integrals wind up. Call this after :meth:`step` and
        before the next one; the value replaces ``u(t, k)`` in the memory.

        Parameters
        ----------
        u : float
            The applied input ``u(t, k)``, finite.
        """
        order = self._order
        if order.phase == "idle" or order.t < 0:
            raise CallOrderError("report_applied() must follow step() within a sample")
        self._mem.set(self.stages, order.t, _scalar("applied u", u, order.t, self.k))

    @property
    def faults(self) -> FaultPolicy | None:
        """The bad-measurement policy (``None``: non-finite measurements raise)."""
        return self._faults

    @property
    def constraints(self) -> Constraints | None:
        """The constraints (``None``: unconstrained)."""
        return None if self._move is None else self._move.constraints

    @property
    def replaced(self) -> np.ndarray:
        """Which samples of the current (or last) batch the fault policy replaced.

        Shape ``(S, T + 1)``, a read-only copy; reset by :meth:`start_batch`.
        """
        if self._screen is None:
            return frozen(np.zeros((self.stages, self.T + 1), dtype=bool))
        return frozen(self._screen.replaced.copy())

    @property
    def constraint_status(self) -> np.ndarray:
        """How every sample's move of the current (or last) batch was obtained.

        :class:`~cascade_ilc.constraints.ConstraintStatus` codes, ``(T + 1,)`` ``int8``,
        read-only; reset by :meth:`start_batch`.
        """
        return frozen(self._status.copy())

    # -- constraints (constraints.py) -------------------------------------------------
    def _constrained(self, t: int, u_free: float) -> float:
        """``u(t, k)`` that meets the constraints; ``u_free`` when it already does."""
        mem, move = self._mem, self._move
        p = mem.pad + t
        cu, pu = mem.cl[self._S], mem.pl[self._S]
        base = cu[p - 1] + pu[p] - pu[p - 1]  # (34) without the move
        # the controller's own closed-form first move, the others from the collapsed law
        v_star = move.check(t, u_free - base, self._previous_all[t], mem.dk, p)
        if v_star is None:
            return u_free  # every bound met: status FREE, as set by start_batch
        v, status = move.project(t, v_star, mem.dk, p)
        self._status[t] = status
        if status == ConstraintStatus.CLIPPED:
            return move.clip(t, u_free)
        return u_free if v is None else float(base + v[0])

    # -- the end of a batch -----------------------------------------------------------
    def end_batch(self) -> BatchRecord:
        """Close batch ``k`` and make it the memory of batch ``k + 1``.

        With a learning filter in the design (``CascadeDesign.learning_filter``), the memory is
        the filtered record: every stored signal ``f`` is replaced by ``Q f``.

        Returns
        -------
        BatchRecord
            The batch just closed, as measured (before any filter).
        """
        order = self._order
        if order.phase == "idle":
            raise CallOrderError(
                f"end_batch() closes a batch in progress; batch {self.k} has not been started "
                "(call start_batch() first; end_batch() once per batch)"
            )
        if order.t != self.T or order.samples() != self.T + 1:
            raise CallOrderError(
                f"batch {self.k} is incomplete: {order.t + 1} of {self.T + 1} samples given"
            )
        self._mem.swap()
        closed = self.memory
        self._filter_memory()
        self._y0p_ext = self._mem.held(0, self.design.N)  # what the hooks read
        self._on_end_batch()
        self._load_previous()
        self._k += 1
        order.phase = "idle"
        return closed

    def abort_batch(self, *, learn: bool = False) -> int:
        """End batch ``k`` early (an aborted cycle).

        By default the aborted batch is not learned from: the memory stays the last
        complete batch, ``k`` does not advance (the next batch is run as batch ``k``
        again, learning from batch ``k - 1``) and :attr:`aborted` counts it. With
        ``learn=True`` its complete samples replace the memory's samples
        ``0..samples-1`` (the rest stay those of the previous batch) and ``k``
        advances, as after :meth:`end_batch` (with a learning filter, the spliced record
        is filtered); a batch with no complete sample is never learned from. The
        batch's signals stay readable in :attr:`current` until the next
        :meth:`start_batch`.

        Parameters
        ----------
        learn : bool, optional
            Learn from the samples given so far (default ``False``).

        Returns
        -------
        int
            The number of complete samples of the batch (``0..T``): ``t = 0..samples-1``
            had every output, and the input, given.
        """
        order = self._order
        if order.phase == "idle":
            raise CallOrderError("abort_batch() needs a batch in progress: call start_batch()")
        if not isinstance(learn, bool):
            raise SimulationError(f"learn must be True or False, got {learn!r}")
        samples = order.samples()
        order.phase = "idle"
        if learn and samples > 0:
            self._mem.splice(samples)
            self._filter_memory()  # a spliced memory is filtered like any other
            self._y0p_ext = self._mem.held(0, self.design.N)
            self._on_learn_partial(samples)
            self._load_previous()
            self._k += 1
        else:
            self._aborted += 1
        return samples

    @property
    def aborted(self) -> int:
        """How many batches were aborted without being learned from."""
        return self._aborted

    @property
    def current(self) -> BatchRecord:
        """The batch in progress as stored (replaced measurements, applied inputs).

        Samples not yet given are 0. After :meth:`abort_batch` it still holds the
        aborted batch, until :meth:`start_batch`; after :meth:`end_batch`, read
        :attr:`memory` instead.
        """
        p, S = self._mem.pad, self.stages
        return BatchRecord(self._mem.cur[:S, p:], self._mem.cur[S, p:])

    # -- persistence ------------------------------------------------------------------
    def state(self) -> LearningState:
        """What this controller has learned so far (between batches only).

        Returns
        -------
        LearningState
            The next batch's index, the last complete batch and, for the loop form, the
            outer ILC's reference.
        """
        self._order.idle(self.k, "state() is taken")
        return LearningState(self.k, self.memory, **self._extra_state())

    def restore(self, state: LearningState) -> None:
        """Continue from ``state``, as if this controller had run the batches before it.

        Only between batches. The controller's design and reference must be those the
        state was learned with (:mod:`cascade_ilc.store` checks that); its shapes are
        checked here.

        Parameters
        ----------
        state : LearningState
            From :meth:`state` of a controller of the same design and form.
        """
        self._order.idle(self.k, "restore()")
        if not isinstance(state, LearningState):
            raise SimulationError(f"state must be a LearningState, got {type(state).__name__}")
        S = self.stages
        if state.memory.stages != S or state.memory.T != self.T:
            raise SimulationError(
                f"state holds a batch of {state.memory.stages} stages and T = {state.memory.T}; "
                f"this controller has {S} stages and T = {self.T}"
            )
        extra = self._extra_state()
        for name in ("outer_ilc_reference", "feedforward"):
            value = getattr(state, name)
            if (value is None) != (name not in extra) or (
                value is not None and value.shape != extra[name].shape
            ):
                want = "none" if name not in extra else f"shape {extra[name].shape}"
                got = "none" if value is None else f"shape {value.shape}"
                raise SimulationError(f"state.{name}: {self.form} needs {want}, got {got}")
        self._store_memory(state.memory)
        self._load_previous()
        self._restore_extra(state)
        self._k = state.k

    def _extra_state(self) -> dict[str, np.ndarray]:
        """Memory beyond the last batch that a subclass learns (none here)."""
        return {}

    def _restore_extra(self, state: LearningState) -> None:
        """Take that memory back from ``state``."""


class IntegratedController(BatchController):
    """Solution 2 as the integrated law (33), applied through (34).

    ``ΔkΔt u(t,k) = K1 [G0'Q (y_r - F0 - H0) - (G0'QG0 + R) F1]`` and
    ``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + ΔkΔt u(t,k)``. For a chain of ``S``
    stages the bracket is ``Π_0'Q (y_r - y0(., k-1)) - sum_j Π_j' P_j F_j``
    (docs/multistage.md), of which (33) is the case ``S = 2``.

    Parameters
    ----------
    design : CascadeDesign
        From :func:`cascade_ilc.design.design_cascade`.
    reference : array_like
        ``y_r(0..T)``.
    initial_batch : BatchRecord, optional
        Recorded batch 0; zeros when omitted.
    observed : sequence of int, optional
        The process stage each design stage reads (see :class:`BatchController`).
    constraints : Constraints, optional
        Bounds on ``u``, ``Δt u`` and the intermediate variables (see
        :class:`BatchController`).
    faults : FaultPolicy, optional
        Bad-measurement policy (see :class:`BatchController`).
    """

    design_kind: ClassVar[type] = CascadeDesign
    form: ClassVar[str] = "the integrated law (33)"


class LoopController(BatchController):
    """Solution 2 as cascaded loops: outer ILC (41), outer feedback (40), inner (38).

    - (41) ``y_r0(t,k) = y_r0(t,k-1) + e(t+1..t+N, k-1)``
    - (40) ``y_r1(t,k) = L [y_r0(t,k) - K01 y1(t-m0+1..t-1,k) - K02 y0(t-n0+1..t,k)]``
    - (38) ``Δt u(t,k) = K10 [y_r1(t,k) - K11 Δt u(t-m1..t-1,k) - K12 y1(t-n1-1..t-1,k)]``

    For a chain of ``S`` stages there is one feedback loop per stage,
    ``y_r,j = L_j (y_r,j-1 - F_{j-1})``, and (38) closes the innermost: ``S + 1`` loops
    with the outer ILC (docs/multistage.md).

    With batch 0 zero and ``y_r0(., 0) = 0`` this gives the same ``u`` as the
    integrated law (docs/conventions.md, "The same law, three loops"). When a recorded
    batch 0 is handed in, a fixed
    feed-forward ``c(t)`` (what (38) cannot explain of batch 0's ``Δt u``) is added to
    (38), which keeps the equality exact: it is batch-invariant, so ``Δk`` removes it.
    When the stored input differs from the loops' (a constraint, or an actuator that
    clipped it, :meth:`report_applied`), ``c(t)`` takes up the difference at the end
    of the batch, so the loops again explain the applied ``Δt u`` and the equality
    with the integrated law stays exact (no windup of the outer ILC (41)).

    Parameters
    ----------
    design : CascadeDesign
        From :func:`cascade_ilc.design.design_cascade`; every ``P_j`` (``G0'QG0 + R``
        for two stages) must be non-singular.
    reference : array_like
        ``y_r(0..T)``.
    initial_batch : BatchRecord, optional
        Recorded batch 0; zeros when omitted.
    observed : sequence of int, optional
        The process stage each design stage reads (see :class:`BatchController`).
    constraints : Constraints, optional
        Bounds on ``u``, ``Δt u`` and the intermediate variables (see
        :class:`BatchController`).
    faults : FaultPolicy, optional
        Bad-measurement policy (see :class:`BatchController`).
    """

    design_kind: ClassVar[type] = CascadeDesign
    form: ClassVar[str] = "the loop form (35)-(41)"
    eager_arrays: ClassVar[bool] = True

    def __init__(
        self,
        design: CascadeDesign,
        reference: Any,
        initial_batch: BatchRecord | None = None,
        *,
        observed: Sequence[int] | None = None,
        constraints: Constraints | None = None,
        faults: FaultPolicy | None = None,
    ):
        if isinstance(design, CascadeDesign) and design.L is None:
            raise DesignError(
                "the loop form (35)-(41) needs G0'QG0 + R (every P_j) to be non-singular; it "
                "is singular for these weights (use beta > 0, or the integrated law)"
            )
        super().__init__(
            design,
            reference,
            initial_batch,
            observed=observed,
            constraints=constraints,
            faults=faults,
        )
        N = design.N
        self._yr0_prev = np.zeros((self.T + 1, N))
        self._yr0_cur = np.zeros((self.T + 1, N))
        self._c = np.zeros(self.T + 1)
        if initial_batch is not None:
            self._c = self._feedforward(self._yr0_prev)  # (38) on batch 0, y_r0(., 0) = 0

    def _feedforward(self, yr0: np.ndarray) -> np.ndarray:
        """``c(t)``: what (38) with ``y_r0`` cannot explain of the stored record's ``Δt u``.

        A record the loops did not produce (a recorded batch 0, or a batch after the
        learning filter) is thereby made consistent with them: ``c`` is added to (38) in
        the next batch, so that the loop form stays equal to the integrated law.
        """
        batch, S = self._prev, self.stages
        return np.array(
            [
                np.diff(self._win(batch[S], t, 2))[0] - self._loops(t, yr0[t], batch)
                for t in range(self.T + 1)
            ]
        )

    def _loops(self, t: int, yr0: np.ndarray, batch: np.ndarray) -> float:
        """``Δt u(t)`` from the feedback loops, given the outer ILC's ``y_r0(t)``."""
        d = self.design
        r = yr0
        for j, L in enumerate(d.L):
            r = L @ (r - self._free(j, t, batch))  # (40), one loop per stage
        return float(d.K10 @ (r - self._free(len(d.L), t, batch)))  # (38)

    def _outer_ilc(self, t: int) -> np.ndarray:
        e_prev = self._future(self._yr_ext, t) - self._future(self._y0p_ext, t)
        return self._yr0_prev[t] + e_prev  # (41)

    def _law(self, t: int) -> float:
        with np.errstate(over="ignore", invalid="ignore"):  # step() refuses what overflows
            dtu = self._loops(t, self._outer_ilc(t), self._cur) + self._c[t]
            return float(self._cur[self.stages, self._pad + t - 1] + dtu)

    def _commit(self, t: int) -> None:
        self._yr0_cur[t] = self._outer_ilc(t)

    def _on_end_batch(self) -> None:
        self._yr0_prev, self._yr0_cur = self._yr0_cur, self._yr0_prev
        q = self.design.learning_filter
        if q is not None:
            # the outer ILC's memory (41) is filtered like the record, and c(t) is derived
            # afresh from the filtered record (which also accounts for the applied inputs)
            self._yr0_prev[:] = q.apply(self._yr0_prev, axis=0)
            self._c = self._feedforward(self._yr0_prev)
            return
        # Applied-input feedback: where the stored u differs from the loops' u (a
        # constraint, a saturating actuator), c(t) absorbs the difference, so that
        # (38) on this batch gives the Δt u that was applied and the loop form stays
        # the integrated law (33) exactly; it adds 0 when nothing was changed.
        self._c = self._c + (self._prev[self.stages, self._pad :] - self._u_free)

    def _on_learn_partial(self, samples: int) -> None:
        self._yr0_prev[:samples] = self._yr0_cur[:samples]
        # The memory is now spliced from two batches: (38) evaluated on it, near the
        # seam, is not what either batch applied; c(t) is set afresh so that the loops
        # explain the memory's Δt u at every t (as for a recorded batch 0).
        self._c = self._feedforward(self._yr0_prev)

    def _extra_state(self) -> dict[str, np.ndarray]:
        return {"outer_ilc_reference": frozen(self._yr0_prev), "feedforward": frozen(self._c)}

    def _restore_extra(self, state: LearningState) -> None:
        self._yr0_prev[:] = state.outer_ilc_reference
        self._c = np.array(state.feedforward)

    @property
    def outer_ilc_reference(self) -> np.ndarray:
        """``y_r0(t, k-1)`` for every ``t``, shape ``(T + 1, N)`` (a read-only copy)."""
        return frozen(self._yr0_prev)


class BaselineController(BatchController):
    """Solution 1: the non-cascade 2D-GPILC of ref. [11] (docs/conventions.md).

    ``Δk ŷ0(t+1..t+N) = G ΔkΔt u + F`` from ``Δt A Δk y0 = B ΔkΔt u``, the first move
    of the minimizer of (49), and ``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + ΔkΔt u``.
    It reads only ``y0``: :meth:`observe_inner` is optional, and other outputs given to
    it are checked and kept in the batch record but do not enter the law.

    Parameters
    ----------
    design : BaselineDesign
        From :func:`cascade_ilc.design.design_baseline`.
    reference : array_like
        ``y_r(0..T)``.
    initial_batch : BatchRecord, optional
        Recorded batch 0; zeros when omitted.
    stages : int, optional
        Number of stages of the process, whose outputs are recorded (default 2).
    constraints : Constraints, optional
        Bounds on ``u`` and ``Δt u`` (Solution 1 has no model of the intermediate
        variables: output bounds are refused).
    faults : FaultPolicy, optional
        Bad-measurement policy; ``"predict"`` uses the series model (48) for ``y0``
        and holds the other outputs, which the law does not read.
    """

    needs_inner: ClassVar[bool] = False

    design_kind: ClassVar[type] = BaselineDesign
    form: ClassVar[str] = "Solution 1"

    def __init__(
        self,
        design: BaselineDesign,
        reference: Any,
        initial_batch: BatchRecord | None = None,
        *,
        stages: int = 2,
        constraints: Constraints | None = None,
        faults: FaultPolicy | None = None,
    ):
        if isinstance(stages, bool) or not isinstance(stages, int | np.integer) or stages < 2:
            raise SimulationError(f"stages must be an integer >= 2, got {stages!r}")
        self._stages = int(stages)
        super().__init__(design, reference, initial_batch, constraints=constraints, faults=faults)

    @property
    def stages(self) -> int:
        """Number of stages ``S`` whose outputs are recorded."""
        return self._stages
