"""The law and the true plant as polynomials by lag, and the signals they act on."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from .._arrays import to_float_array
from ..design import BaselineDesign, CascadeDesign
from ..exceptions import DesignError, ModelError, SimulationError
from ..learning_filter import LearningFilter
from ..models import Cascade
from ..simulation import SignalSpec

__all__ = ["FILTER_PLACEMENTS"]


#: What the learning filter may act on: the whole stored record (the consistent
#: choice the controllers implement), only the stored input, only the stored outputs
#: (the error and the Δk y regressors), or only the error term of the law.
FILTER_PLACEMENTS = ("record", "input", "outputs", "error")


def _lag_poly(coefs: np.ndarray, lags: Sequence[int]) -> np.ndarray:
    """``sum_l coefs[l] q^-lags[l]`` as a polynomial by lag."""
    out = np.zeros(max([0, *lags]) + 1)
    for c, lag in zip(coefs, lags, strict=True):
        out[lag] += c
    return out


def _padd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(max(a.size, b.size))
    out[: a.size] += a
    out[: b.size] += b
    return out


@dataclass(frozen=True, eq=False)
class _LawTerms:
    """The first move of a design's law as polynomials (plant-independent)."""

    E0: np.ndarray  # weights on e(t+1..t+N)
    Y: tuple[tuple[int, np.ndarray], ...]  # (process stage, polynomial by lag) of Δk y_i
    U: np.ndarray  # polynomial by lag (lag 0 is 0) of ΔkΔt u
    stages: int  # S of the process
    learning_filter: LearningFilter | None

    @property
    def N(self) -> int:
        return self.E0.size


def _law_terms(design: Any, observed: Sequence[int] | None, stages: int) -> _LawTerms:
    """Read the collapsed law: ``v0 = E0 e + sum Y_i Δk y_i + U ΔkΔt u`` (first rows)."""
    if not isinstance(design, CascadeDesign | BaselineDesign):
        raise DesignError(
            f"design must be a CascadeDesign or a BaselineDesign, got {type(design).__name__}"
        )
    law = design.law
    count = len(law.outputs)
    if observed is None:
        rows = tuple(range(count)) if isinstance(design, CascadeDesign) else (0,)
        if isinstance(design, CascadeDesign) and count != stages:
            raise DesignError(
                f"the design has {count} stages and the plant {stages}: give observed= (the "
                "process stage each design stage reads)"
            )
    else:
        try:
            rows = tuple(int(i) for i in observed)
        except (TypeError, ValueError):
            rows = ()
        ok = len(rows) == count and rows[0] == 0 and rows[-1] <= stages - 1
        if not ok or any(b <= a for a, b in itertools.pairwise(rows)):
            raise DesignError(
                f"observed must give the process stage of each of the law's {count} stages, "
                f"increasing from 0, got {observed!r}"
            )
        if isinstance(design, CascadeDesign) and rows[-1] != stages - 1:
            raise DesignError(
                f"observed must end with the innermost process stage {stages - 1}, got {rows!r}"
            )
    Y = []
    for coef, last, row in zip(law.outputs, law.output_last, rows, strict=True):
        p = coef.shape[1]
        # column l multiplies Δk y(t + o - p + 1 + l): lag p - 1 - l - o
        Y.append((row, _lag_poly(coef[0], [p - 1 - col - last for col in range(p)])))
    q = law.moves.shape[1]
    U = _lag_poly(law.moves[0], [q - col for col in range(q)]) if q else np.zeros(1)
    filt = getattr(design, "learning_filter", None)
    return _LawTerms(E0=law.error[0].copy(), Y=tuple(Y), U=U, stages=stages, learning_filter=filt)


def _check_plant(plant: Any) -> Cascade:
    if not isinstance(plant, Cascade):
        raise ModelError(f"plant must be a Cascade (the true process), got {type(plant).__name__}")
    return plant


@dataclass(frozen=True, eq=False)
class _PlantTerms:
    """The true plant from ``u`` to each ``y_i``, and the within-batch characteristic."""

    num: tuple[np.ndarray, ...]  # u -> y_i numerators (by lag)
    den: tuple[np.ndarray, ...]
    char: np.ndarray  # χ: Λ = Π A^-1 χ as polynomials by lag
    prod_a: np.ndarray  # Π A_i
    delay: int  # first non-zero Markov parameter of u -> y0


def _plant_terms(law: _LawTerms, plant: Cascade) -> _PlantTerms:
    S = len(plant.stages)
    num, den = [None] * S, [None] * S
    n, d = np.ones(1), np.ones(1)
    for i in range(S - 1, -1, -1):
        n = np.convolve(n, plant.stages[i].B)
        d = np.convolve(d, plant.stages[i].A)
        num[i], den[i] = n, d
    prod_a = d
    # χ = (1 - q^-1)(1 - U) Π A - sum_i Y_i B_i..B_{S-1} A_0..A_{i-1}   (Λ Π A = χ)
    char = np.convolve(np.convolve([1.0, -1.0], _padd(np.ones(1), -law.U)), prod_a)
    for row, poly in law.Y:
        above = np.ones(1)
        for st in plant.stages[:row]:
            above = np.convolve(above, st.A)
        char = _padd(char, -np.convolve(poly, np.convolve(num[row], above)))
    nz = np.flatnonzero(num[0])
    return _PlantTerms(num=tuple(num), den=tuple(den), char=char, prod_a=prod_a, delay=int(nz[0]))


def _lfilter(b: Any, a: Any, x: np.ndarray) -> np.ndarray:
    """``(b/a)(q^-1)`` applied along axis 0 from rest, as ``scipy.signal.lfilter(b, a, x, axis=0)``.

    Written out (a short FIR sum, then the recursion in ``a``) so that importing this
    module does not import :mod:`scipy.signal`.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) / a[0]
    a = a / a[0]
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    w = np.zeros(x.shape)
    for j, c in enumerate(b[:n]):
        if c != 0.0:
            w[j:] += c * x[: n - j]
    p = int(np.max(np.flatnonzero(a), initial=0))
    if p == 0:
        return w
    back = a[p:0:-1]  # a_p .. a_1, oldest first
    y = np.zeros((p + n, *x.shape[1:]))
    for t in range(n):
        y[p + t] = w[t] - back @ y[t : t + p]
    return y[p:]


def _markov(pt: _PlantTerms, i: int, n: int) -> np.ndarray:
    """First ``n`` Markov parameters of the plant from ``u`` to ``y_i``."""
    imp = np.zeros(n)
    imp[0] = 1.0
    return _lfilter(pt.num[i], pt.den[i], imp)


def _lower_toeplitz(h: np.ndarray) -> np.ndarray:
    return scipy.linalg.toeplitz(h, np.zeros(h.size))


def _causal(b: np.ndarray, a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``(b/a)(q^-1)`` applied to every column of ``M`` (a lower-triangular Toeplitz product)."""
    with np.errstate(all="ignore"):
        return _lfilter(b, a, M)


def _window(E0: np.ndarray, T: int) -> scipy.sparse.csr_matrix:
    """``E``: row ``t`` is ``sum_j E0[j] e(min(t + 1 + j, T))`` (held beyond ``T``)."""
    import scipy.sparse  # here: importing the module does not pay for scipy.sparse

    n = T + 1
    rows = np.repeat(np.arange(n), E0.size)
    cols = np.minimum(rows + 1 + np.tile(np.arange(E0.size), n), T)
    vals = np.tile(E0, n)
    return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))


def _disturbance_response(plant: Cascade, d: np.ndarray) -> np.ndarray:
    """Outputs of every stage for equation errors ``d`` (``(S, T+1)``) with ``u = 0``."""
    S = len(plant.stages)
    out = np.zeros_like(d)
    x = np.zeros(d.shape[1])
    for i in range(S - 1, -1, -1):
        st = plant.stages[i]
        out[i] = _lfilter([1.0], st.A, _lfilter(st.B, [1.0], x) + d[i])
        x = out[i]
    return out


def _placement(law: _LawTerms, filter_on: str) -> tuple[bool, bool, bool]:
    """Whether the stored input, the stored outputs (Δk y terms) and the error are filtered."""
    if filter_on not in FILTER_PLACEMENTS:
        raise DesignError(
            f"filter_on must be one of {', '.join(map(repr, FILTER_PLACEMENTS))}, got {filter_on!r}"
        )
    if law.learning_filter is None:
        return False, False, False
    return (
        filter_on in ("record", "input"),
        filter_on in ("record", "outputs"),
        filter_on in ("record", "outputs", "error"),
    )


def _repeatable(d: Any, plant: Cascade, T: int) -> np.ndarray:
    """Repeatable equation errors ``(S, T+1)`` from an array, SignalSpecs, or None."""
    S = len(plant.stages)
    if d is None:
        return np.zeros((S, T + 1))
    if isinstance(d, Sequence) and d and all(isinstance(s, SignalSpec) for s in d):
        if len(d) != S:
            raise SimulationError(f"disturbances must give {S} SignalSpec (one per stage)")
        rows = []
        for spec in d:
            row = spec.repeatable(T)
            if spec.values is not None and spec.values.ndim == 1:
                if spec.values.size != T + 1:
                    raise SimulationError(
                        f"disturbance values have {spec.values.size} samples, expected {T + 1}"
                    )
                row = row + spec.values
            rows.append(row)
        return np.stack(rows)
    arr = to_float_array("disturbances", d, SimulationError, "a table of numbers")
    if arr.shape != (S, T + 1) or not np.all(np.isfinite(arr)):
        raise SimulationError(
            f"disturbances must be finite, of shape ({S}, {T + 1}) (repeated in every "
            f"batch), or {S} SignalSpec, got shape {arr.shape}"
        )
    return arr


def _count(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise DesignError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _frozen_complex(z: np.ndarray) -> np.ndarray:
    out = np.array(z, dtype=complex, copy=True)
    out.setflags(write=False)
    return out
