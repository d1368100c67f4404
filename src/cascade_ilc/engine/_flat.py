"""The collapsed law and CARMA plants as flat arrays, laid out for the compiled kernel.

What depends only on the design (its law's first rows) or the plant is kept between
calls, for as long as the design or plant lives.
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..design import BaselineDesign, CascadeDesign
from ..models import Cascade


@dataclass(frozen=True, eq=False)
class _Law:
    """First rows of a :class:`CollapsedLaw`, laid out for the kernel."""

    error: np.ndarray  # (N,): multiplies e(t+1..t+N, k-1)
    rows: np.ndarray  # (L,) int64: signal row read by each output term
    last: np.ndarray  # (L,) int64: o_i, newest sample of the window relative to t
    width: np.ndarray  # (L,) int64: p_i
    coef: np.ndarray  # (L, max p_i): the coefficients, oldest first
    moves: np.ndarray  # (q,): multiplies ΔkΔt u(t-q .. t-1)

    @functools.cached_property
    def depth(self) -> int:
        """How far back (in samples before ``t``) the law reads."""
        reach = [int(w - o) for w, o in zip(self.width, self.last, strict=True)]
        return max([self.moves.size + 1, 1, *reach])

    @functools.cached_property
    def shape(self) -> tuple:
        """What a specialized kernel depends on (``_kernels.structure``'s law part)."""
        return (self.rows.tolist(), self.last.tolist(), self.width.tolist(), self.moves.size)


#: What depends only on the design (its law's first rows) or the plant, kept between
#: calls for as long as the design or plant lives.
_LAWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_PLANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _law_of(design: CascadeDesign | BaselineDesign, rows: tuple[int, ...]) -> _Law:
    per_design = _LAWS.setdefault(design, {})
    if rows not in per_design:
        per_design[rows] = _new_law(design, rows)
    return per_design[rows]


def _new_law(design: CascadeDesign | BaselineDesign, rows: tuple[int, ...]) -> _Law:
    law = design.law
    widths = [c.shape[1] for c in law.outputs]
    coef = np.zeros((len(widths), max([1, *widths])))
    for i, c in enumerate(law.outputs):
        coef[i, : c.shape[1]] = c[0]
    return _Law(
        error=np.array(law.error[0]),
        rows=np.array(rows, dtype=np.int64),  # the process stage each term reads
        last=np.array(law.output_last, dtype=np.int64),
        width=np.array(widths, dtype=np.int64),
        coef=coef,
        moves=np.array(law.moves[0]),
    )


@dataclass(frozen=True, eq=False)
class _Plants:
    """Coefficients of one or ``E`` CARMA cascades of equal ``S``, zero-padded."""

    A: np.ndarray  # (Ep, S, max n + 1)
    n: np.ndarray  # (S,) int64: orders of A (largest over members)
    B: np.ndarray  # (Ep, S, max m + 1)
    m: np.ndarray  # (S,) int64

    @property
    def stages(self) -> int:
        return self.A.shape[1]

    @functools.cached_property
    def depth(self) -> int:
        return int(max(self.n.max(), self.m.max()))


def _plants_of(cascades: Sequence[Cascade]) -> _Plants:
    if len(cascades) > 1:
        return _new_plants(cascades)
    if cascades[0] not in _PLANTS:
        _PLANTS[cascades[0]] = _new_plants(cascades)
    return _PLANTS[cascades[0]]


def _new_plants(cascades: Sequence[Cascade]) -> _Plants:
    S = len(cascades[0].stages)
    n = np.zeros(S, dtype=np.int64)
    m = np.zeros(S, dtype=np.int64)
    for c in cascades:
        n = np.maximum(n, [st.n for st in c.stages])
        m = np.maximum(m, [st.m for st in c.stages])
    A = np.zeros((len(cascades), S, n.max() + 1))
    B = np.zeros((len(cascades), S, m.max() + 1))
    for e, c in enumerate(cascades):
        for i, st in enumerate(c.stages):
            A[e, i, : st.A.size] = st.A
            B[e, i, : st.B.size] = st.B
    return _Plants(A=A, n=n, B=B, m=m)
