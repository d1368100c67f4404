"""The common part of every step-by-step controller, composed of small parts."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from .._arrays import check_size, read_only
from ..constraints import Constraints, ConstraintStatus
from ..exceptions import DesignError, SimulationError
from ..faults import BatchAborted, FaultPolicy, PolicyAbort
from ..law import StepLaw
from ..memory import SignalMemory
from ._bounded import BoundedMove
from ._call_order import CallOrder
from ._measurements import fault_screen, measured_outputs, observed_rows, scalar
from ._records import BatchRecord, LearningState, as_reference, check_record, check_state
from ._windows import MatrixWindows

__all__ = ["BatchController"]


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
    - the checks of every measurement and the fault screening
      (:class:`~cascade_ilc.faults.FaultScreen`), the constraint projection
      (``_bounded.BoundedMove`` around :class:`~cascade_ilc.constraints.ConstrainedMove`)
      and the windows the matrix forms read (``_windows.MatrixWindows``);
    - the learning state (:meth:`state`, :meth:`restore`, checked by
      :class:`LearningState`).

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
        self._rows = observed_rows(observed, len(design.predictors))
        self._design = design
        self._reference = as_reference(reference)
        S, T = self.stages, self.T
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
        self._order = CallOrder(self.needs_inner)
        self._k = 1
        self._windows = MatrixWindows(self._mem, design, self._rows, S)
        self._machine_options(constraints, faults)
        if initial_batch is not None:
            check_record(initial_batch, S, T)
            self._store_memory(initial_batch)
            self._filter_memory()
        self._load_previous()

    def _machine_options(self, constraints: Any, faults: Any) -> None:
        """Constraints, fault policy and their per-sample flags (docs/real_machine.md)."""
        S, T, d = self.stages, self.T, self.design
        fused = type(self)._law is BatchController._law  # the law the move can compute
        self._bounded = BoundedMove.of(constraints, d, T, self._rows, S, fused)
        self._faults, self._screen = faults, fault_screen(faults, d, S, T, self._rows)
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

    def _store_memory(self, record: BatchRecord) -> None:
        """Make ``record`` the previous batch (then :meth:`_load_previous`)."""
        S, p = self.stages, self._mem.pad
        self._mem.prev[:S, p:] = record.y
        self._mem.prev[S, p:] = record.u

    def _load_previous(self) -> None:
        """The previous batch is in ``prev``: what it fixes is due when the next batch starts.

        Computed by :meth:`start_batch` (:meth:`_fixed_by_previous`), not here: a
        controller built or restored only to hand its memory to the compiled engine
        never needs it.
        """
        self._loaded = False

    def _fixed_by_previous(self) -> None:
        """Everything fixed by the previous batch, once it is in ``prev``.

        ``E e(t+1..t+N, k-1)`` of the law (and of the bounded quantities) for every
        ``t`` of the next batch.
        """
        mem = self._mem
        mem.reload()
        N, yr = self.design.N, self.reference
        with np.errstate(over="ignore", invalid="ignore"):  # step() refuses what overflows
            e = np.concatenate([yr, np.full(N, yr[-1])]) - mem.held(0, N)  # both held beyond T
        self._windows.error_ext = e
        self._previous = self._step_law.previous_batch(e, self.T)
        if self._bounded is not None:
            self._bounded.load(self._step_law, e, self.T, mem, self._previous)
        self._loaded = True  # last: a step that raised above computes it all again

    # -- hooks ------------------------------------------------------------------------
    def _law(self, t: int) -> float:
        """``u(t, k)`` from the collapsed law (32), integrated by (34)."""
        mem = self._mem
        p = mem.pad + t
        cu, pu = mem.cl[self._S], mem.pl[self._S]
        # (34): u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + ΔkΔt u(t,k)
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

    # -- the step-by-step interface ---------------------------------------------------
    @property
    def memory(self) -> BatchRecord:
        """The previous batch, from which the current batch learns."""
        return self._record(self._mem.prev)

    def start_batch(self) -> None:
        """Begin batch ``k``: every signal of the new batch starts from rest."""
        self._order.begin(self.k)
        if not self._loaded:
            self._fixed_by_previous()
        self._mem.clear()
        if self._screen is not None:
            self._screen.clear()
        if self._bounded is not None:
            self._bounded.status[:] = ConstraintStatus.FREE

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
            values, runs = self._screened(
                measured_outputs(y, S, t, self.k, self._faults is None), 0, t
            )
        for i, x in enumerate(values):
            mem.set(i, t, x)
        bounded = self._bounded
        sample = None if bounded is None else bounded.sample
        if sample is None:
            u = u_free = self._law(t)
            if bounded is not None and math.isfinite(u):
                u = bounded.apply(t, u, mem, S)
        else:  # _law and apply in one generated function (ConstrainedMove.sample)
            u = sample(t, mem)
        if not math.isfinite(u):
            for i in range(len(values)):
                mem.unset(i, t)  # as if this step had not been called
            raise SimulationError(
                f"u(t={t}, k={self.k}) is {u}: the measurements are too large for the law "
                "(overflow); the controller's memory is unchanged"
            )
        mem.set(S, t, u)
        if sample is None:
            self._u_free[t] = u_free  # (read by the loop form, never fused)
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
        t, mem, S = self._order.inner(), self._mem, self.stages
        commanded = mem.cl[S][mem.pad + t]
        if applied_u is not None:
            self.report_applied(applied_u)
        if type(y) is float and self._screen is None and math.isfinite(y):
            values, runs = (y,), ()
        else:
            try:
                value = scalar(f"y{S - 1}", y, t, self.k, self._faults is None)
                values, runs = self._screened([value], S - 1, t)
            except SimulationError:
                mem.set(S, t, commanded)  # the memory is as before the call
                raise
        mem.set(S - 1, t, values[0])
        self._order.phase = "y0"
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
        t = self._order.applied()
        self._mem.set(self.stages, t, scalar("applied u", u, t, self.k))

    @property
    def faults(self) -> FaultPolicy | None:
        """The bad-measurement policy (``None``: non-finite measurements raise)."""
        return self._faults

    @property
    def constraints(self) -> Constraints | None:
        """The constraints (``None``: unconstrained)."""
        return None if self._bounded is None else self._bounded.move.constraints

    @property
    def replaced(self) -> np.ndarray:
        """Which samples of the current (or last) batch the fault policy replaced.

        Shape ``(S, T + 1)``, a read-only copy; reset by :meth:`start_batch`.
        """
        if self._screen is None:
            return read_only(np.zeros((self.stages, self.T + 1), dtype=bool))
        return read_only(self._screen.replaced.copy())

    @property
    def constraint_status(self) -> np.ndarray:
        """How every sample's move of the current (or last) batch was obtained.

        :class:`~cascade_ilc.constraints.ConstraintStatus` codes, ``(T + 1,)`` ``int8``,
        read-only; reset by :meth:`start_batch`.
        """
        if self._bounded is None:
            return read_only(np.zeros(self.T + 1, dtype=np.int8))
        return read_only(self._bounded.status.copy())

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
        self._order.close(self.T, self.k)
        self._mem.swap()
        closed = self.memory
        self._filter_memory()
        self._on_end_batch()
        self._load_previous()
        self._k += 1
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
        if self._order.phase != "idle" and not isinstance(learn, bool):
            raise SimulationError(f"learn must be True or False, got {learn!r}")
        samples = self._order.abort()
        if learn and samples > 0:
            self._mem.splice(samples)
            self._filter_memory()  # a spliced memory is filtered like any other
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
        return self._record(self._mem.cur)

    def _record(self, rows: np.ndarray) -> BatchRecord:
        """A batch's padded signal rows as a :class:`BatchRecord`."""
        p, S = self._mem.pad, self.stages
        return BatchRecord(rows[:S, p:], rows[S, p:])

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
        check_state(state, self.stages, self.T, self._extra_state(), self.form)
        self._store_memory(state.memory)
        self._load_previous()
        self._restore_extra(state)
        self._k = state.k

    def _memory_rows(self) -> np.ndarray:
        """The previous batch's rows ``y_0..y_{S-1}, u`` over ``t = 0..T`` (a read-only copy).

        What :attr:`memory` holds, without checking it again (the engine's hand-off).
        """
        return read_only(self._mem.prev[:, self._mem.pad :].copy())

    def _take_memory(self, k: int, rows: np.ndarray) -> None:
        """Continue as batch ``k`` from ``rows`` (``y_0..y_{S-1}, u``, ``(S + 1, T + 1)``).

        :meth:`restore` for the compiled engine's hand-back, which built ``rows`` itself:
        nothing is checked again. Only for a controller without memory beyond the last
        batch (:meth:`_extra_state` empty, as the engine's controllers).
        """
        self._order.idle(self.k, "restore()")
        self._mem.prev[:, self._mem.pad :] = rows
        self._load_previous()
        self._k = k

    def _extra_state(self) -> dict[str, np.ndarray]:
        """Memory beyond the last batch that a subclass learns (none here)."""
        return {}

    def _restore_extra(self, state: LearningState) -> None:
        """Take that memory back from ``state``."""
