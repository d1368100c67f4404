"""Independent reference implementation of the paper's closed loop (a test oracle).

This module re-implements, from the paper "A New Design Method of a Cascade Iterative Learning
Control (ILC) for the Batch/Repetitive Processes" and the project's
design notes (now ``docs/conventions.md``) alone,
the cascade 2D predictive ILC (Solution 2) and the non-cascade 2D-GPILC baseline (Solution 1),
together with the true two-stage CARMA plant they drive.  It was written without reading the
library's source (``src/cascade_ilc``); it shares no code with it and deliberately uses a
different style:

* the lifted matrices ``(A00|A01)``, ``(B00|B01)``, ``(A10|A11)``, ``(B10|B11)`` of (14)-(17)
  are filled in element by element, exactly as the paper prints them, with the sizes that
  docs/conventions.md pins down (``N x (N+n0)``, ``N x (N+m0-1)``, ``N x (N+n1+1)``,
  ``N x (N+m1)``);
* the past/future vectors of (12)-(13) are assembled sample by sample at every ``t``;
* ``F0``, ``H0`` (21)-(22) and ``F1`` (24) are evaluated with explicit matrix inverses at every
  step, ``K`` comes from (32), and the applied input from the integrated law (33)/(34):
  ``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + K1 [ ... ]``;
* Solution 1 uses the series model ``A = A0 A1``, ``B = B0 B1`` (48) in the 2D CARIMA form
  ``Δt A Δk y0 = B ΔkΔt u``, lifted the same way as (12)/(14)/(15), the prediction
  ``ŷ0(t+i|t,k) = y0(t+i,k-1) + Δk ŷ0(t+i|t,k)`` and the cost (49);
* the plant is simulated with plain loops over the difference equations
  ``A0 y0 = B0 y1 + d0`` and ``A1 y1 = B1 u + d1`` (disturbances are equation errors).

Conventions (docs/conventions.md): batches ``k = 1..K`` over ``t = 0..T``; every batch starts
from rest
(signals are zero for ``t < 0``); batch 0 is all zeros; beyond ``T`` the reference and the
previous batch's ``y0`` are held at their value at ``t = T``; inside one sample, ``y0(t)`` is
measured first, then ``u(t)`` is computed, then ``y1(t)`` follows.

Speed is irrelevant here: this is only meant to be obviously faithful to the paper.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "lifted_A",
    "lifted_B_inner",
    "lifted_B_strict",
    "paper_cascade_matrices",
    "run_paper_law",
]


# --------------------------------------------------------------------------------------------
# Lifted (banded) matrices, element by element
# --------------------------------------------------------------------------------------------
def lifted_A(a, N):
    """Return ``(Past | Future)`` of the banded matrix (14) / (16) for a monic ``a``.

    ``a = [1, a_1, ..., a_n]``.  The full matrix is ``N x (N + n)``; row ``i`` (1-based) reads
    ``a_n, a_{n-1}, ..., a_1, 1`` starting at column ``i`` (1-based).  The first ``n`` columns
    multiply the past block, the last ``N`` the future block.
    """
    a = [float(x) for x in a]
    n = len(a) - 1
    full = np.zeros((N, N + n))
    for i in range(N):
        for col in range(n + 1):
            # column i+col holds a_{n-col}
            full[i, i + col] = a[n - col]
    return full[:, :n], full[:, n:]


def lifted_B_strict(b, N):
    """Return ``(B00 | B01)`` of (15) for a strictly proper ``b = [0, b_1, ..., b_m]``.

    The full matrix is ``N x (N + m - 1)``; row ``i`` (1-based) reads ``b_m, ..., b_2, b_1``
    starting at column ``i``.  The first ``m - 1`` columns multiply the past block
    ``Δk y1(t-m+1 .. t-1)``, the last ``N`` the future block ``Δk y1(t .. t+N-1)``.
    """
    b = [float(x) for x in b]
    if b[0] != 0.0:
        raise ValueError("strictly proper polynomial expected (lag-0 coefficient 0)")
    m = len(b) - 1
    full = np.zeros((N, N + m - 1))
    for i in range(N):
        for col in range(m):
            # column i+col holds b_{m-col}
            full[i, i + col] = b[m - col]
    return full[:, : m - 1], full[:, m - 1 :]


def lifted_B_inner(b, N):
    """Return ``(B10 | B11)`` of (17) for ``b = [b_0, b_1, ..., b_m]``.

    The full matrix is ``N x (N + m)``; row ``i`` (1-based) reads ``b_m, ..., b_1, b_0``
    starting at column ``i``.  The first ``m`` columns multiply the past block
    ``ΔkΔt u(t-m .. t-1)``, the last ``N`` the future block ``ΔkΔt u(t .. t+N-1)``.
    """
    b = [float(x) for x in b]
    m = len(b) - 1
    full = np.zeros((N, N + m))
    for i in range(N):
        for col in range(m + 1):
            full[i, i + col] = b[m - col]
    return full[:, :m], full[:, m:]


def _weights(w, n, name):
    w = np.asarray(w, dtype=float)
    if w.ndim == 0:
        return np.full(n, float(w))
    if w.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have length {n}")
    return w.copy()


def _poly_mul(p, q):
    out = [0.0] * (len(p) + len(q) - 1)
    for i, pi in enumerate(p):
        for j, qj in enumerate(q):
            out[i + j] += float(pi) * float(qj)
    return out


def _delta_t(a):
    """Coefficients of ``(1 - q^-1) a(q^-1)``, (10)."""
    a = [float(x) for x in a] + [0.0]
    return [a[0]] + [a[j] - a[j - 1] for j in range(1, len(a))]


def paper_cascade_matrices(model_stages, N, M, alpha, beta, gamma):
    """Return the Solution 2 design quantities as a dict (for inspection and tests).

    Keys: ``A00, A01, B00, B01, A10, A11, B10, B11, G0, G1, G1M, Q, R, S, K, K1``.
    """
    (A0, B0), (A1, B1) = model_stages
    A00, A01 = lifted_A(A0, N)
    B00, B01 = lifted_B_strict(B0, N)
    A10, A11 = lifted_A(_delta_t(A1), N)
    B10, B11 = lifted_B_inner(B1, N)
    G0 = np.linalg.inv(A01) @ B01  # (20)
    G1 = np.linalg.inv(A11) @ B11  # (23)
    G1M = G1[:, :M]  # (27)
    Q = np.diag(_weights(alpha, N, "alpha"))  # (29)
    R = np.diag(_weights(beta, N, "beta"))  # (30)
    S = np.diag(_weights(gamma, M, "gamma"))  # (31)
    K = np.linalg.inv(G1M.T @ G0.T @ Q @ G0 @ G1M + G1M.T @ R @ G1M + S) @ G1M.T  # (32)
    return {
        "A00": A00,
        "A01": A01,
        "B00": B00,
        "B01": B01,
        "A10": A10,
        "A11": A11,
        "B10": B10,
        "B11": B11,
        "G0": G0,
        "G1": G1,
        "G1M": G1M,
        "Q": Q,
        "R": R,
        "S": S,
        "K": K,
        "K1": K[0, :],
    }


# --------------------------------------------------------------------------------------------
# Signal access with the paper's boundary conventions
# --------------------------------------------------------------------------------------------
def _past(x, s):
    """Value of a batch signal at sample ``s`` (zero before the batch starts)."""
    return 0.0 if s < 0 else float(x[s])


def _held(x, s):
    """Value at ``s`` with the signal held at its last value beyond the end of the batch."""
    if s < 0:
        return 0.0
    return float(x[min(s, len(x) - 1)])


# --------------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------------
def run_paper_law(
    plant_stages,
    model_stages,
    N,
    M,
    alpha,
    beta,
    gamma,
    reference,
    d0,
    d1,
    solution="solution2",
):
    """Simulate ``K`` batches of the paper's closed loop and return ``(y0, y1, u)``.

    Parameters
    ----------
    plant_stages, model_stages
        ``((A0, B0), (A1, B1))``: coefficient lists by lag of the true plant and of the design
        model; ``A = [1, a_1, ...]``, ``B0 = [0, b_{0,1}, ...]``, ``B1 = [b_{1,0}, ...]``.
    N, M
        Prediction and control horizons.
    alpha, beta, gamma
        Weights (scalars, or arrays of lengths ``N``, ``N``, ``M``).  ``beta`` is ignored by
        Solution 1.
    reference
        ``y_r(0..T)``, length ``T + 1``.
    d0, d1
        Equation-error disturbances, arrays of shape ``(K, T + 1)``.
    solution
        ``"solution2"`` (cascade ILC, this paper) or ``"solution1"`` (non-cascade baseline).

    Returns
    -------
    y0, y1, u : ndarray, each of shape ``(K, T + 1)``.
    """
    d0 = np.asarray(d0, dtype=float)
    d1 = np.asarray(d1, dtype=float)
    yr = np.asarray(reference, dtype=float)
    K_batches, Tp1 = d0.shape
    if d1.shape != d0.shape or yr.shape != (Tp1,):
        raise ValueError("inconsistent shapes")
    (pA0, pB0), (pA1, pB1) = plant_stages
    pA0 = [float(x) for x in pA0]
    pB0 = [float(x) for x in pB0]
    pA1 = [float(x) for x in pA1]
    pB1 = [float(x) for x in pB1]
    if pB0[0] != 0.0:
        raise ValueError("the outer plant must be strictly proper")

    if solution == "solution2":
        step = _Solution2(model_stages, N, M, alpha, beta, gamma, yr)
    elif solution == "solution1":
        step = _Solution1(model_stages, N, M, alpha, gamma, yr)
    else:
        raise ValueError(f"unknown solution {solution!r}")

    Y0 = np.zeros((K_batches, Tp1))
    Y1 = np.zeros((K_batches, Tp1))
    U = np.zeros((K_batches, Tp1))
    prev_y0 = np.zeros(Tp1)  # batch 0 is all zeros
    prev_y1 = np.zeros(Tp1)
    prev_u = np.zeros(Tp1)
    for kk in range(K_batches):
        y0 = np.zeros(Tp1)
        y1 = np.zeros(Tp1)
        u = np.zeros(Tp1)
        for t in range(Tp1):
            # 1. y0(t, k) is measured: A0 y0 = B0 y1 + d0 (B0 strictly proper)
            acc = d0[kk, t]
            for j in range(1, len(pA0)):
                acc -= pA0[j] * _past(y0, t - j)
            for j in range(1, len(pB0)):
                acc += pB0[j] * _past(y1, t - j)
            y0[t] = acc
            # 2. u(t, k) is computed from y0(0..t), y1(0..t-1), u(0..t-1) and batch k-1
            ddu = step.increment(t, y0, y1, u, prev_y0, prev_y1, prev_u)
            u[t] = _past(u, t - 1) + prev_u[t] - _past(prev_u, t - 1) + ddu
            # 3. y1(t, k) follows: A1 y1 = B1 u + d1
            acc = d1[kk, t]
            for j in range(1, len(pA1)):
                acc -= pA1[j] * _past(y1, t - j)
            for j in range(len(pB1)):
                acc += pB1[j] * _past(u, t - j)
            y1[t] = acc
        Y0[kk], Y1[kk], U[kk] = y0, y1, u
        prev_y0, prev_y1, prev_u = y0, y1, u
    return Y0, Y1, U


def _ddu(u, prev_u, s):
    """ΔkΔt u(s, k) = u(s,k) - u(s-1,k) - u(s,k-1) + u(s-1,k-1)."""
    return _past(u, s) - _past(u, s - 1) - _past(prev_u, s) + _past(prev_u, s - 1)


class _Solution2:
    """The integrated cascade law (33), everything recomputed with explicit inverses."""

    def __init__(self, model_stages, N, M, alpha, beta, gamma, yr):
        (A0, B0), (A1, B1) = model_stages
        self.N = N
        self.n0 = len(A0) - 1
        self.m0 = len(B0) - 1
        self.n1 = len(A1) - 1
        self.m1 = len(B1) - 1
        self.mats = paper_cascade_matrices(model_stages, N, M, alpha, beta, gamma)
        self.yr = yr

    def increment(self, t, y0, y1, u, prev_y0, prev_y1, prev_u):
        N, n0, m0, n1, m1 = self.N, self.n0, self.m0, self.n1, self.m1
        m = self.mats
        # (12): y0(t-n0+1 .. t) of batches k and k-1, y0(t+1 .. t+N) of batch k-1
        y0_past = np.array([_past(y0, s) for s in range(t - n0 + 1, t + 1)])
        y0_past_prev = np.array([_past(prev_y0, s) for s in range(t - n0 + 1, t + 1)])
        y0_fut_prev = np.array([_held(prev_y0, s) for s in range(t + 1, t + N + 1)])
        # (12): Δk y1(t-m0+1 .. t-1)
        dy1_past0 = np.array([_past(y1, s) - _past(prev_y1, s) for s in range(t - m0 + 1, t)])
        # (13): Δk y1(t-n1-1 .. t-1) and ΔkΔt u(t-m1 .. t-1)
        dy1_past1 = np.array([_past(y1, s) - _past(prev_y1, s) for s in range(t - n1 - 1, t)])
        ddu_past = np.array([_ddu(u, prev_u, s) for s in range(t - m1, t)])

        inv_A01 = np.linalg.inv(m["A01"])
        inv_A11 = np.linalg.inv(m["A11"])
        F0 = inv_A01 @ (m["B00"] @ dy1_past0) - inv_A01 @ (m["A00"] @ y0_past)  # (21)
        H0 = inv_A01 @ (m["A00"] @ y0_past_prev) + y0_fut_prev  # (22)
        F1 = inv_A11 @ (m["B10"] @ ddu_past) - inv_A11 @ (m["A10"] @ dy1_past1)  # (24)
        yr_fut = np.array([_held(self.yr, s) for s in range(t + 1, t + N + 1)])
        G0, Q, R = m["G0"], m["Q"], m["R"]
        bracket = G0.T @ Q @ (yr_fut - F0 - H0) - (G0.T @ Q @ G0 + R) @ F1  # (32)-(33)
        return float(m["K1"] @ bracket)


class _Solution1:
    """Non-cascade 2D-GPILC (ref. [11]) on the series model (48), cost (49)."""

    def __init__(self, model_stages, N, M, alpha, gamma, yr):
        (A0, B0), (A1, B1) = model_stages
        A = _poly_mul(A0, A1)  # (48)
        B = _poly_mul(B0, B1)
        Abar = _delta_t(A)  # Δt A, acting on Δk y0
        self.N = N
        self.na = len(Abar) - 1  # past Δk y0(t-na+1 .. t)
        self.mb = len(B) - 1  # past ΔkΔt u(t-mb+1 .. t-1)
        self.Ap, self.Af = lifted_A(Abar, N)
        self.Bp, self.Bf = lifted_B_strict(B, N)
        G = np.linalg.inv(self.Af) @ self.Bf
        GM = G[:, :M]
        Q = np.diag(_weights(alpha, N, "alpha"))
        S = np.diag(_weights(gamma, M, "gamma"))
        self.K = np.linalg.inv(GM.T @ Q @ GM + S) @ GM.T @ Q
        self.yr = yr

    def increment(self, t, y0, y1, u, prev_y0, prev_y1, prev_u):
        N = self.N
        dy0_past = np.array(
            [_past(y0, s) - _past(prev_y0, s) for s in range(t - self.na + 1, t + 1)]
        )
        ddu_past = np.array([_ddu(u, prev_u, s) for s in range(t - self.mb + 1, t)])
        inv_Af = np.linalg.inv(self.Af)
        F = inv_Af @ (self.Bp @ ddu_past) - inv_Af @ (self.Ap @ dy0_past)
        y0_fut_prev = np.array([_held(prev_y0, s) for s in range(t + 1, t + N + 1)])
        yr_fut = np.array([_held(self.yr, s) for s in range(t + 1, t + N + 1)])
        # ŷ0 = y0(k-1) + G v + F; minimise (49)
        return float(self.K[0, :] @ (yr_fut - y0_fut_prev - F))
