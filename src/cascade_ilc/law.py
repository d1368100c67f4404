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

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._arrays import finite_matrix, frozen, read_only
from .exceptions import DesignError
from .prediction import BandedPredictor

__all__ = ["CollapsedLaw", "StepLaw", "WindowForm"]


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

    def __getstate__(self) -> dict:
        """Pickled without the step laws laid out from it (made again on demand)."""
        return {k: v for k, v in self.__dict__.items() if k != "_step_laws"}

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


# -- one sample at a time ----------------------------------------------------------------

#: One term of a :class:`WindowForm` row: ``(signal row, first offset from t, coefficients)``.
Term = tuple[int, int, tuple[float, ...]]


def _term(c: float, name: str) -> str:
    """``c * name`` as Python source (``name`` alone for ``c = 1``)."""
    return name if c == 1.0 else f"{c!r} * {name}"


def _source(terms: tuple) -> list[str]:
    """Python source of the terms of one :class:`~cascade_ilc.law.WindowForm` row.

    The stored increments of signal row ``r`` are named ``d<r>``, the column of ``t``
    is ``p``; zero coefficients are left out.
    """
    return [
        _term(c, f"d{row}[p{offset + i:+d}]" if offset + i else f"d{row}[p]")
        for row, offset, coefs in terms
        for i, c in enumerate(coefs)
        if c
    ]


@dataclass(frozen=True, eq=False)
class WindowForm:
    """Linear forms over the batch increments of a few signals near ``t``.

    Row ``m`` is ``sum_terms c' Δk f_row(t + offset .. t + offset + len(c) - 1)``:
    one sample's regressors of the collapsed law, with ``ΔkΔt u`` written as the
    difference of two ``Δk u`` (so every term reads one stored sequence).

    Attributes
    ----------
    rows : tuple of tuple of Term
        Per form, its terms ``(signal row, offset, coefficients)``, oldest first.
    """

    rows: tuple[tuple[Term, ...], ...]

    @classmethod
    def of(cls, count: int, blocks: list[tuple[int, int, np.ndarray]]) -> WindowForm:
        """Merge blocks ``(signal row, last offset, C)`` into ``count`` forms.

        Parameters
        ----------
        count : int
            Number of forms (rows of every ``C``).
        blocks : list of tuple
            ``C`` (``count x p``) multiplies ``Δk f_row(t+last-p+1 .. t+last)``.

        Returns
        -------
        WindowForm
            The forms, zero terms dropped.
        """
        spans: dict[int, tuple[int, int]] = {}
        for row, last, C in blocks:
            if C.shape[1]:
                lo, hi = spans.get(row, (last - C.shape[1] + 1, last))
                spans[row] = (min(lo, last - C.shape[1] + 1), max(hi, last))
        dense = {row: np.zeros((count, hi - lo + 1)) for row, (lo, hi) in spans.items()}
        for row, last, C in blocks:
            if C.shape[1]:
                stop = last - spans[row][0] + 1
                dense[row][:, stop - C.shape[1] : stop] += C
        return cls(
            tuple(
                tuple(
                    (row, spans[row][0], tuple(dense[row][m].tolist()))
                    for row in sorted(dense)
                    if np.any(dense[row][m])
                )
                for m in range(count)
            )
        )


def _as_difference(C: np.ndarray) -> np.ndarray:
    """``C`` over ``ΔkΔt u(t-q..t-1)`` rewritten over ``Δk u(t-q-1..t-1)`` (``q + 1`` columns).

    Parameters
    ----------
    C : numpy.ndarray
        Coefficients, shape ``(n, q)``.

    Returns
    -------
    numpy.ndarray
        Shape ``(n, q + 1)``: ``[0 C] - [C 0]``.
    """
    out = np.zeros((C.shape[0], C.shape[1] + 1))
    out[:, 1:] += C
    out[:, :-1] -= C
    return out


@dataclass(frozen=True, eq=False)
class StepLaw:
    """The collapsed law laid out for one sample at a time (and for the compiled kernel).

    The previous batch's part ``E e(t+1..t+N, k-1)`` is computed for the whole batch
    at once (:meth:`previous_batch`), when that batch closes; a sample then adds the
    few terms of the current batch (:attr:`first`), and (34) integrates the move.

    The arrays ``error``, ``rows``, ``last``, ``width``, ``coef`` and ``moves`` are the
    law's first rows as the compiled kernel reads them.

    Attributes
    ----------
    law : CollapsedLaw
        The coefficients.
    rows : numpy.ndarray
        ``(L,)`` int64: the signal row (process stage) each output term reads.
    error : numpy.ndarray
        ``(N,)``: the first row of ``E``.
    last : numpy.ndarray
        ``(L,)`` int64: ``o_i``, the newest sample of each window relative to ``t``.
    width : numpy.ndarray
        ``(L,)`` int64: ``p_i``.
    coef : numpy.ndarray
        ``(L, max p_i)``: first rows of ``Y_i``, oldest first, zero-padded.
    moves : numpy.ndarray
        ``(q,)``: first row of ``U``.
    form : WindowForm
        The ``M`` rows of ``v* - E e`` over ``Δk`` of the stored signals (``u`` in row
        ``u_row``).
    first : callable
        ``first(dk, p)``: the first row of ``form`` at column ``p``, as generated Python
        (the coefficients written as literals).
    """

    law: CollapsedLaw
    rows: np.ndarray
    error: np.ndarray
    last: np.ndarray
    width: np.ndarray
    coef: np.ndarray
    moves: np.ndarray
    form: WindowForm
    first: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # first(dk, p): the first row of the form, generated with its coefficients as
        # literals (several times cheaper than loops over the terms; tested equal)
        used = sorted({r for r, _, _ in self.form.rows[0]})
        src = ["def first(dk, p):", *(f"    d{r} = dk[{r}]" for r in used)]
        src.append("    return " + " + ".join(["0.0", *_source(self.form.rows[0])]))
        space: dict[str, Any] = {}
        exec(compile("\n".join(src), "<StepLaw.first>", "exec"), space)
        object.__setattr__(self, "first", space["first"])

    def __reduce__(self) -> tuple:
        """Pickled without the generated function, which is made again when loaded."""
        return StepLaw, (
            self.law, self.rows, self.error, self.last, self.width, self.coef, self.moves, self.form
        )  # fmt: skip

    @classmethod
    def of(cls, law: CollapsedLaw, rows: tuple[int, ...], u_row: int) -> StepLaw:
        """Lay ``law`` out for signal rows ``rows`` (one per output term) and ``u_row``.

        Parameters
        ----------
        law : CollapsedLaw
            The design's law.
        rows : tuple of int
            The signal row each of ``law.outputs`` reads (extra entries are ignored).
        u_row : int
            The signal row of ``u``.

        Returns
        -------
        StepLaw
            The layout; the same object for the same law and rows while the law lives
            (a step law is immutable, so controllers of one design share it).
        """
        key = (tuple(map(int, rows[: len(law.outputs)])), int(u_row))
        per_law = law.__dict__.get("_step_laws")
        if per_law is None:  # kept on the law itself: it lives and dies with the law
            per_law = {}
            object.__setattr__(law, "_step_laws", per_law)
        if key not in per_law:
            per_law[key] = cls._new(law, *key)
        return per_law[key]

    @classmethod
    def _new(cls, law: CollapsedLaw, rows: tuple[int, ...], u_row: int) -> StepLaw:
        widths = [c.shape[1] for c in law.outputs]
        coef = np.zeros((len(widths), max([1, *widths])))
        for i, c in enumerate(law.outputs):
            coef[i, : c.shape[1]] = c[0]
        blocks = [(r, o, c) for r, o, c in zip(rows, law.output_last, law.outputs, strict=True)]
        blocks.append((u_row, -1, _as_difference(law.moves)))  # ΔkΔt u(t-q..t-1)
        return cls(
            law=law,
            rows=read_only(np.array(rows, dtype=np.int64)),
            error=frozen(np.array(law.error[0])),
            last=read_only(np.array(law.output_last, dtype=np.int64)),
            width=read_only(np.array(widths, dtype=np.int64)),
            coef=frozen(coef),
            moves=frozen(np.array(law.moves[0])),
            form=WindowForm.of(law.M, blocks),
        )

    @functools.cached_property
    def depth(self) -> int:
        """How far back (in samples before ``t``) the law reads."""
        reach = [int(w - o) for w, o in zip(self.width, self.last, strict=True)]
        return max([self.moves.size + 1, 1, *reach])

    @functools.cached_property
    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays the compiled kernel reads, as its signature takes them (writable).

        ``error, rows, last, width, coef, moves``; the kernel only reads them.
        """
        return tuple(
            np.array(a)
            for a in (self.error, self.rows, self.last, self.width, self.coef, self.moves)
        )

    @functools.cached_property
    def shape(self) -> tuple:
        """What a specialized kernel depends on (``_kernels.structure``'s law part)."""
        return (self.rows.tolist(), self.last.tolist(), self.width.tolist(), self.moves.size)

    def previous_batch(self, error: np.ndarray, T: int, every: bool = False) -> list:
        """``E e(t+1..t+N, k-1)`` for ``t = 0..T``: the part of (32) fixed by batch ``k - 1``.

        Parameters
        ----------
        error : numpy.ndarray
            ``e = y_r - y0(., k-1)`` over ``0..T + N`` (held beyond ``T``).
        T : int
            Last sample index.
        every : bool, optional
            All ``M`` moves (a list of lists) instead of the first (a list).

        Returns
        -------
        list
            One value (or ``M`` values) per sample.
        """
        windows = np.lib.stride_tricks.sliding_window_view(error[1:], self.law.N)[: T + 1]
        with np.errstate(over="ignore", invalid="ignore"):  # a caller refuses what overflows
            out = windows @ (self.law.error.T if every else self.error)
        return out.tolist()
