"""Double-double matrix products for :mod:`cascade_ilc.long_run` (compiled by numba).

A double-double number is an unevaluated sum ``hi + lo`` of two doubles with
``|lo| <= u |hi|`` (``u = 2^-53``), about 106 bits. :func:`matmul` multiplies two such
matrices with the compensated dot product of Ogita, Rump and Oishi (Dot2, "Accurate sum
and dot product", SIAM J. Sci. Comput. 26 (2005)): every product ``hi_A hi_B`` is split
exactly by TwoProduct (one FMA), the running sum by TwoSum, and the rounding errors are
summed apart, with the cross terms of the low parts; the pair is renormalized by a final
TwoSum. :func:`gamma` is its a-priori bound (derived in ``cascade_ilc.long_run``'s
docstring and docs/analysis.md)::

    |C̃ - (A_hi + A_lo)(B_hi + B_lo)|  <=  gamma(n) |A_hi| |B_hi|      (elementwise)

This module imports numba: :mod:`cascade_ilc.long_run` imports it only when a chain needs
double-double, so that ``import cascade_ilc`` stays free of numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["U", "gamma", "matmul"]

#: Unit round-off of double (round to nearest).
U = 2.0**-53


def gamma(n: int) -> float:
    """Elementwise relative bound of :func:`matmul` for the inner dimension ``n``.

    ``u² + γ_(n+2) u (n (1 + γ_(n+1)) + 3 + u)``, ``γ_k = k u / (1 - k u)``: about
    ``n² u²`` (``5e-28`` for ``n = 200``). Computed with a margin of ``1 + 2^-40`` for its
    own rounding.
    """

    def g(k: int) -> float:
        return k * U / (1.0 - k * U)

    return (U * U + g(n + 2) * U * (n * (1.0 + g(n + 1)) + 3.0 + U)) * (1.0 + 2.0**-40)


@intrinsic
def _fma(typingctx, a, b, c):
    """``a b + c`` with one rounding (LLVM's ``llvm.fma.f64``)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


def _matmul(Ah, Al, Bh, Bl, Ch, Cl):  # pragma: no cover - compiled
    """``C = A B`` in double-double; rows of ``C`` are accumulated along the contiguous ``j``."""
    m, n = Ah.shape
    q = Bh.shape[1]
    p = np.empty(q)
    s = np.empty(q)
    for i in range(m):
        for j in range(q):
            p[j] = 0.0
            s[j] = 0.0
        for k in range(n):
            a = Ah[i, k]
            al = Al[i, k]
            for j in range(q):
                b = Bh[k, j]
                h = a * b
                r = _fma(a, b, -h)  # TwoProduct: h + r = a b exactly
                x = p[j]
                y = x + h
                z = y - x
                e = (x - (y - z)) + (h - z)  # TwoSum: y + e = x + h exactly
                p[j] = y
                s[j] += (e + r) + _fma(a, Bl[k, j], al * b)
        for j in range(q):
            x = p[j]
            y = s[j]
            hi = x + y
            z = hi - x
            Ch[i, j] = hi
            Cl[i, j] = (x - (hi - z)) + (y - z)  # TwoSum: hi + lo = p + s exactly


_COMPILED = []


def _kernel():
    """:func:`_matmul` compiled (or loaded from numba's disk cache) once."""
    if not _COMPILED:
        try:
            _COMPILED.append(njit(cache=True, nogil=True)(_matmul))
        except RuntimeError:  # no writable cache directory: compile in every process
            _COMPILED.append(njit(nogil=True)(_matmul))
    return _COMPILED[0]


def matmul(
    A: tuple[np.ndarray, np.ndarray], B: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """``A B`` of double-double matrices ``(hi, lo)``; bound :func:`gamma` (``n`` = inner size).

    Parameters
    ----------
    A, B : tuple of numpy.ndarray
        ``(hi, lo)`` pairs, ``(m, n)`` and ``(n, q)``, ``|lo| <= u |hi|``.

    Returns
    -------
    tuple of numpy.ndarray
        ``(hi, lo)`` of the product, ``(m, q)``, renormalized (``|lo| <= u |hi|``).
    """
    Ah, Al = (np.ascontiguousarray(x, dtype=np.float64) for x in A)
    Bh, Bl = (np.ascontiguousarray(x, dtype=np.float64) for x in B)
    Ch = np.empty((Ah.shape[0], Bh.shape[1]))
    Cl = np.empty_like(Ch)
    _kernel()(Ah, Al, Bh, Bl, Ch, Cl)
    return Ch, Cl
