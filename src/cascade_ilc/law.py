"""The control law (33) collapsed to fixed coefficient vectors over its regressors.

Once a design is made, the minimizer (32) of the 2D cost at ``(t, k)`` is a fixed
linear combination of a few regressors: the previous batch's tracking error over the
horizon, the batch increments of every measured output over a short past window, and
the past 2D input increments::

    v(t, k) = E e(t+1..t+N, k-1)
              + sum_i  Y_i Δk y_i(t+o_i-p_i+1 .. t+o_i, k)
              + U ΔkΔt u(t-q .. t-1, k)

``v`` holds the ``M`` moves ``ΔkΔt u(t..t+M-1, k)`` of the unconstrained optimum; its
first entry is applied through (34). ``e = y_r - y0(., k-1)`` is held beyond ``T``
(docs/conventions.md, "Signals and time"). Stage ``i`` is measured before ``u(t)`` is
computed (``o_i = 0``) unless
it is the innermost stage of a cascade (``o_i = -1``). The coefficients are computed
once in :mod:`cascade_ilc.design`, from ``G``, ``K``, ``F0``, ``H0`` and ``F1`` of the
paper, and every fast path (engine, analysis, constraints) reads them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._arrays import finite_matrix, frozen
from .exceptions import DesignError
from .prediction import BandedPredictor

__all__ = ["CollapsedLaw"]


@dataclass(frozen=True, eq=False)
class CollapsedLaw:
    """Coefficients of the unconstrained optimum over its regressors (read-only arrays).

    Attributes
    ----------
    error : numpy.ndarray
        ``E``, shape ``(M, N)``: multiplies ``y_r(t+1..t+N) - y0(t+1..t+N, k-1)``.
    outputs : tuple of numpy.ndarray
        ``Y_i``, shape ``(M, p_i)``, one per stage the law reads (outermost first):
        multiplies ``Δk y_i(t+o_i-p_i+1 .. t+o_i)``, oldest first. The baseline reads
        ``y0`` only.
    output_last : tuple of int
        ``o_i``: ``0`` when ``y_i(t)`` is measured before ``u(t)``, ``-1`` for the
        innermost stage of a cascade.
    moves : numpy.ndarray
        ``U``, shape ``(M, q)``: multiplies ``ΔkΔt u(t-q .. t-1)``, oldest first.
    hessian : numpy.ndarray
        ``H``, ``M x M``, positive definite: the cost is ``½ v'Hv - v'H v*`` plus a
        constant, so a constrained move solves ``min ½ (v - v*)' H (v - v*)``.
    """

    error: np.ndarray
    outputs: tuple[np.ndarray, ...]
    output_last: tuple[int, ...]
    moves: np.ndarray
    hessian: np.ndarray

    def __post_init__(self) -> None:
        error = finite_matrix("error", self.error, None, None, DesignError)
        M = error.shape[0]
        outputs, last = self.outputs, self.output_last
        if not isinstance(outputs, tuple | list) or not isinstance(last, tuple | list):
            raise DesignError("outputs and output_last must be tuples, one entry per stage read")
        if len(last) != len(outputs) or not all(
            isinstance(o, int) and not isinstance(o, bool) and o in (0, -1) for o in last
        ):
            raise DesignError(
                f"output_last must hold 0 or -1 for each of the {len(outputs)} outputs, "
                f"got {last!r}"
            )
        object.__setattr__(self, "error", error)
        object.__setattr__(
            self,
            "outputs",
            tuple(
                finite_matrix(f"outputs[{i}]", c, M, None, DesignError)
                for i, c in enumerate(outputs)
            ),
        )
        object.__setattr__(self, "output_last", tuple(last))
        object.__setattr__(self, "moves", finite_matrix("moves", self.moves, M, None, DesignError))
        object.__setattr__(
            self, "hessian", finite_matrix("hessian", self.hessian, M, M, DesignError)
        )

    @property
    def N(self) -> int:
        """Prediction horizon."""
        return self.error.shape[1]

    @property
    def M(self) -> int:
        """Control horizon (number of moves)."""
        return self.error.shape[0]

    @property
    def window(self) -> int:
        """Longest past window any regressor reads."""
        return max([self.moves.shape[1], *(c.shape[1] for c in self.outputs)])

    def moves_at(
        self, error: np.ndarray, outputs: tuple[np.ndarray, ...], moves: np.ndarray
    ) -> np.ndarray:
        """Evaluate the ``M`` moves ``v*`` from the regressors.

        Parameters
        ----------
        error : numpy.ndarray
            ``y_r(t+1..t+N) - y0(t+1..t+N, k-1)``.
        outputs : tuple of numpy.ndarray
            ``Δk y_i`` over each stage's window, oldest first.
        moves : numpy.ndarray
            ``ΔkΔt u(t-q .. t-1)``, oldest first.

        Returns
        -------
        numpy.ndarray
            ``v*``, length ``M``.
        """
        v = self.error @ error + self.moves @ moves
        for coef, window in zip(self.outputs, outputs, strict=True):
            v = v + coef @ window
        return v


def _embed(width: int, block: np.ndarray) -> np.ndarray:
    """Place ``block``'s columns at the end (newest) of a ``width``-column window."""
    out = np.zeros((block.shape[0], width))
    if block.shape[1]:
        out[:, width - block.shape[1] :] = block
    return out


def collapse(
    K: np.ndarray,
    predictors: tuple[BandedPredictor, ...],
    weights_on_free: tuple[np.ndarray, ...],
    error_weight: np.ndarray,
    hessian: np.ndarray,
) -> CollapsedLaw:
    """Collapse ``v* = K [E0 e - sum_j W_j F_j]`` onto the regressors.

    ``F_j = Fw_j w_j + Fx_j x_j`` is the free response of stage ``j``: ``w_j = Δk y_j``
    and ``x_j = Δk y_{j+1}`` (``ΔkΔt u`` for the last). The stage's own ``w`` and the
    ``x`` of the stage above read the same output; their windows end together.

    Parameters
    ----------
    K : numpy.ndarray
        ``M x N`` gain of (32).
    predictors : tuple of BandedPredictor
        Stacked equations, outermost first.
    weights_on_free : tuple of numpy.ndarray
        ``W_j`` (``N x N``) multiplying each stage's free response in the bracket.
    error_weight : numpy.ndarray
        ``E0`` (``N x N``) multiplying the previous batch's error in the bracket.
    hessian : numpy.ndarray
        ``H`` of the cost in the moves.

    Returns
    -------
    CollapsedLaw
        The coefficients.
    """
    parts = [-K @ W for W in weights_on_free]
    outputs, last = [], []
    for j, pred in enumerate(predictors):
        assert j == 0 or predictors[j - 1].x_shift == pred.shift, "windows must end together"
        own = parts[j] @ pred.Fw
        above = parts[j - 1] @ predictors[j - 1].Fx if j else np.zeros((K.shape[0], 0))
        width = max(own.shape[1], above.shape[1])
        outputs.append(frozen(_embed(width, own) + _embed(width, above)))
        last.append(pred.shift - 1)
    error, moves = K @ error_weight, parts[-1] @ predictors[-1].Fx
    if not all(np.all(np.isfinite(a)) for a in (error, moves, hessian, *outputs)):
        raise DesignError(
            "the law's coefficients are not finite: the model's coefficients or the weights "
            "are too large (or the model too unstable over the horizon) to design with"
        )
    return CollapsedLaw(
        error=frozen(error),
        outputs=tuple(outputs),
        output_last=tuple(last),
        moves=frozen(moves),
        hessian=frozen(hessian),
    )
