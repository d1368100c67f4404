"""The constraint projection a controller composes: its move at every sample, bounded.

The QP itself, its rows and right-hand sides are :class:`~cascade_ilc.constraints.ConstrainedMove`;
this part holds what a controller adds to it: the previous batch's part of every move
of the horizon (``E e(t+1..t+N, k-1)`` of every row of the collapsed law), handed to
the move when a batch closes. The sample itself (the bounds checked, the QP when one
is broken, ``u(t, k)`` from the projected move by (34) and the sample's status) is the
move's generated :attr:`ConstrainedMove.step`, called directly as :attr:`BoundedMove.apply`;
for a controller whose law is the collapsed one (``BatchController._law``), the law and the
check in one generated function, :attr:`ConstrainedMove.sample`, as :attr:`BoundedMove.sample`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..constraints import ConstrainedMove, Constraints
from ..exceptions import DesignError
from ..law import StepLaw
from ..memory import SignalMemory


class BoundedMove:
    """The constrained step of one controller (``None`` of :meth:`of` when unconstrained).

    Parameters
    ----------
    move : ConstrainedMove
        The design's QP over the horizon.
    fused : bool, optional
        Whether the controller's law is ``BatchController._law``, which
        :attr:`ConstrainedMove.sample` computes itself (then :attr:`sample` is set).

    Attributes
    ----------
    apply : callable
        ``apply(t, u_free, mem, S)``: ``u(t, k)`` that meets the constraints, ``u_free``
        (the closed form) itself when it already does (:attr:`ConstrainedMove.step`).
    sample : callable or None
        ``sample(t, mem)``: the same ``u(t, k)``, the closed form computed inside
        (:attr:`ConstrainedMove.sample`); ``None`` unless ``fused``.
    status : numpy.ndarray
        The :class:`~cascade_ilc.constraints.ConstraintStatus` of every sample of the
        batch (the move's own array).
    """

    def __init__(self, move: ConstrainedMove, fused: bool = False):
        self.move, self.fused = move, fused
        self.status = move.status
        self.apply = move.step
        self.sample = move.sample if fused else None

    def __getstate__(self) -> dict:
        """Pickled without :attr:`apply` and :attr:`sample` (the move's generated functions)."""
        state = dict(self.__dict__)
        state.pop("apply")
        state.pop("sample")
        return state

    def __setstate__(self, state: dict) -> None:
        """Restore a pickled instance; :attr:`apply` and :attr:`sample` are the move's.

        The move restores its own table of what the loaded batch fixes, and its status
        array is :attr:`status` (one object in the pickle).
        """
        self.__dict__.update(state)
        self.apply = self.move.step
        self.sample = self.move.sample if self.fused else None

    @classmethod
    def of(
        cls, constraints: Any, design: Any, T: int, rows: tuple, S: int, fused: bool = False
    ) -> BoundedMove | None:
        """The part for ``constraints`` (checked), or ``None`` when nothing is bounded."""
        if constraints is not None and not isinstance(constraints, Constraints):
            raise DesignError(
                f"constraints must be Constraints or None, got {type(constraints).__name__}"
            )
        if constraints is None:
            return None
        move = ConstrainedMove(constraints, design, T, observed=rows, u_row=S)
        return None if constraints.empty else cls(move, fused)

    def load(
        self, step_law: StepLaw, error: np.ndarray, T: int, mem: SignalMemory, first: list
    ) -> None:
        """Everything fixed by the previous batch (now in ``mem.prev``), for every ``t``.

        ``error``: ``e = y_r - y0(., k-1)`` held beyond ``T``; ``first``: the
        controller's ``E e(t+1..t+N, k-1)`` (first row), for :attr:`sample`.
        """
        every = step_law.previous_batch(error, T, every=True)  # E e(t+1..t+N, k-1), every row
        self.move.load(mem.prev, mem.pad, every, first)
