"""Dense algebra of the batch map: eigenvalues with an error estimate, norms, SVD with fallbacks."""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from ..exceptions import NumericalError

__all__ = ["HUGE", "UNLEARNED_TOL"]


#: Singular values of the learning operator below this (relative) are unlearned directions.
UNLEARNED_TOL = 1e-10


#: Norms beyond this are reported as infinite (the powers would overflow).
HUGE = 1e200


_EPS = np.finfo(float).eps


def _scaled(A: np.ndarray, r: float) -> np.ndarray:
    s = r ** np.arange(A.shape[0])
    return s[:, None] * A / s[None, :]


def _spectrum(A: np.ndarray, skip: int = 0) -> tuple[np.ndarray, float, float]:
    """Eigenvalues, spectral radius and its error bound, with a flattening similarity.

    The ``skip`` eigenvalues nearest 1 (the unlearned directions, known to sit at 1)
    are left out.

    Non-normal Toeplitz-like matrices have exponentially localized eigenvectors and
    eigenvalues with condition numbers near ``1e13``. ``diag(r^t) A diag(r^-t)`` has the
    same eigenvalues; choosing ``r`` to flatten the dominant right eigenvector brings
    its condition number down to about 1 (the left one is its mirror image).
    """
    m = A.shape[0]
    if m == 0:
        return np.zeros(0, complex), 0.0, 0.0
    if not np.all(np.isfinite(A)):
        return np.full(m, np.nan + 0j), math.inf, math.inf
    if not np.any(np.triu(A, 1)) or not np.any(np.tril(A, -1)):
        # triangular (e.g. a law that reads a single sample of the horizon): the
        # eigenvalues are the diagonal, exactly, however defective
        w = np.diag(A).astype(complex)
        w = np.delete(w, np.argsort(np.abs(w - 1.0), kind="stable")[:skip])
        rho = float(np.max(np.abs(w))) if w.size else 0.0
        return w[np.argsort(-np.abs(w), kind="stable")], rho, 0.0
    limit = 300.0 / max(m - 1, 1)  # keep r^±(m-1) within 1e±130
    r, best, spread = 1.0, None, []
    for _ in range(3):
        As = _scaled(A, r)
        w, vl, vr = scipy.linalg.eig(As, left=True, right=True)
        learned = np.argsort(np.abs(w - 1.0), kind="stable")[skip:]
        if learned.size == 0:
            return np.zeros(0, complex), 0.0, 0.0
        w, vl, vr = w[learned], vl[:, learned], vr[:, learned]
        i = int(np.argmax(np.abs(w)))
        x, y = vr[:, i], vl[:, i]
        with np.errstate(all="ignore"):
            kappa = np.linalg.norm(x) * np.linalg.norm(y) / abs(np.vdot(y, x))
            bound = float(kappa * _EPS * np.linalg.norm(As))
        spread.append(float(abs(w[i])))
        if best is None or not bound >= best[2]:
            best = (w, float(abs(w[i])), bound, r)
        lx = np.log(np.abs(x) + 1e-300)
        keep = lx > lx.max() - 500.0
        t = np.arange(m)[keep]
        if t.size < 2 or bound < 1e-12:
            break
        slope = float(np.polyfit(t, lx[keep], 1)[0])
        r_new = float(np.clip(r * math.exp(-slope), math.exp(-limit), math.exp(limit)))
        if abs(math.log(r_new / r)) < 1e-6:
            break
        r = r_new
    w, rho, bound, r = best
    # The spread over nearby similarities measures what the first-order bound misses
    # when the dominant eigenvalues cluster (the computed values scatter by more).
    for rr in (r * math.exp(-0.05), r * math.exp(0.05)):
        wr = np.linalg.eigvals(_scaled(A, rr))
        wr = wr[np.argsort(np.abs(wr - 1.0), kind="stable")[skip:]]
        if wr.size and np.all(np.isfinite(wr)):
            spread.append(float(np.max(np.abs(wr))))
    bound = max(bound, float(np.ptp(spread))) if len(spread) > 1 else bound
    return w[np.argsort(-np.abs(w), kind="stable")], rho, bound


def _powers_norms(
    R1: np.ndarray, A: np.ndarray, R2: np.ndarray, K: int, peak_only: bool = False
) -> np.ndarray:
    """``||R1 A^(k-1) R2'||_2`` for ``k = 1..K``, by a singular value decomposition each.

    (Iterative estimates converge badly: the top singular values of these near-Toeplitz
    matrices cluster.) ``peak_only``: only the norms the largest, the first and the
    growth over the last quarter need (``k = 1``, ``K - q``, ``K``, ``q = max(1, K // 4)``),
    NaN at the batches that cannot hold the largest: those whose upper bound
    ``min(||B||_F, ||(B'B)^2||_F^(1/4)) >= ||B||_2`` is below the largest norm before them.
    The values computed, the largest and where it is are those of the full sequence.
    """
    M = R2.T.copy()
    out = np.full(K, math.inf)
    always = {0, K - 1, K - 1 - max(1, K // 4)}
    best = -math.inf
    with np.errstate(all="ignore"):
        for k in range(K):
            B = R1 @ M
            if not np.all(np.isfinite(B)):
                break
            if peak_only and k not in always and _below(B, best):
                out[k] = math.nan
            else:
                out[k] = _norm2(B)
                best = max(best, out[k])
            if not out[k] < HUGE and not math.isnan(out[k]):
                out[k:] = math.inf
                break
            M = A @ M
    return out


def _below(B: np.ndarray, value: float) -> bool:
    """Whether ``||B||_2`` is surely below ``value`` (a bound well clear of its rounding)."""
    margin = 1.0 + 1e-8
    if np.linalg.norm(B) * margin < value:
        return True
    G = B.T @ B
    return bool(np.linalg.norm(G @ G) ** 0.25 * margin < value)


def _svd(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``U, s, Vt`` of ``M``, with fallbacks when LAPACK's default driver does not converge.

    ``gesdd`` (numpy) first, then ``gesvd`` (QR iteration, slower and more robust), then
    ``gesvd`` on ``M`` scaled to unit norm with subnormal entries flushed to zero.
    :class:`NumericalError` if all fail.
    """
    try:
        return np.linalg.svd(M)
    except np.linalg.LinAlgError:
        pass
    try:
        return scipy.linalg.svd(M, lapack_driver="gesvd")
    except (np.linalg.LinAlgError, ValueError):
        pass
    scale = float(np.max(np.abs(M))) if M.size else 1.0
    try:
        Ms = M / scale if scale > 0 and math.isfinite(scale) else M
        Ms = np.where(np.abs(Ms) < np.finfo(float).tiny, 0.0, Ms)
        U, sv, Vt = scipy.linalg.svd(Ms, lapack_driver="gesvd")
        return U, sv * scale, Vt
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NumericalError(
            f"the singular value decomposition of a {M.shape[0]}x{M.shape[1]} matrix did not "
            f"converge (gesdd, gesvd, scaled gesvd): {exc}"
        ) from exc


def _norm2(M: np.ndarray) -> float:
    """Largest singular value of ``M`` (with the fallbacks of :func:`_svd`)."""
    try:
        return float(np.linalg.norm(M, 2))
    except np.linalg.LinAlgError:
        return float(_svd(M)[1][0]) if M.size else 0.0


def _null_split(B: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Numerical nullity ``p`` of ``B`` and its SVD ``U, s, Vt``."""
    if B.size == 0:
        return 0, np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0))
    U, sv, Vt = _svd(B)
    p = int(np.sum(sv <= UNLEARNED_TOL * sv[0])) if sv[0] > 0 else sv.size
    return p, U, sv, Vt
