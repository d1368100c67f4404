"""Regressor windows of the matrix forms: what the loop form (35)-(41) reads at a sample.

The integrated law is evaluated from the collapsed law (:class:`~cascade_ilc.law.StepLaw`);
the loop form, and the matrix-form reference the tests compare against, read the
predictors' windows instead: past blocks of a batch's signals or of their batch
increments, and the previous batch's error over the horizon.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..memory import SignalMemory
from ..prediction import BandedPredictor


class MatrixWindows:
    """The windows of one controller's memory, as the matrix forms read them.

    Parameters
    ----------
    mem : SignalMemory
        The controller's memory (read, never written).
    design : CascadeDesign or BaselineDesign
        Its predictors and horizon ``N``.
    rows : tuple of int
        The memory row each design stage reads.
    stages : int
        ``S``: row ``S`` of the memory is ``u``.

    Attributes
    ----------
    error_ext : numpy.ndarray
        ``y_r - y0(., k-1)`` over ``0..T + N``, held beyond ``T``: set by the controller
        when a batch closes.
    """

    def __init__(self, mem: SignalMemory, design: Any, rows: tuple, stages: int):
        self.mem, self.design, self.rows, self.stages = mem, design, rows, stages
        self.error_ext = np.zeros(mem.T + 1 + design.N)

    def win(self, sig: np.ndarray, last: int, count: int) -> np.ndarray:
        """``sig(last-count+1 .. last)``, oldest first."""
        return self.mem.win(sig, last, count)

    def dk(self, row: int, last: int, count: int) -> np.ndarray:
        """Batch increment ``Δk f(last-count+1 .. last)`` of signal row ``row``."""
        return self.mem.dk_window(row, last, count)

    def dkdt_u(self, last: int, count: int) -> np.ndarray:
        """``ΔkΔt u(last-count+1 .. last)``."""
        return self.mem.dkdt(self.stages, last, count)

    @staticmethod
    def past(pred: BandedPredictor, t: int) -> tuple[tuple[int, int], tuple[int, int]]:
        """(last, count) of the past w and x blocks of a predictor at time ``t``."""
        return (t + pred.shift - 1, pred.n_w_past), (t + pred.x_shift - 1, pred.n_x_past)

    def free(self, j: int, t: int, batch: np.ndarray | None) -> np.ndarray:
        """Free response of stage ``j``'s predictor at ``t``.

        With ``batch=None`` it reads batch increments (``F_j`` of (21), (24)); given a
        batch's signal rows it reads that batch's own signals, as the loops (38)-(40)
        do (for the innermost stage, ``x = Δt u``).
        """
        pred = self.design.predictors[j]
        (wl, wc), (xl, xc) = self.past(pred, t)
        last_stage = j == len(self.design.predictors) - 1
        w_row = self.rows[j]
        x_row = self.stages if last_stage else self.rows[j + 1]  # u drives the innermost
        if batch is None:
            w = self.dk(w_row, wl, wc)
            x = self.dkdt_u(xl, xc) if last_stage else self.dk(x_row, xl, xc)
        else:
            w = self.win(batch[w_row], wl, wc)
            x = self.win(batch[x_row], xl, xc + last_stage)
            x = np.diff(x) if last_stage else x
        return pred._free_response(w, x)

    def error(self, t: int) -> np.ndarray:
        """``e(t+1 .. t+N, k-1) = y_r - y0(., k-1)``, both held beyond ``T``."""
        return self.error_ext[t + 1 : t + 1 + self.design.N]
