"""The learning filter (Q-filter): a zero-phase low-pass in the batch direction.

The standard remedy of ILC for divergence at high frequencies is to filter what the
next batch learns from (the "Q-filter" of Norrlöf and Gunnarsson, 2002, and of Bristow,
Tharayil and Alleyne, 2006). Here it acts on the stored record of the previous batch: at
the end of batch ``k`` every stored signal ``f(0..T, k)`` (each stage's output and the
input) is replaced by ``Q f`` before batch ``k + 1`` reads it. Applied to the whole
record it keeps the record consistent (away from the ends of the batch, filtered outputs
are the plant's response to the filtered input), which is what the law's increment model
``Δk y = G Δk u`` assumes; docs/analysis.md shows with the exact analysis what happens
when only some of the signals are filtered, and why the ends are treated as they are.

``Q`` is the convolution with a symmetric kernel ``h`` (no phase lag) of frequency
response ``H(ω) = 1 / (1 + (tan(ω/2) / tan(ω_c/2))^(2n))``: the magnitude of an order
``n`` digital Butterworth filter run forwards and backwards (``scipy.signal.filtfilt``),
``H(ω_c) = 1/2`` (``-6 dB``), ``H(π) = 0``. The batch is extended before filtering:

- before ``t = 0`` by its mirror image, ``f(-1-t) = f(t)``, so that no start-up
  transient pulls the start of the batch towards 0;
- beyond ``t = T`` (and beyond the mirror image) by holding ``f(T)``, as the law itself
  holds ``y_r`` and ``y0`` beyond ``T`` (docs/conventions.md, "Signals and time").
  Holding, rather than mirroring, the
  end keeps the inputs whose effect falls beyond ``T`` from being fed back into the
  samples that matter: with a mirror at ``T`` the paper's scenario diverges for cut-offs
  above about ``1.2``, with the hold only above about ``1.85`` rad/sample.

Constants pass unchanged (every row of ``Q`` sums to 1).

The compiled engine applies ``Q`` in recursive form (:func:`_recursion`) instead of as a
banded matrix: ``h(m) = sum_k R_k z_k^|m|`` for ``m != 0`` (``z_k`` the poles of the
Butterworth filter inside the unit circle), so ``Q f`` is ``f(T)`` plus ``h(0) g(t)``
plus, per conjugate pair of poles, one backward and one forward second-order real
recursion over ``g = f - f(T)``, the mirrored part of the extension entering as the
forward recursion's initial state (see :func:`_apply_recursion`); ``O(n T)`` work
instead of ``O(L T)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from ._arrays import frozen, integer, to_float_array
from .exceptions import DesignError

__all__ = ["LearningFilter"]

#: The kernel is cut where it has decayed below ``exp(-KERNEL_DECAY)`` of its peak.
KERNEL_DECAY = 40.0


def _gain(omega: np.ndarray, cutoff: float, order: int) -> np.ndarray:
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        w = np.minimum(np.abs(omega), np.pi)
        ratio = np.tan(w / 2.0) / math.tan(cutoff / 2.0)
        out = 1.0 / (1.0 + ratio ** (2 * order))
    return np.where(w >= np.pi, 0.0, out)


@lru_cache(maxsize=32)
def _kernel(cutoff: float, order: int) -> np.ndarray:
    """``h(0..L)`` of the symmetric kernel (``h(-m) = h(m)``), summing to 1 over ``Z``."""
    # H is analytic on the unit circle; h decays like exp(-δ|m|), δ the distance of the
    # nearest singularity of H from the real ω axis (where tan(ω/2)/tan(ω_c/2) is a
    # 2n-th root of -1).
    tau = math.tan(cutoff / 2.0)
    roots = tau * np.exp(1j * np.pi * (2 * np.arange(order) + 1) / (2 * order))
    delta = float(np.min(np.abs((2.0 * np.arctan(roots)).imag)))
    L = math.ceil(KERNEL_DECAY / delta) + 1
    M = 1 << max(12, math.ceil(math.log2(4 * L)))
    w = 2.0 * np.pi * np.arange(M) / M
    H = _gain(np.where(w > np.pi, 2.0 * np.pi - w, w), cutoff, order)  # H(2π - ω) = H(ω)
    h = np.fft.ifft(H).real[: L + 1]
    h /= h[0] + 2.0 * h[1:].sum()
    return frozen(h)


@lru_cache(maxsize=8)
def _matrix(cutoff: float, order: int, T: int) -> np.ndarray:
    h = _kernel(cutoff, order)
    L = h.size - 1
    n = T + 1

    def at(j: np.ndarray) -> np.ndarray:
        j = np.abs(j)
        return np.where(j <= L, h[np.minimum(j, L)], 0.0)

    t = np.arange(n)[:, None]
    s = np.arange(n)[None, :]
    Q = at(t - s) + at(t + 1 + s)  # the batch and its mirror image before t = 0
    # beyond T, and before the mirror image (m < -T-1), every sample is f(T)
    tail = np.concatenate([np.cumsum(h[::-1])[::-1], [0.0]])  # tail[j] = sum_{m >= j} h(m)
    right = tail[np.minimum(T + 1 - np.arange(n), L + 1)]
    left = tail[np.minimum(np.arange(n) + T + 2, L + 1)]
    Q[:, T] += right + left
    return frozen(Q)


#: The recursive form is used only where its impulse response matches the kernel of ``Q``
#: to this (summed over every lag: a bound on ``|Q_rec f - Q f| / max|f|``).
RECURSION_TOLERANCE = 1e-13


@lru_cache(maxsize=32)
def _recursion(cutoff: float, order: int) -> tuple[np.ndarray, float] | None:
    """``Q`` in recursive form: ``(sections, h0)``, or ``None`` where it is not exact enough.

    ``h(m) = sum_k R_k z_k^|m|`` for ``m != 0`` over the poles ``z_k`` of the order-``n``
    digital Butterworth filter ``H(z) = G (z + 1)^n / prod_j (z - z_j)`` inside the unit
    circle (analog poles ``tan(ω_c/2) exp(iπ(2k + n + 1)/(2n))`` through the bilinear
    map, ``H(1) = 1``), ``R_k = Res(H(z) H(1/z), z_k) / z_k``, and ``h(0) = h0 = 1 - 2
    sum_{m >= 1} h(m)`` (rows of ``Q`` sum to 1). One row of ``sections`` per real pole
    and per conjugate pair, ``(c1, c2, b1, b2)``: the part ``X(t) = Re(R a(t))`` of the
    pair (``R`` doubled) of the one-sided sum ``a(t) = sum_{s > t} z^(s-t) g(s)``
    satisfies ``X(t) = c1 X(t+1) - c2 X(t+2) + b1 g(t+1) + b2 g(t+2)`` with
    ``c1 = 2 Re z``, ``c2 = |z|^2``, ``b1 = Re(R z)``, ``b2 = -|z|^2 Re R`` (a real
    pole: ``c1 = z``, ``b1 = R z``, ``c2 = b2 = 0``), and so does its mirror image
    forwards in time. Checked against :func:`_kernel`: ``None`` when the two impulse
    responses differ by more than :data:`RECURSION_TOLERANCE` summed over every lag
    (clustered poles of a very low cut-off and high order): the banded matrix is used.
    """
    k = np.arange(order)
    s = math.tan(cutoff / 2.0) * np.exp(1j * np.pi * (2 * k + order + 1) / (2 * order))
    z = (1.0 + s) / (1.0 - s)
    gain = np.prod(1.0 - z) / 2.0**order
    res = np.empty(order, dtype=complex)
    for i, zi in enumerate(z):
        res_h = gain * (zi + 1.0) ** order / np.prod(np.delete(zi - z, i))
        h_inv = gain * (1.0 / zi + 1.0) ** order / np.prod(1.0 / zi - z)
        res[i] = res_h * h_inv / zi
    h0 = float(1.0 - 2.0 * np.sum(res * z / (1.0 - z)).real)
    h = _kernel(cutoff, order)
    lags = np.arange(1, h.size)
    rec_h = np.sum(res[:, None] * z[:, None] ** lags, axis=0).real
    tail = np.sum(np.abs(res) * np.abs(z) ** h.size / (1.0 - np.abs(z)))
    error = abs(h0 - h[0]) + 2.0 * (np.sum(np.abs(rec_h - h[1:])) + tail)
    if not error <= RECURSION_TOLERANCE:
        return None
    rows = []
    for zk, rk in zip(z, res, strict=True):
        if abs(zk.imag) <= 1e-12:  # the real pole of an odd order
            rows.append((zk.real, 0.0, (rk * zk).real, 0.0))
        elif zk.imag > 0:  # one of each conjugate pair, its residue doubled
            r2 = 2.0 * rk
            rows.append((2.0 * zk.real, abs(zk) ** 2, (r2 * zk).real, -(abs(zk) ** 2) * r2.real))
    return frozen(np.array(rows)), h0


def _apply_recursion(sections: np.ndarray, h0: float, f: np.ndarray) -> np.ndarray:
    """``Q f`` along the last axis through the recursive form of :func:`_recursion`.

    With ``g = f - f(T)`` (zero on the held extension), per section the backward part
    ``X(t)`` from ``X(T) = X(T+1) = 0`` down to ``X(-1)``, then the forward part (the
    mirror image before ``t = 0`` is the batch reversed, so its sum ``c(t) = sum_{s <
    t} z^(t-s) g(s)`` starts from ``c(-1) = a(0)``, ``c(0) = a(-1)``) with
    ``Y(t) = c1 Y(t-1) - c2 Y(t-2) + b1 g(t-1) + b2 g(t-2)``, ``g(-1) = g(0)``; then
    ``Q f = f(T) + h0 g + sum (X + Y)``. The compiled engine runs the same recursions
    (the specialized kernels advance each of them four samples at a time from the same
    states: the same numbers to rounding, ``_kernels._filter_lines``).
    """
    f = np.asarray(f, dtype=float)
    T = f.shape[-1] - 1
    g = f - f[..., T : T + 1]
    out = f[..., T : T + 1] + h0 * g
    for c1, c2, b1, b2 in sections:
        x1 = x2 = g1 = g2 = np.zeros(f.shape[:-1])
        for t in range(T - 1, -2, -1):  # X(T-1) .. X(-1)
            x1, x2 = (b1 * g1 + b2 * g2 - c2 * x2) + c1 * x1, x1
            if t >= 0:
                out[..., t] += x1
                g1, g2 = g[..., t], g1
        g1 = g2 = g[..., 0]
        out[..., 0] += x1  # Y(0) = X(-1), and Y(-1) = X(0) is x2
        for t in range(1, T + 1):
            x1, x2 = (b1 * g1 + b2 * g2 - c2 * x2) + c1 * x1, x1
            out[..., t] += x1
            g1, g2 = g[..., t], g1
    return out


@dataclass(frozen=True)
class LearningFilter:
    """Zero-phase low-pass ``Q`` applied to the stored batch record (a Q-filter).

    Parameters
    ----------
    cutoff : float
        ``ω_c`` in radians per sample, ``0 < ω_c < π``: the frequency where the gain
        is ``1/2``.
    order : int, optional
        ``n >= 1``, the order of the Butterworth filter run forwards and backwards;
        the gain falls as ``ω^(-2n)`` above ``ω_c``.

    Raises
    ------
    DesignError
        If ``cutoff`` is not in ``(0, π)`` or ``order`` is not an integer in ``1..8``.
    """

    cutoff: float
    order: int = 2

    def __post_init__(self) -> None:
        c = to_float_array("cutoff", self.cutoff, DesignError, "a number")
        if c.ndim != 0 or not 0.0 < float(c) < np.pi:
            raise DesignError(
                f"cutoff must be a frequency in (0, π) radians per sample, got {self.cutoff!r}"
            )
        integer("order", self.order, DesignError, minimum=1, maximum=8)
        object.__setattr__(self, "cutoff", float(c))
        object.__setattr__(self, "order", int(self.order))

    def gain(self, omega: Any) -> np.ndarray:
        """Frequency response ``H(ω)`` (real: the filter has no phase).

        Parameters
        ----------
        omega : array_like
            Frequencies in ``[0, π]``, radians per sample.

        Returns
        -------
        numpy.ndarray
            ``1 / (1 + (tan(ω/2) / tan(ω_c/2))^(2n))``, in ``[0, 1]``.
        """
        w = to_float_array("omega", omega, DesignError, "frequencies")
        if not np.all((w >= 0.0) & (w <= np.pi)):
            raise DesignError("omega must lie in [0, π] radians per sample")
        return _gain(w, self.cutoff, self.order)

    def kernel(self) -> np.ndarray:
        """The kernel ``h(0..L)``, ``h(-m) = h(m)``, of frequency response ``H``.

        Returns
        -------
        numpy.ndarray
            ``h(0), ..., h(L)`` (read-only), cut where ``|h|`` has fallen below
            ``exp(-40)`` of its peak, scaled to sum to 1 over all lags.
        """
        return _kernel(self.cutoff, self.order)

    def matrix(self, T: int) -> np.ndarray:
        """``Q`` as a ``(T + 1) x (T + 1)`` matrix: ``(Q f)(t) = sum_s Q[t, s] f(s)``.

        Parameters
        ----------
        T : int
            Last sample index of a batch, ``T >= 1``.

        Returns
        -------
        numpy.ndarray
            Read-only; rows sum to 1. Symmetric away from ``t = T``; the column of
            ``f(T)`` carries the held extension.
        """
        integer("T", T, DesignError, minimum=1, what="(a batch of T + 1 samples)")
        return _matrix(self.cutoff, self.order, int(T))

    def apply(self, x: Any, axis: int = -1) -> np.ndarray:
        """Filter signals over a batch: ``Q f`` for every signal ``f`` along ``axis``.

        Parameters
        ----------
        x : array_like
            Signals; ``x.shape[axis] = T + 1 >= 2`` samples.
        axis : int, optional
            The time axis.

        Returns
        -------
        numpy.ndarray
            Same shape as ``x``, equal to ``matrix(T) @ f`` for each signal.
        """
        arr = to_float_array("x", x, DesignError, "signals")
        if arr.ndim == 0:
            raise DesignError("x must hold at least one signal of T + 1 >= 2 samples")
        moved = np.moveaxis(arr, axis, -1)
        out = moved @ self.matrix(moved.shape[-1] - 1).T
        return np.moveaxis(out, -1, axis)

    def to_dict(self) -> dict[str, Any]:
        """The filter as plain data (the ``[design] learning_filter`` table of a scenario file).

        Returns
        -------
        dict of str to Any
            ``{"cutoff": ω_c, "order": n}``.
        """
        return {"cutoff": self.cutoff, "order": self.order}
