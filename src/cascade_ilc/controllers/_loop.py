"""Solution 2 as cascaded loops: outer ILC (41), outer feedback (40), inner (38)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from .._arrays import frozen
from ..constraints import Constraints
from ..design import CascadeDesign
from ..exceptions import DesignError
from ..faults import FaultPolicy
from ._base import BatchController
from ._records import BatchRecord, LearningState

__all__ = ["LoopController"]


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
        batch, S = self._mem.prev, self.stages
        return np.array(
            [
                np.diff(self._windows.win(batch[S], t, 2))[0] - self._loops(t, yr0[t], batch)
                for t in range(self.T + 1)
            ]
        )

    def _loops(self, t: int, yr0: np.ndarray, batch: np.ndarray) -> float:
        """``Δt u(t)`` from the feedback loops, given the outer ILC's ``y_r0(t)``."""
        d, free = self.design, self._windows.free
        r = yr0
        for j, L in enumerate(d.L):
            r = L @ (r - free(j, t, batch))  # (40), one loop per stage
        return float(d.K10 @ (r - free(len(d.L), t, batch)))  # (38)

    def _outer_ilc(self, t: int) -> np.ndarray:
        return self._yr0_prev[t] + self._windows.error(t)  # (41)

    def _law(self, t: int) -> float:
        with np.errstate(over="ignore", invalid="ignore"):  # step() refuses what overflows
            cur = self._mem.cur
            dtu = self._loops(t, self._outer_ilc(t), cur) + self._c[t]
            return float(cur[self.stages, self._mem.pad + t - 1] + dtu)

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
        self._c = self._c + (self._mem.prev[self.stages, self._mem.pad :] - self._u_free)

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
