"""Solution 1: the non-cascade 2D-GPILC of ref. [11], step by step."""

from __future__ import annotations

from typing import Any, ClassVar

from .._arrays import integer
from ..constraints import Constraints
from ..design import BaselineDesign
from ..exceptions import SimulationError
from ..faults import FaultPolicy
from ._base import BatchController
from ._records import BatchRecord

__all__ = ["BaselineController"]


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
        self._stages = integer("stages", stages, SimulationError, minimum=2)
        super().__init__(design, reference, initial_batch, constraints=constraints, faults=faults)

    @property
    def stages(self) -> int:
        """Number of stages ``S`` whose outputs are recorded."""
        return self._stages
