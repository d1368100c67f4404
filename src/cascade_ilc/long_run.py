"""The long run of the batch map: growth rate, worst transient and settling, for all batches.

The learning part of the batch map is ``u_k = A u_{k-1} + f`` (:mod:`cascade_ilc.analysis`):
everything about batch ``k`` follows from the powers ``A^n``. This module computes them by
repeated squaring, ``A^(2^j)`` for ``j = 0..J`` (and ``A^(3·2^j)`` between them), so that
batch ``2^40`` costs forty products, and reads from them, independently of any window:

- **Bounds on the growth rate** ``ρ`` (the spectral radius of ``A`` on its learned part, the
  factor per batch in the long run), valid for the computed ``A``::

      (|tr A^K| / m)^(1/K)  <=  ρ  <=  ||A^K||_F^(1/K)          (any K)

  (``|tr A^K| = |Σ λ_i^K| <= m ρ^K`` and ``ρ^K <= ||A^K||_2 <= ||A^K||_F``), both widened by
  the rounding error of the computed power. That error is bounded a posteriori: with
  ``||X̃_j - X_j||_F <= ε_j ||X_j||_F`` and a product bound ``|fl(X X) - X X| <= γ |X| |X|``
  (elementwise), ::

      ε_{j+1} ||X_{j+1}||_F <= ε_j (2 + ε_j) ||X_j||_F² + γ ||X̃_j||_F²

  with the computed norms in place of the exact ones: a Frobenius norm computed in double
  of ``n`` entries is within ``γ_n`` (``γ_k = k u / (1 - k u)``) of the exact one, so
  ``||X̃_j||`` is bounded above by ``norm (1 + γ_(m²))`` and ``||X̃_(j+1)||`` below by
  ``norm (1 - γ_(m²))``; the bound's own arithmetic (a few dozen roundings) is covered by
  a factor ``1 + 2^-40``. Scaling by powers of 2 is exact; underflow below ``2^-1022``
  adds at most ``m² 2^-1070`` absolute, far inside that factor (the powers are scaled to
  ``||X|| ~ 1`` and the error bound is never below ``1e-33``).

  **Double** (``u = 2^-53``): ``γ = γ_m`` (any summation order, FMA or not).
  **Double-double**, when double cannot separate ``ρ`` from 1: every power is a pair
  ``X = H + L`` with ``|L| <= u |H|``, squared by :func:`cascade_ilc._double_double.matmul`
  (Ogita-Rump-Oishi Dot2: TwoProduct by FMA, TwoSum, errors summed apart with the cross
  terms ``H L + L H``, ``L L`` dropped, then renormalized by an exact TwoSum). For one entry,
  with ``a_k = H_ik``, ``b_k = H_kj``, ``S = Σ |a_k| |b_k|``: the exact product is
  ``p_m + Σ (q_k + r_k) + Σ (a_k β_k + α_k b_k) + Σ α_k β_k`` (``p`` the running sum,
  ``q_k``, ``r_k`` the TwoSum and TwoProduct errors, ``α``, ``β`` the low parts), and
  the computed one ``p_m + s_m``, ``s_m`` the recursive sum of the terms
  ``t_k = fl((q_k + r_k) + fma(a_k, β_k, α_k b_k))``. With ``|q_k| <= u |p_k| <= u (1 +
  γ_(m+1)) S``, ``|r_k| <= u (1 + u) |a_k b_k|``, ``|a_k β_k| + |α_k b_k| <= 2 u |a_k b_k|``,
  ``|Σ α_k β_k| <= u² S``, three roundings in each ``t_k`` and ``m - 1`` in the sum::

      |C̃_ij - (X̃ X̃)_ij| <= (u² + γ_(m+2) u (m (1 + γ_(m+1)) + 3 + u)) S  =: γ S

  about ``m² u²`` (``5e-28`` for ``m = 200``, against ``m u = 1.1e-17`` in long double), and
  ``|| |H| |H| ||_F <= ||H||_F²``. The final TwoSum is exact, so is the scaling.

  With unlearned directions ``Z`` (orthonormal, ``A Z = Z``), the bounds are those of the
  learned part ``P A^K P``, ``P = I - Z Z'``, taking the computed ``Z`` as exact (its
  rounding, like that of ``A``, is not included): ``||P X̃ P||_F`` from rank-``p``
  corrections in double, bounded above by its computed value times ``1 + γ_(m²)`` plus
  ``(2 (p + 1)² γ_(2m+2p) + u) ||H||_F`` (the corrections' rounding and the low part);
  ``tr(P X̃ P) = tr X̃ - tr(Z' X̃ Z)``, with ``Z' X̃ Z`` in the chain's arithmetic (its
  error bounded by ``γ`` times the products of absolute values, computed with it) and
  all the diagonal terms summed by ``math.fsum`` (correctly rounded). The lower bound
  subtracts ``sqrt(m) ε_K ||X_K||`` and that trace error; both bounds are moved outward by
  ``2^-40`` for the rounding of their ``log`` and ``exp``.

  The upper bound stays tight however far ``K`` goes; the lower bound needs
  ``ε_K ||X_K|| << |tr A^K| / sqrt(m)``. The recursion multiplies ``ε`` by about
  ``2 ||X_j||² / ||X_(j+1)||`` at every squaring: for a map far from normal (a plateau
  where ``||A^K||`` stays large while ``ρ^K`` is still near 1) that is 10 to 10^4 per
  squaring, which even ``u²`` cannot absorb over fifteen squarings. The interval is then
  the estimate of :attr:`LongRun.rate_low` (``proven`` false; the verdict's reason says
  "estimated"); the verdict is "marginal" only when ``1`` lies in the final interval,
  which is stated.
- **The worst transient over all batches**, ``max_k ||Φ^k||``, ``Φ^k = G A^(k-1) Ψ``:
  sampled at every ``k - 1 = 2^j`` and ``3·2^j`` and refined around the largest. Once
  ``||Φ^K|| <= 1``, sub-multiplicativity (``||Φ^(qK+r)|| <= ||Φ^K||^q ||Φ^r||``) proves that
  no later batch exceeds the largest before ``K``, and the search stops there.
- **The batch after which the error stays within 1 % of its limit** (converging) or
  **first exceeds twice its best** (diverging): the noise-free SAE of any batch ``n`` is
  ``u_n = A^(n-1) u_1 + s_{n-1}``, ``s_n = Σ_{i<n} A^i f``, one product with a vector per
  binary digit of ``n``; evaluated on a geometric grid of batches and bisected.

The bounds are for the computed map ``A`` (its own rounding, about ``1e-15`` relative per
entry, is not included: a growth rate within ``1e-13`` of 1 is beyond what the map's
coefficients can decide). docs/analysis.md has the details and the measured cases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .metrics import sae

__all__ = ["LongRun", "long_run"]

#: Largest number of squarings: ``2^MAX_DOUBLINGS`` batches (about 1e15).
MAX_DOUBLINGS = 50
#: Settled: the SAE is within this fraction of its limit ...
SETTLED = 0.01
#: ... or within this fraction of the first batch's SAE (a limit at or near 0).
SETTLED_FLOOR = 1e-4
#: Norms and SAE beyond this are infinite.
_HUGE = 1e200
#: Unit round-off of double.
_U = 2.0**-53
#: Covers the rounding of the bound arithmetic itself (a few dozen operations).
_MARGIN = 1.0 + 2.0**-40
#: Moves the bounds on ``ρ`` outward for the rounding of their ``log`` and ``exp``.
_MARGIN_LOG = 2.0**-40


@dataclass(frozen=True)
class LongRun:
    """The batch map over all batches (from repeated squaring, no window).

    Attributes
    ----------
    rate : float
        Estimate of the growth rate per batch ``ρ`` (``(||A^2K|| / ||A^K||)^(1/K)`` at the
        last ``K``).
    rate_low, rate_high : float
        Bounds on ``ρ`` for the computed map (rounding included): proven ones when
        ``proven``, otherwise the estimate ``rate ± 2 (|double - double-double| + |last
        doubling's change|)`` (within the widest proven bounds).
    proven : bool
        The bounds are the rigorous ones (see the module docstring).
    precision : str
        ``"double"`` or ``"double-double"``: the arithmetic the bounds come from.
    doublings : int
        Squarings done: the powers reach batch ``2^doublings``.
    decided : str
        ``"converges"``, ``"diverges"`` or ``"marginal"`` (``1`` within the bounds).
    worst_transient : float
        ``max_k ||Φ^k||_2`` over every batch (sampled as described above); NaN when the
        norms of the first batches were not computed (``analyze(transient=False)``).
    worst_transient_batch : int
        Where it is reached.
    best_sae : float
        Smallest noise-free SAE over all batches (from a zero batch 0).
    best_batch : int
        Where it is reached.
    horizon_batch : int or None
        Converging: the batch from which the SAE stays within 1 % of its limit (or
        within ``SETTLED_FLOOR`` of the first batch's SAE, when the limit is near 0).
        Diverging: the first batch after the best one whose SAE exceeds twice the best.
        ``None`` when not found within ``2^doublings`` batches.
    """

    rate: float
    rate_low: float
    rate_high: float
    proven: bool
    precision: str
    doublings: int
    decided: str
    worst_transient: float
    worst_transient_batch: int
    best_sae: float
    best_batch: int
    horizon_batch: int | None

    @property
    def rate_bound(self) -> float:
        """Half-width of the interval on the growth rate."""
        return 0.5 * (self.rate_high - self.rate_low)


def _gamma(n: int) -> float:
    """``γ_n = n u / (1 - n u)``, ``u = 2^-53``."""
    return n * _U / (1.0 - n * _U)


def _frobenius(X: np.ndarray) -> float:
    """``||X||_F`` computed in double: within ``γ_(X.size)`` of the exact one (relative).

    A plain loop (``einsum``), not BLAS' ``ddot``: as fast on one thread, and the BLAS
    threads of a busy machine make a 200x200 norm cost milliseconds.
    """
    big = float(np.max(np.abs(X))) if X.size else 0.0
    if not (big > 0 and math.isfinite(big)):
        return big
    k = math.frexp(big)[1]  # scaled by a power of 2 (exact): the squares neither overflow
    Y = np.ldexp(X, -k)  # nor vanish (an entry below 2^-1022 big adds below u to the norm)
    return math.ldexp(math.sqrt(float(np.einsum("ij,ij->", Y, Y))), k)


class _Chain:
    """``A^(2^j) = 2^e[j] (X[j] + L[j])`` by repeated squaring, with rounding bounds ``eps[j]``.

    ``L[j]`` is the low part of a double-double power (``dd``), zero in double.
    ``norm[j]`` is the computed ``||X[j]||_F``; ``eps[j]`` bounds ``||X̃_j - X_j||_F /
    ||X_j||_F`` for the exact ``X_j`` (module docstring).
    """

    def __init__(self, start: np.ndarray, dd: bool):
        m = start.shape[0]
        self.dd = dd
        if dd:
            from . import _double_double  # imports numba: only for a chain that needs it

            self._matmul = _double_double.matmul
            self.gamma = _double_double.gamma(m)  # on |X_hi| |X_hi|
        else:
            self.gamma = _gamma(m)  # on |X̃| |X̃|
        self.gnorm = _gamma(m * m)  # the computed Frobenius norms
        self.low = _U if dd else 0.0  # ||X̃|| within ||X_hi|| (1 ± low)
        X, e = self._normal(np.asarray(start, dtype=np.float64), 0)
        self.X, self.L, self.e, self.eps, self.norm = [X], [np.zeros_like(X)], [e], [0.0], []
        self.norm.append(_frobenius(X))
        self._learned: dict[int, tuple[float, float, float, float]] = {}

    @staticmethod
    def _normal(X: np.ndarray, e: int, L: np.ndarray | None = None) -> tuple:
        n = _frobenius(X)
        if not (n > 0 and math.isfinite(n)):
            return (X, e) if L is None else (X, L, e)
        k = math.frexp(n)[1]
        if L is None:
            return np.ldexp(X, -k), e + k
        return np.ldexp(X, -k), np.ldexp(L, -k), e + k

    def upper(self, j: int) -> float:
        """Upper bound on ``||X̃_j||_F`` (the computed power, both parts)."""
        return self.norm[j] * (1.0 + self.gnorm) * (1.0 + self.low)

    def exact_upper(self, j: int) -> float:
        """Upper bound on ``||X_j||_F`` (the exact power), ``inf`` once ``eps >= 1``."""
        eps = self.eps[j]
        return self.upper(j) / (1.0 - eps) if eps < 1.0 else math.inf

    def grow(self) -> bool:
        X, L, e, eps, n = self.X[-1], self.L[-1], self.e[-1], self.eps[-1], self.norm[-1]
        if n == 0.0 or not math.isfinite(n):
            return False
        if self.dd:
            Y, Yl = self._matmul((X, L), (X, L))
            Y, Yl, f = self._normal(Y, 2 * e, Yl)
        else:
            (Y, f), Yl = self._normal(X @ X, 2 * e), np.zeros_like(X)
        ny = _frobenius(Y)
        nx, nh = self.exact_upper(len(self.X) - 1), n * (1.0 + self.gnorm)
        err = (eps * (2.0 + eps) * nx * nx + self.gamma * nh * nh) * _MARGIN  # units 2^(2e)
        err *= 2.0 ** (2 * e - f)
        ny_low = ny * (1.0 - self.gnorm) * (1.0 - self.low)  # <= ||X̃_(j+1)||
        eps_new = err / (ny_low - err) if ny_low > err and math.isfinite(err) else math.inf
        self.X.append(Y)
        self.L.append(Yl)
        self.e.append(f)
        self.eps.append(eps_new)
        self.norm.append(ny)
        return True

    def learned(self, j: int, Z: np.ndarray | None) -> tuple[float, float, float, float]:
        """The learned part ``P X̃_j P``, ``P = I - Z Z'`` (units of ``2^e[j]``), memoized.

        Returns ``||P X̃_j P||_F`` as computed, an upper bound on it, ``tr(P X̃_j P)`` and a
        bound on that trace's rounding (module docstring). ``P X P = X - Z (Z' X) - (X Z)
        Z' + Z (Z' X Z) Z'``: rank-``p`` corrections, ``O(m² p)`` instead of two ``O(m³)``
        products; ``tr(P X P) = tr X - tr(Z' X Z)``, in double-double for a ``dd`` chain.
        """
        if j in self._learned:
            return self._learned[j]
        X, L = self.X[j], self.L[j]
        m = X.shape[0]
        terms = [*np.diag(X), *np.diag(L)]
        if Z is None:
            nrm, nrm_up, bound = self.norm[j], self.upper(j), 0.0
        else:
            p = Z.shape[1]
            ZX, XZ = Z.T @ X, X @ Z
            ZXZ = ZX @ Z
            nrm = _frobenius(X - Z @ ZX - XZ @ Z.T + Z @ (ZXZ @ Z.T))
            c = 2.0 * (p + 1) ** 2 * _gamma(2 * m + 2 * p)  # the corrections' rounding
            nrm_up = nrm * (1.0 + self.gnorm) + (c + self.low) * self.upper(j)
            aZ = np.abs(Z)
            if self.dd:
                V = self._matmul((X, L), (Z, np.zeros_like(Z)))
                M = self._matmul((np.ascontiguousarray(Z.T), np.zeros_like(Z.T)), V)
                terms += [*(-np.diag(M[0])), *(-np.diag(M[1]))]
                bound = self.gamma * (np.sum(aZ * (np.abs(X) @ aZ)) + np.sum(aZ * np.abs(V[0])))
            else:  # products of Z with V = X Z, each rounded once, summed exactly
                V = XZ
                terms += list(-(Z * V).ravel())
                bound = _gamma(m) * np.sum(aZ * (np.abs(X) @ aZ)) + _U * np.sum(aZ * np.abs(V))
            bound *= 1.0 + _gamma(m * (p + 1) + 2)  # the bound's own rounding
        tr = math.fsum(terms)  # correctly rounded
        self._learned[j] = (nrm, nrm_up, tr, float(bound) * _MARGIN + 2.0 * _U * abs(tr))
        return self._learned[j]

    def log_norm(self, j: int, Z: np.ndarray | None) -> float:
        """``log ||P A^(2^j) P||_F`` (``P = I - Z Z'``: the learned part, as the bounds)."""
        n = self.learned(j, Z)[0]
        return math.log(n) + self.e[j] * math.log(2.0) if n > 0 else -math.inf


def _bounds(chain: _Chain, Z: np.ndarray | None, m: int) -> tuple[float, float]:
    """Proven bounds on ``ρ`` from the last power ``A^K`` of the chain (module docstring)."""
    j = len(chain.X) - 1
    K = 2**j
    _, nrm_up, tr, tr_err = chain.learned(j, Z)
    err = chain.eps[j] * chain.exact_upper(j)  # >= ||X_J - X̃_J||_F, units of 2^e
    ln2e = chain.e[j] * math.log(2.0)
    top = nrm_up + err
    # |tr| - tr_err - sqrt(m) err, correctly rounded (fsum), less its last rounding
    low = math.fsum([abs(tr), -tr_err, -math.sqrt(m) * err * (1.0 + 4.0 * _U)]) / m
    low *= 1.0 - 2.0 * _U
    if not (math.isfinite(top) and math.isfinite(low)):
        return 0.0, math.inf  # an overflowed norm or bound proves nothing
    hi = math.exp((math.log(top) + ln2e) / K) * (1.0 + _MARGIN_LOG) if top > 0 else 0.0
    lo = math.exp((math.log(low) + ln2e) / K) * (1.0 - _MARGIN_LOG) if low > 0 else 0.0
    return lo, hi


def long_run(
    A: np.ndarray,
    f: np.ndarray,
    u1: np.ndarray,
    g: np.ndarray,
    P0: np.ndarray,
    R1: np.ndarray,
    R2: np.ndarray,
    unlearned: np.ndarray | None,
    window_sae: np.ndarray,
    window_norms: np.ndarray,
    sae_limit: float | None,
    beyond: bool = True,
) -> LongRun:
    """The long run of ``u_k = A u_{k-1} + f`` (see the module docstring).

    Parameters
    ----------
    A : numpy.ndarray
        ``(m, m)``: the input map on the inputs that reach the error.
    f : numpy.ndarray
        ``(m,)``: its constant term.
    u1 : numpy.ndarray
        ``(m,)``: the first batch's input (batch 0 is zero).
    g : numpy.ndarray
        ``(T+1,)``: the error with zero input.
    P0 : numpy.ndarray
        ``(T+1, m)``: the plant from those inputs to ``y0``.
    R1, R2 : numpy.ndarray
        ``Φ^k`` has the 2-norm of ``R1 A^(k-1) R2'`` on the learning part.
    unlearned : numpy.ndarray or None
        ``(m, p)`` orthonormal basis of the unlearned directions (``A z = z``), left out of
        the growth rate (by the quotient ``(I - Z Z') A (I - Z Z')``).
    window_sae : numpy.ndarray
        Noise-free SAE of batches ``1..K`` (exact, already computed).
    window_norms : numpy.ndarray
        ``||Φ^k||`` for ``k = 1..K`` (NaN where not computed).
    sae_limit : float or None
        The SAE at the limit, when it converges.
    beyond : bool, optional
        Also search beyond the window (best SAE, horizon batch, worst transient over all
        batches). Off: the growth rate and the decision only, the other figures from the
        window (``horizon_batch`` ``None``), for callers that read nothing else (tuning
        maps, bisections on the uncertainty); the squaring stops once the bounds exclude
        1, so ``rate`` and ``doublings`` are those of that squaring.

    Returns
    -------
    LongRun
        Bounds, worst transient and the horizon batch.
    """
    m = A.shape[0]
    Z = None if unlearned is None or unlearned.shape[1] == 0 else unlearned
    m_eff = m - (0 if Z is None else Z.shape[1])
    double = _Chain(A, dd=False)
    lo, hi, J = _square(double, Z, m_eff, MAX_DOUBLINGS, decided=not beyond)
    chain, precision, proven = double, "double", lo > 1.0 or hi < 1.0
    rate = _rate(double, Z)
    if not proven and m_eff:
        wide = _Chain(A, dd=True)
        lo, hi, _ = _square(wide, Z, m_eff, J, (lo, hi), decided=not beyond)
        chain, precision, proven = wide, "double-double", lo > 1.0 or hi < 1.0
        rate = _rate(wide, Z)
        if not proven:
            # the rounding bounds are too wide for this non-normal map: estimate the error
            # of the rate by the disagreement of the two precisions and the last doubling
            est = abs(rate - _rate(double, Z)) + abs(rate - _rate(wide, Z, 1))
            lo, hi = max(lo, rate - 2.0 * est), min(hi, rate + 2.0 * est)
    if m_eff == 0:
        lo, hi, rate, proven = 0.0, 0.0, 0.0, True
    decided = "converges" if hi < 1.0 else "diverges" if lo > 1.0 else "marginal"
    J = len(chain.X) - 1
    if beyond:
        found = _beyond(chain, f, u1, g, P0, R1, R2, window_sae, window_norms, sae_limit, decided)
    else:
        found = _window_only(decided, window_sae, window_norms)
    best, best_k, horizon, worst, worst_k = found
    return LongRun(
        rate=float(rate),
        rate_low=float(lo),
        rate_high=float(hi),
        proven=proven,
        precision=precision,
        doublings=J,
        decided=decided,
        worst_transient=worst,
        worst_transient_batch=worst_k,
        best_sae=best,
        best_batch=best_k,
        horizon_batch=horizon,
    )


def _window_only(
    decided: str, window_sae: np.ndarray, window_norms: np.ndarray
) -> tuple[float, int, None, float, int]:
    """Best SAE, its batch, no horizon, worst transient and its batch: the window's only."""
    ws = np.where(np.isfinite(window_sae), window_sae, np.inf)
    valid = ~np.isnan(window_norms)
    worst, worst_k = math.nan, 0
    if np.any(valid):
        worst_k = int(np.argmax(np.where(valid, window_norms, -1.0))) + 1
        worst = math.inf if decided == "diverges" else float(window_norms[worst_k - 1])
    return float(np.min(ws)), int(np.argmin(ws)) + 1, None, worst, worst_k


def _beyond(
    chain: _Chain,
    f: np.ndarray,
    u1: np.ndarray,
    g: np.ndarray,
    P0: np.ndarray,
    R1: np.ndarray,
    R2: np.ndarray,
    window_sae: np.ndarray,
    window_norms: np.ndarray,
    sae_limit: float | None,
    decided: str,
) -> tuple[float, int, int | None, float, int]:
    """Best SAE, its batch, the horizon batch, worst transient and its batch: all batches.

    The arguments are :func:`long_run`'s; the module docstring says how.
    """
    J = len(chain.X) - 1
    X = [np.asarray(x, dtype=float) for x in chain.X]
    e = chain.e
    # the vectors s_(2^j) = sum_{i < 2^j} A^i f, in true scale
    s = [np.asarray(f, dtype=float)]
    with np.errstate(all="ignore"):
        for j in range(J):
            s.append(_times(X[j] @ s[j], e[j]) + s[j])

    def u_at(n: int) -> np.ndarray:
        """``u_n`` for batch ``n >= 1``."""
        v = np.asarray(u1, dtype=float)
        k, j = n - 1, 0
        with np.errstate(all="ignore"):
            while k:
                if k & 1:
                    v = _times(X[j] @ v, e[j]) + s[j]
                k >>= 1
                j += 1
        return v

    def sae_at(n: int) -> float:
        with np.errstate(all="ignore"):
            e = g - P0 @ u_at(n)
        if not np.all(np.isfinite(e)):
            return math.inf
        val = float(sae(e))  # (50)
        return val if val < _HUGE else math.inf

    K0 = window_sae.size
    grid = sorted(
        {
            K0,
            *(
                round(K0 * 2 ** (i / 8))
                for i in range(1, 8 * max(J - int(math.log2(max(K0, 1))), 0) + 1)
            ),
        }
    )
    grid = [n for n in grid if n <= 2**J + 1]
    values = [sae_at(n) for n in grid]
    ws = np.where(np.isfinite(window_sae), window_sae, np.inf)
    best_i = int(np.argmin(ws))
    best, best_k = float(ws[best_i]), best_i + 1
    i_min = None
    for i, (n, v) in enumerate(zip(grid, values, strict=True)):
        if v < best:
            best, best_k, i_min = v, n, i
    if i_min is not None and 0 < i_min < len(grid) - 1:  # refine between the neighbours
        best_k, best = _minimize(grid[i_min - 1], best_k, grid[i_min + 1], best, sae_at)
    horizon = _horizon(decided, window_sae, grid, values, best, best_k, sae_limit, sae_at)
    worst, worst_k = _worst_transient(X, e, R1, R2, window_norms, chain)
    if decided == "diverges":
        worst = math.inf
    return best, best_k, horizon, worst, worst_k


def _square(
    chain: _Chain,
    Z: np.ndarray | None,
    m: int,
    most: int,
    bounds: tuple[float, float] = (0.0, math.inf),
    decided: bool = False,
) -> tuple[float, float, int]:
    """Square until the bounds exclude 1 and later batches add nothing, or ``most`` times.

    Returns the tightest proven bounds met (starting from ``bounds``) and the number of
    squarings. ``decided``: stop as soon as the bounds exclude 1 (the decision cannot
    change: later bounds only tighten proven ones).
    """
    lo, hi = bounds
    while True:
        j = len(chain.X) - 1
        if chain.eps[j] < 0.5:
            a, b = _bounds(chain, Z, max(m, 1))
            lo, hi = max(lo, a), min(hi, b)
        if decided and (lo > 1.0 or hi < 1.0):
            break
        if j >= 4 and _settled(chain, Z):
            break
        if j >= most or not chain.grow():
            break
    return lo, hi, len(chain.X) - 1


def _settled(chain: _Chain, Z: np.ndarray | None) -> bool:
    """Far enough that later batches add nothing: decayed to 1e-12, or grown to 1e200."""
    j = len(chain.X) - 1
    n = chain.learned(j, Z)[0]
    if n == 0.0:
        return True
    ln = math.log(n) + chain.e[j] * math.log(2.0)
    return ln < math.log(1e-12) or ln > math.log(_HUGE)


def _rate(chain: _Chain, Z: np.ndarray | None, back: int = 0) -> float:
    """The growth rate from the last three powers (``back`` squarings earlier).

    Of the learned part (``Z`` the unlearned directions, as in :func:`_bounds`): the
    whole power tends to the unit eigenvalues of ``Z``, whose rate is 1.

    With ``L_j = log ||A^(2^j)||`` of the form ``K ln ρ + p ln K + c`` (a Jordan block of
    size ``p + 1``), ``D_j = L_j - L_{j-1}`` gives ``ln ρ = (D_j - D_{j-1}) / 2^(j-2)``
    exactly; with two powers only, ``ln ρ ≈ D_j / 2^(j-1)``.
    """
    j = len(chain.X) - 1 - back
    if j < 0:
        return math.nan
    L = [chain.log_norm(i, Z) for i in range(max(j - 2, 0), j + 1)]
    if j < 1 or not all(map(math.isfinite, L)):
        return math.exp(L[-1]) if math.isfinite(L[-1]) else math.nan
    if j < 2:
        return math.exp((L[1] - L[0]) / 2 ** (j - 1))
    return math.exp(((L[2] - L[1]) - (L[1] - L[0])) / 2 ** (j - 2))


def _minimize(a: int, m: int, b: int, fm: float, f: callable) -> tuple[int, float]:
    """Smallest ``f`` on the integers of ``[a, b]``, ``f`` unimodal there, ``f(m) = fm``."""
    while b - a > 2:
        if m - a > b - m:
            c = (a + m) // 2
            fc = f(c)
            a, m, b, fm = (a, c, m, fc) if fc < fm else (c, m, b, fm)
        else:
            c = (m + b) // 2
            fc = f(c)
            a, m, b, fm = (m, c, b, fc) if fc < fm else (a, m, c, fm)
    return m, fm


def _times(v: np.ndarray, e: int) -> np.ndarray:
    """``v 2^e`` (overflowing to inf, underflowing to 0)."""
    return np.ldexp(v, int(min(max(e, -1100), 1100)))


def _bisect(lo: int, hi: int, bad: callable) -> int:
    """Last ``n`` in ``[lo, hi)`` with ``bad(n)``, given ``bad(lo)`` and not ``bad(hi)``."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if bad(mid) else (lo, mid)
    return lo


def _horizon(
    decided: str,
    window: np.ndarray,
    grid: list[int],
    values: list[float],
    best: float,
    best_k: int,
    limit: float | None,
    sae_at: callable,
) -> int | None:
    ks = list(range(1, window.size + 1)) + grid[1:]
    vs = list(window) + values[1:]
    if decided == "converges" and limit is not None:
        tol = max(SETTLED * limit, SETTLED_FLOOR * float(window[0]))

        def bad(n: int) -> bool:
            return not abs(sae_at(n) - limit) <= tol

        outside = [i for i, v in enumerate(vs) if not abs(v - limit) <= tol]
        if not outside:
            return 0
        i = outside[-1]
        if i + 1 >= len(ks):
            return None
        return _bisect(ks[i], ks[i + 1], bad) + 1 if ks[i] >= window.size else ks[i] + 1
    if decided == "diverges":

        def over(n: int) -> bool:
            return not sae_at(n) <= 2.0 * best

        for i, (k, v) in enumerate(zip(ks, vs, strict=True)):
            if k > best_k and not v <= 2.0 * best:
                if k <= window.size or i == 0:
                    return k
                return _bisect(ks[i - 1], k, lambda n: not over(n)) + 1
    return None


def _worst_transient(
    X: list[np.ndarray],
    e: list[int],
    R1: np.ndarray,
    R2: np.ndarray,
    window: np.ndarray,
    chain: _Chain,
) -> tuple[float, int]:
    """``max_k ||R1 A^(k-1) R2'||`` over the window and at ``k - 1 = 2^j, 3·2^(j-1)``."""
    valid = ~np.isnan(window)
    if not np.any(valid):  # the norms were not asked for (transient=False)
        return math.nan, 0
    best = float(np.max(window[valid]))
    best_k = int(np.argmax(np.where(valid, window, -1.0))) + 1
    if R1.size == 0:
        return max(best, 0.0), best_k
    K0 = window.size

    def norm_at(n: int) -> float:  # ||Φ^(n+1)||
        W, scale, k, j = R2.T, 0, n, 0
        with np.errstate(all="ignore"):
            while k:
                if k & 1:
                    W = X[j] @ W
                    scale += e[j]
                k >>= 1
                j += 1
            val = float(np.linalg.norm(R1 @ W, 2))
        if not (val > 0 and math.isfinite(val)):
            return 0.0 if val == 0 else math.inf
        lv = math.log(val) + scale * math.log(2.0)
        return math.exp(lv) if lv < math.log(_HUGE) else math.inf

    J = len(X) - 1
    samples = []
    for j in range(J + 1):
        for n in (2**j, 3 * 2 ** max(j - 1, 0)):
            if n >= K0 and n <= 2**J:
                samples.append(n)
    samples = sorted(set(samples))
    vals = {}
    for n in samples:
        vals[n] = norm_at(n)
        if vals[n] <= 1.0 and n > K0:
            break  # nothing later exceeds what came before (sub-multiplicativity)
        if vals[n] == math.inf:
            break
    if vals:
        n_max = max(vals, key=vals.get)
        if vals[n_max] > best:
            lo = max((n for n in vals if n < n_max), default=n_max)
            hi = min((n for n in vals if n > n_max), default=n_max)
            for _ in range(6):  # golden-section-like refinement between the neighbours
                for c in ((lo + n_max) // 2, (n_max + hi) // 2):
                    if c not in vals and c > 0:
                        vals[c] = norm_at(c)
                n_new = max(vals, key=vals.get)
                lo = max((n for n in vals if n < n_new), default=n_new)
                hi = min((n for n in vals if n > n_new), default=n_new)
                n_max = n_new
            if vals[n_max] > best:
                best, best_k = vals[n_max], n_max + 1
    return best, best_k
