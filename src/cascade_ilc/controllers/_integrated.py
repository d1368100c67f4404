"""Solution 2 as the integrated law (33), applied through (34)."""

from __future__ import annotations

from typing import ClassVar

from ..design import CascadeDesign
from ._base import BatchController

__all__ = ["IntegratedController"]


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
