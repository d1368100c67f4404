"""Least squares of one stage: regressors, disturbance handlings, QR solution, covariance.

No regressor reaches across the gap between two batches: each batch's regressor starts
from rest (zeros before ``t = 0``) and is factored on its own (QR), then the stacked
triangular factors are solved, the same solution as ``lstsq`` on all rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..exceptions import IdentificationError
from ._data import BatchData

__all__ = ["HANDLINGS"]


#: Ways of handling the repeatable disturbance (see :mod:`cascade_ilc.identification`).
HANDLINGS = ("difference", "profile", "offset", "batch-offset", "none")


def _lfilter(b: Any, a: Any, x: np.ndarray) -> np.ndarray:
    """:func:`scipy.signal.lfilter` along the time axis, imported when first needed.

    Importing the package must not pay for scipy.signal (tests/test_imports.py).
    """
    from scipy.signal import lfilter

    return lfilter(b, a, x, axis=1)


# --- regression -----------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Columns of the full regressor: ``-y(t-1..t-na_max)``, ``x(t-0..t-x_max)``, ``y(t)``."""

    na_max: int
    x_max: int

    @property
    def width(self) -> int:
        return self.na_max + self.x_max + 2

    def columns(self, na: int, nb: int, delay: int) -> np.ndarray:
        a = np.arange(na)
        b = self.na_max + delay + np.arange(nb)
        return np.concatenate([a, b, [self.width - 1]])


@dataclass(frozen=True)
class _Units:
    """The transformed regression of one stage: one block of rows per unit.

    A unit is a batch, or for ``"difference"`` a pair of consecutive batches. ``R`` are
    the triangular factors of the blocks (QR), ``batches`` the batches in each unit,
    ``lost`` the degrees of freedom taken by the handling, ``cross`` the cross products
    of adjacent pairs (the MA(1) correlation of differenced noise).
    """

    R: tuple[np.ndarray, ...]
    rows: int
    lost: int
    batches: tuple[tuple[int, ...], ...]
    cross: np.ndarray | None


def _transform(Z: list[np.ndarray], handling: str) -> tuple[list[np.ndarray], list, int, Any]:
    """Apply the disturbance handling to the per-batch regressors (Frisch-Waugh)."""
    K = len(Z)
    if handling == "none":
        return Z, [(k,) for k in range(K)], 0, None
    if handling == "offset":
        m = np.concatenate(Z).mean(axis=0)
        return [z - m for z in Z], [(k,) for k in range(K)], 1, None
    if handling == "batch-offset":
        return [z - z.mean(axis=0) for z in Z], [(k,) for k in range(K)], K, None
    if handling == "profile":
        Lmax = max(z.shape[0] for z in Z)
        total = np.zeros((Lmax, Z[0].shape[1]))
        count = np.zeros(Lmax)
        for z in Z:
            total[: z.shape[0]] += z
            count[: z.shape[0]] += 1
        mean = total / count[:, None]
        return [z - mean[: z.shape[0]] for z in Z], [(k,) for k in range(K)], Lmax, None
    # difference: consecutive pairs over their common length
    D, units = [], []
    for k in range(1, K):
        L = min(Z[k].shape[0], Z[k - 1].shape[0])
        D.append(Z[k][:L] - Z[k - 1][:L])
        units.append((k - 1, k))
    p = Z[0].shape[1]
    cross = np.zeros((p, p))
    for j in range(len(D) - 1):  # pairs (k-1, k) and (k, k+1) share batch k
        L = min(D[j].shape[0], D[j + 1].shape[0])
        cross += D[j][:L].T @ D[j + 1][:L]
    return D, units, 0, cross


def _units(Z: list[np.ndarray], handling: str, index: Sequence[int]) -> _Units:
    """The units of the batches ``index`` (their regressors ``Z``)."""
    blocks, units, lost, cross = _transform(Z, handling)
    R: list[Any] = [None] * len(blocks)
    for L in {b.shape[0] for b in blocks}:  # one stacked QR per block length
        idx = [j for j, b in enumerate(blocks) if b.shape[0] == L]
        for j, r in zip(
            idx, np.linalg.qr(np.stack([blocks[j] for j in idx]), mode="r"), strict=True
        ):
            R[j] = r
    rows = sum(b.shape[0] for b in blocks)
    return _Units(tuple(R), rows, lost, tuple(tuple(index[j] for j in u) for u in units), cross)


@dataclass(frozen=True)
class _Fit:
    theta: np.ndarray
    ssr: float
    rinv: np.ndarray  # inverse of the triangular factor of the selected regressors


def _solve(R: Sequence[np.ndarray], cols: np.ndarray) -> _Fit | None:
    """Least squares on the stacked triangular factors (the same solution as on the data)."""
    import scipy.linalg  # here: importing the package does not pay for scipy

    stacked = np.vstack([r[:, cols] for r in R])
    Rc = scipy.linalg.qr(stacked, mode="r", check_finite=False)[0]
    p = cols.size - 1
    if Rc.shape[0] < p + 1:
        Rc = np.vstack([Rc, np.zeros((p + 1 - Rc.shape[0], p + 1))])
    diag = np.abs(np.diag(Rc[:p, :p]))
    if p and (diag.min() <= 1e-10 * max(diag.max(), 1e-300)):
        return None  # rank deficient: the input does not excite these orders
    theta = scipy.linalg.solve_triangular(Rc[:p, :p], Rc[:p, p], check_finite=False)
    rinv = scipy.linalg.solve_triangular(Rc[:p, :p], np.eye(p), check_finite=False)
    return _Fit(theta, float(Rc[p, p] ** 2), rinv)


def _ssr(R: np.ndarray, cols: np.ndarray, theta: np.ndarray) -> float:
    r = R[:, cols[:-1]] @ theta - R[:, cols[-1]]
    return float(r @ r)


def _covariance(u: _Units, cols: np.ndarray, f: _Fit) -> tuple[np.ndarray, float, int]:
    """Parameter covariance and the variance of the (undifferenced) equation error."""
    p = cols.size - 1
    dof = u.rows - p - u.lost
    inv = f.rinv @ f.rinv.T  # (X'X)^-1
    if u.cross is None:
        s2 = f.ssr / dof
        return s2 * inv, s2, dof
    # Δk noise e(t,k) - e(t,k-1): variance 2σ², adjacent pairs correlated by -σ².
    s2 = f.ssr / (2 * dof)
    C = u.cross[np.ix_(cols[:-1], cols[:-1])]
    gram = np.linalg.inv(inv)
    meat = 2 * gram - (C + C.T)
    return s2 * inv @ meat @ inv, s2, dof


# --- the result -----------------------------------------------------------------------


def _ab(theta: np.ndarray, na: int, nb: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
    A = np.concatenate([[1.0], theta[:na]])
    B = np.concatenate([np.zeros(delay), theta[na:]])
    return A, B


# --- fitting one stage ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Stage:
    """One stage's signals (batch x time, zero-padded), regressors and candidate orders."""

    name: str
    input: str
    Y: np.ndarray
    X: np.ndarray
    lengths: tuple[int, ...]
    layout: _Layout
    candidates: tuple[tuple[int, int, int], ...]
    Z: tuple[np.ndarray, ...] = ()

    def __post_init__(self) -> None:
        lay = self.layout
        full = np.concatenate(
            [-_shifted(self.Y, np.arange(1, lay.na_max + 1)),
             _shifted(self.X, np.arange(lay.x_max + 1)), self.Y[:, :, None]],
            axis=2,
        )  # fmt: skip
        object.__setattr__(self, "Z", tuple(full[k, :L] for k, L in enumerate(self.lengths)))

    def y(self, k: int) -> np.ndarray:
        return self.Y[k, : self.lengths[k]]

    def x(self, k: int) -> np.ndarray:
        return self.X[k, : self.lengths[k]]

    def units(self, batches: Sequence[int], handling: str) -> _Units:
        return _units([self.Z[k] for k in batches], handling, batches)

    def residuals(self, A: np.ndarray, B: np.ndarray, batches: Sequence[int]) -> np.ndarray:
        """Equation errors ``A y - B x`` from rest, (1)-(2), of the batches (padded rows)."""
        idx = list(batches)
        return _lfilter(A, [1.0], self.Y[idx]) - _lfilter(B, [1.0], self.X[idx])


def _shifted(S: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``S(t - j)`` along axis 1 for every ``j`` in ``lags`` (zeros before ``t = 0``)."""
    K, L = S.shape
    out = np.zeros((K, L, lags.size))
    for c, j in enumerate(lags):
        if j < L:
            out[:, j:, c] = S[:, : L - j]
    return out


@dataclass(frozen=True)
class _Model:
    orders: tuple[int, int, int]
    theta: np.ndarray
    A: np.ndarray
    B: np.ndarray
    covariance: np.ndarray
    noise_variance: float
    dof: int
    profile: np.ndarray  # d(t) of the training batches (a constant row for offsets)
    offsets: dict[int, float] = field(default_factory=dict)  # batch-offset: per batch


def _too_few(st: _Stage, batches: Sequence[int], u: _Units, handling: str, o: tuple) -> str:
    p = o[0] + o[1]
    return (
        f"stage {st.name}: {len(batches)} batch(es) give {u.rows} equations"
        + (f" ({u.lost} taken by the {handling!r} disturbance handling)" if u.lost else "")
        + f" for the {p} parameters of orders na = {o[0]}, nb = {o[1]}, delay = {o[2]}: "
        "too few batches for these orders (record more batches or lower the orders)"
    )


def _fit(
    st: _Stage, batches: Sequence[int], o: tuple, handling: str, u: _Units | None = None
) -> _Model:
    u = u or st.units(batches, handling)
    cols = st.layout.columns(*o)
    f = _solve(u.R, cols) if u.rows - u.lost > cols.size - 1 else None
    if f is None:
        if u.rows - u.lost <= cols.size - 1:
            raise IdentificationError(_too_few(st, batches, u, handling, o))
        raise IdentificationError(
            f"stage {st.name}: the regressors of orders na = {o[0]}, nb = {o[1]}, delay = "
            f"{o[2]} are linearly dependent: the input {st.input} does not excite them "
            "(a richer input, or lower orders)"
        )
    cov, s2, dof = _covariance(u, cols, f)
    A, B = _ab(f.theta, *o)
    res = st.residuals(A, B, batches)
    r = {k: res[j, : st.lengths[k]] for j, k in enumerate(batches)}
    offsets: dict[int, float] = {}
    if handling == "none":
        profile = np.zeros(1)
    elif handling == "offset":
        profile = np.array([np.concatenate(list(r.values())).mean()])
    elif handling == "batch-offset":
        offsets = {k: float(v.mean()) for k, v in r.items()}
        profile = np.array([np.mean(list(offsets.values()))])
    else:  # profile, difference: the mean residual at each t
        Lmax = max(v.size for v in r.values())
        total, count = np.zeros(Lmax), np.zeros(Lmax)
        for v in r.values():
            total[: v.size] += v
            count[: v.size] += 1
        profile = total / count
    return _Model(o, f.theta, A, B, cov, s2, dof, profile, offsets)


def _d(m: _Model, k: int, L: int) -> np.ndarray:
    """The estimated repeatable equation error of batch ``k`` (``L`` samples)."""
    if k in m.offsets:
        return np.full(L, m.offsets[k])
    p = m.profile
    if p.size == 1:
        return np.full(L, p[0])
    return np.concatenate([p[:L], np.full(max(L - p.size, 0), p[-1])])


def _outputs(m: _Model, st: _Stage, batches: Sequence[int]) -> tuple[list, list, list]:
    """One-step predictions, simulations and residuals (minus ``d``) of the batches."""
    idx = list(batches)
    D = np.array([_d(m, k, st.Y.shape[1]) for k in idx])
    r = st.residuals(m.A, m.B, idx) - D
    pred = st.Y[idx] - r
    sim = _lfilter(m.B, m.A, st.X[idx]) + _lfilter([1.0], m.A, D)
    cut = [st.lengths[k] for k in idx]
    return tuple([a[j, :L] for j, L in enumerate(cut)] for a in (pred, sim, r))


def _padded(data: BatchData, i: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Output ``i`` and its input as batch x time arrays, zero-padded to the longest batch."""
    L = data.lengths
    Y, X = np.zeros((2, len(L), max(L)))
    for k, b in enumerate(data.records):
        Y[k, : L[k]], X[k, : L[k]] = b[i], b[i + 1]
    return Y, X, L
