"""The constraint projection a controller composes: its move at every sample, bounded.

The QP itself, its rows and right-hand sides are :class:`~cascade_ilc.constraints.ConstrainedMove`;
this part holds what a controller adds to it: the previous batch's part of every move
of the horizon (``E e(t+1..t+N, k-1)`` of every row of the collapsed law), the status of
every sample of the current batch, and how ``u(t, k)`` follows from the projected move
by (34).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..constraints import ConstrainedMove, Constraints, ConstraintStatus
from ..exceptions import DesignError
from ..law import StepLaw
from ..memory import SignalMemory


class BoundedMove:
    """The constrained step of one controller (``None`` of :meth:`of` when unconstrained).

    Parameters
    ----------
    move : ConstrainedMove
        The design's QP over the horizon.
    T : int
        Last sample index of a batch.
    """

    def __init__(self, move: ConstrainedMove, T: int):
        self.move = move
        self.status = np.zeros(T + 1, dtype=np.int8)
        self.previous: list = []  # per t, every row of E e(t+1..t+N, k-1)

    @classmethod
    def of(cls, constraints: Any, design: Any, T: int, rows: tuple, S: int) -> BoundedMove | None:
        """The part for ``constraints`` (checked), or ``None`` when nothing is bounded."""
        if constraints is not None and not isinstance(constraints, Constraints):
            raise DesignError(
                f"constraints must be Constraints or None, got {type(constraints).__name__}"
            )
        if constraints is None:
            return None
        move = ConstrainedMove(constraints, design, T, observed=rows, u_row=S)
        return None if constraints.empty else cls(move, T)

    def load(self, step_law: StepLaw, error: np.ndarray, T: int, mem: SignalMemory) -> None:
        """Everything fixed by the previous batch (now in ``mem.prev``), for every ``t``."""
        self.previous = step_law.previous_batch(error, T, every=True)
        self.move.load(mem.prev, mem.pad)

    def apply(self, t: int, u_free: float, mem: SignalMemory, S: int) -> float:
        """``u(t, k)`` that meets the constraints; ``u_free`` when it already does."""
        move = self.move
        p = mem.pad + t
        cu, pu = mem.cl[S], mem.pl[S]
        base = cu[p - 1] + pu[p] - pu[p - 1]  # (34) without the move
        # the controller's own closed-form first move, the others from the collapsed law
        v_star = move.check(t, u_free - base, self.previous[t], mem.dk, p)
        if v_star is None:
            return u_free  # every bound met: status FREE, as set by start_batch
        v, status = move.project(t, v_star, mem.dk, p)
        self.status[t] = status
        if status == ConstraintStatus.CLIPPED:
            return move.clip(t, u_free)
        return u_free if v is None else float(base + v[0])
