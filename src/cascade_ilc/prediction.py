"""Banded prediction matrices, (12)-(27) of the paper.

Every predictor of the paper is the same construction applied to one difference
equation ``A(q^-1) w(t) = B(q^-1) x(t)`` stacked over ``N`` rows:

``(A_past | A_fut) [w_past; w_fut] = (B_past | B_fut) [x_past; x_fut]``

- outer stage, (8) and (12): ``w = Δk y0``, ``x = Δk y1``, ``A = A0``, ``B = B0``
  strictly proper; row ``i`` is the equation at ``t + i``;
- inner stage, (9) and (13): ``w = Δk y1``, ``x = ΔkΔt u``, ``A = A'1 = Δt A1`` (10),
  ``B = B1``; row ``i`` is the equation at ``t + i - 1``;
- non-cascade baseline: ``w = Δk y0``, ``x = ΔkΔt u``, ``A = Δt A0 A1``, ``B = B0 B1``;
- a stage of a longer chain driven by a measured stage (docs/multistage.md):
  ``w = Δk y_j``, ``x = Δk y_{j+1}``, with ``x(t)`` already measured (``r = 1``).

With ``s = 1`` for a strictly proper ``B`` and ``s = 0`` otherwise, and ``r = 1``
when ``x(t)`` is known at time ``t`` (``r = 0`` otherwise, the paper's case), the
blocks are (docs/conventions.md, "Where the paper's printed sizes slip"):

- ``w_fut = w(t+s .. t+s+N-1)``, ``x_fut = x(t+r .. t+r+N-1)``;
- ``w_past = w(t+s-n .. t+s-1)`` (``n`` values);
- ``x_past = x(t+s-m .. t+r-1)`` (``m - s + r`` values).

Solving for the future gives ``w_fut = G x_fut + Fw w_past + Fx x_past`` with
``G = A_fut^-1 B_fut`` ((20), (23)), ``Fx = A_fut^-1 B_past`` and
``Fw = -A_fut^-1 A_past`` ((21), (24); these are K01, K02, K11, K12 of section 4).
"""

from __future__ import annotations

import reprlib
from dataclasses import dataclass

import numpy as np

from ._arrays import check_size, finite_matrix, frozen, to_float_array
from .exceptions import DesignError, ModelError, SimulationError
from .models import as_coefficients

__all__ = ["BandedPredictor", "banded_predictor", "delta_t"]


def delta_t(a: np.ndarray) -> np.ndarray:
    """Multiply a polynomial by ``Δt = 1 - q^-1``: ``A' = Δt A``, (10).

    Parameters
    ----------
    a : array_like
        Polynomial by lag, ``[a_0, a_1, ..., a_n]``.

    Returns
    -------
    numpy.ndarray
        ``[a_0, a_1 - a_0, ..., a_n - a_{n-1}, -a_n]`` (length ``n + 2``): ``A'_1`` of
        (10) for ``a = A1``, and ``Δt A`` of the baseline's 2D CARIMA form of (48).
    """
    return np.convolve(as_coefficients("a", a), [1.0, -1.0])


@dataclass(frozen=True, eq=False)
class BandedPredictor:
    """The stacked difference equation of one stage over a horizon, and its solution.

    Attributes
    ----------
    N : int
        Number of rows (prediction horizon).
    shift : int
        ``s``: 1 when ``B`` is strictly proper (rows at ``t + i``), 0 otherwise
        (rows at ``t + i - 1``).
    x_shift : int
        ``r``: 1 when ``x(t)`` is measured at time ``t`` (a stage driven by a
        strictly proper stage of a longer chain), else 0; ``x_fut`` starts at
        ``t + r``.
    A_past, A_fut : numpy.ndarray
        ``(A_00 | A_01)`` of (14) or ``(A_10 | A_11)`` of (16); shapes ``N x n`` and
        ``N x N``.
    B_past, B_fut : numpy.ndarray
        ``(B_00 | B_01)`` of (15) or ``(B_10 | B_11)`` of (17); shapes ``N x (m - s)``
        and ``N x N``.
    G : numpy.ndarray
        ``A_fut^-1 B_fut``, (20) or (23).
    Fx : numpy.ndarray
        ``A_fut^-1 B_past`` (K01 or K11 of section 4).
    Fw : numpy.ndarray
        ``-A_fut^-1 A_past`` (K02 or K12 of section 4).
    """

    N: int
    shift: int
    x_shift: int
    A_past: np.ndarray
    A_fut: np.ndarray
    B_past: np.ndarray
    B_fut: np.ndarray
    G: np.ndarray
    Fx: np.ndarray
    Fw: np.ndarray

    def __post_init__(self) -> None:
        N = self.N
        if isinstance(N, bool) or not isinstance(N, int | np.integer) or N < 1:
            raise DesignError(f"N must be at least 1 (prediction horizon), got {N!r}")
        if not _flag(self.shift) or not _flag(self.x_shift) or self.x_shift > self.shift:
            raise DesignError(
                f"shift and x_shift must be 0 or 1, x_shift <= shift; got {self.shift!r}, "
                f"{self.x_shift!r}"
            )
        n = np.shape(self.A_past)[-1] if np.ndim(self.A_past) == 2 else None
        m = np.shape(self.B_past)[-1] if np.ndim(self.B_past) == 2 else None
        shapes = {
            "A_past": (N, None), "A_fut": (N, N), "B_past": (N, None), "B_fut": (N, N),
            "G": (N, N), "Fx": (N, m), "Fw": (N, n),
        }  # fmt: skip
        for name, (rows, cols) in shapes.items():
            # finiteness is the design's to judge (an overflowing model is named there)
            arr = finite_matrix(name, getattr(self, name), rows, cols, DesignError, finite=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "N", int(N))

    @property
    def n_w_past(self) -> int:
        """Number of past ``w`` values the predictor reads."""
        return self.A_past.shape[1]

    @property
    def n_x_past(self) -> int:
        """Number of past ``x`` values the predictor reads."""
        return self.B_past.shape[1]

    def free_response(self, w_past: np.ndarray, x_past: np.ndarray) -> np.ndarray:
        """``Fx x_past + Fw w_past``: the future ``w`` if every future ``x`` were 0.

        Parameters
        ----------
        w_past : numpy.ndarray
            ``w(t+s-n .. t+s-1)``, oldest first (length :attr:`n_w_past`).
        x_past : numpy.ndarray
            ``x(t+s-m .. t+r-1)``, oldest first (length :attr:`n_x_past`).

        Returns
        -------
        numpy.ndarray
            ``w(t+s .. t+s+N-1)`` when ``x(t .. t+N-1) = 0`` (length ``N``). For the
            inner stage (``w = Δk y1``, ``x = ΔkΔt u``) this is ``F1`` of (24); for the
            outer stage (``w = Δk y0``, ``x = Δk y1``) it is
            ``F0 + H0 - y0(t+1..t+N, k-1)`` of (21)-(22).

        Raises
        ------
        SimulationError
            If a window has the wrong length or a value that is not finite, or the
            response overflows.
        """
        windows = []
        pairs = (("w_past", w_past, self.n_w_past), ("x_past", x_past, self.n_x_past))
        for name, value, size in pairs:
            arr = to_float_array(name, value, SimulationError, "a sequence of numbers")
            if arr.shape != (size,) or not np.all(np.isfinite(arr)):
                raise SimulationError(
                    f"{name} must hold {size} finite values, oldest first, got "
                    f"{reprlib.repr(arr.tolist())}"
                )
            windows.append(arr)
        with np.errstate(over="ignore", invalid="ignore"):
            out = self._free_response(*windows)
        if not np.all(np.isfinite(out)):
            raise SimulationError("the free response overflows: the past values are too large")
        return out

    def _free_response(self, w_past: np.ndarray, x_past: np.ndarray) -> np.ndarray:
        """:meth:`free_response` without the checks (the controllers' hot path)."""
        return self.Fx @ x_past + self.Fw @ w_past


def _flag(value: object) -> bool:
    """An integer 0 or 1 (not a bool or a float)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value in (0, 1)


def banded_predictor(
    a: np.ndarray, b: np.ndarray, N: int, *, shift: int, x_shift: int = 0
) -> BandedPredictor:
    """Build the stacked equations of ``A w = B x`` over ``N`` rows, (14)-(17).

    Parameters
    ----------
    a : numpy.ndarray
        Monic polynomial by lag, ``[1, a_1, ..., a_n]``.
    b : numpy.ndarray
        Polynomial by lag, ``[b_0, ..., b_m]``.
    N : int
        Horizon, at least 1.
    shift : {0, 1}
        1 for the row timing of (12), which needs ``b_0 = 0``; 0 for that of (13).
    x_shift : {0, 1}, optional
        1 when ``x(t)`` is already measured at ``t`` (needs ``shift = 1``); 0, the
        paper's case, otherwise.

    Returns
    -------
    BandedPredictor
        Matrices and the solved predictor.
    """
    a, b = as_coefficients("a", a), as_coefficients("b", b)
    n = a.size - 1
    m = b.size - 1
    if isinstance(N, bool) or not isinstance(N, int | np.integer) or N < 1:
        raise DesignError(f"N must be at least 1 (prediction horizon), got {N!r}")
    check_size("N x N matrices", [("N", N), ("N", N)], DesignError)
    if a[0] != 1.0:
        raise ModelError(f"a must be a monic polynomial by lag, [1, a_1, ...], got {a.tolist()}")
    s = shift
    if not _flag(s) or (s == 1 and b[0] != 0.0):
        raise DesignError(f"shift must be 0, or 1 with b_0 = 0; got shift={shift!r}, b_0={b[0]}")
    r = x_shift
    if not _flag(r) or r > s:
        raise DesignError(f"x_shift must be 0, or 1 with shift = 1; got {x_shift!r}")

    def coef(poly: np.ndarray, lag: np.ndarray) -> np.ndarray:
        inside = (lag >= 0) & (lag < poly.size)
        return np.where(inside, poly[np.clip(lag, 0, poly.size - 1)], 0.0)

    rows = np.arange(N)[:, None]  # i - 1
    fut = np.arange(N)[None, :]  # l - 1
    # Row i, future column l: A_fut[i, l] = a_{i-l}, B_fut[i, l] = b_{i-l+s-r}.
    A_fut = coef(a, rows - fut)
    B_fut = coef(b, rows - fut + s - r)
    # Past column p (1-based) holds w(t+s-n+p-1): lag i + n - p; x(t+s-m+p-1): lag i + m - p.
    A_past = coef(a, rows + n - np.arange(n)[None, :])
    B_past = coef(b, rows + m - np.arange(m - s + r)[None, :])
    from scipy.linalg import solve_triangular  # here: importing the package skips scipy

    G = solve_triangular(A_fut, B_fut, lower=True, unit_diagonal=True)
    Fx = solve_triangular(A_fut, B_past, lower=True, unit_diagonal=True)
    Fw = -solve_triangular(A_fut, A_past, lower=True, unit_diagonal=True)
    return BandedPredictor(
        N=N,
        shift=s,
        x_shift=r,
        A_past=frozen(A_past),
        A_fut=frozen(A_fut),
        B_past=frozen(B_past),
        B_fut=frozen(B_fut),
        G=frozen(G),
        Fx=frozen(Fx.reshape(N, m - s + r)),
        Fw=frozen(Fw.reshape(N, n)),
    )
