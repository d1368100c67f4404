"""Independent reference implementation of the cascade law for chains of S >= 2 stages.

A test oracle, written from ``docs/multistage.md`` (the chain, the batch-increment forms
(8)-(10), the cost J and the causal order) without reading the library's source, and
sharing no code with it or with ``independent_paper.py``. It takes a deliberately
different route to the same law:

* no banded matrices, no ``G_j``, no ``P_j`` recursion and no closed form: at every sample the
  predictions are obtained by *simulating* the design model's batch-increment equations
  forward over the horizon, once with the free moves ``v = 0`` and once per unit move, which
  gives the (affine) prediction of every stage as a function of ``v``;
* the cost ``J = ½ ê'Qê + ½ Σ_{i>=1} Δk ŷ_i' R_i Δk ŷ_i + ½ v'Sv`` is then minimized as a
  weighted linear least-squares problem with ``numpy.linalg.lstsq``;
* the first move is applied through (34): ``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + v_0``;
* the true chain is simulated with plain loops over ``A_i y_i = B_i y_{i+1} + d_i``,
  ``A_{S-1} y_{S-1} = B_{S-1} u + d_{S-1}`` in the causal order ``y_0..y_{S-2}(t)`` measured,
  ``u(t)`` computed, ``y_{S-1}(t)`` follows.

Windows (docs/multistage.md, "Stacked predictors"): the innermost stage predicts
``Δk y_{S-1}(t .. t+N-1)`` from ``ΔkΔt u(t .. t+N-1)``; every other stage ``j`` predicts
``Δk y_j(t+1 .. t+N)``, driven by its input's measured batch increments up to ``t`` (up to
``t - 1`` for the innermost input ``y_{S-1}``) and the predictions beyond. Batch 0 is zero;
every batch starts from rest; the previous batch's ``y_0`` and the reference are held at their
value at ``T`` beyond the end. Speed is irrelevant here.
"""

from __future__ import annotations

import numpy as np

__all__ = ["run_chain_law"]


def _at(x, s):
    """``x[s]``, zero before the batch starts."""
    return 0.0 if s < 0 else float(x[s])


def _held(x, s):
    """``x[s]`` held at its last value beyond the end of the batch."""
    return float(x[min(s, len(x) - 1)]) if s >= 0 else 0.0


def _delta_t(a):
    """Coefficients of ``(1 - q^-1) a(q^-1)`` (10)."""
    a = [float(v) for v in a] + [0.0]
    return [a[0]] + [a[j] - a[j - 1] for j in range(1, len(a))]


def _recurse(a, b, out, inp, start, stop):
    """Fill ``out[s]`` for ``s = start..stop-1`` from ``a(q) out = b(q) inp`` (dicts by time)."""
    for s in range(start, stop):
        acc = 0.0
        for j in range(len(b)):
            acc += b[j] * inp.get(s - j, 0.0)
        for j in range(1, len(a)):
            acc -= a[j] * out.get(s - j, 0.0)
        out[s] = acc / a[0]


class _ChainLaw:
    """The cascade law (33) for S stages, by simulation of the increments and least squares."""

    def __init__(self, model, N, M, alpha, beta, gamma, yr):
        self.S = len(model)
        self.model = [([float(v) for v in A], [float(v) for v in B]) for A, B in model]
        self.N, self.M = N, M
        self.q = np.broadcast_to(np.asarray(alpha, dtype=float), (N,)).copy()
        beta = np.asarray(beta, dtype=float)
        if beta.ndim < 2:  # one value or row for every stage below the outermost
            beta = np.broadcast_to(beta, (self.S - 1, N))
        self.r = [np.broadcast_to(row, (N,)).copy() for row in beta]
        self.g = np.broadcast_to(np.asarray(gamma, dtype=float), (M,)).copy()
        self.yr = np.asarray(yr, dtype=float)

    def _predict(self, t, v, y, u, py, pu):
        """Predicted batch increments of every stage for moves ``v`` (length M)."""
        S, N = self.S, self.N
        # ΔkΔt u: measured before t, the moves from t on (zero beyond M).
        ddu = {s: _at(u, s) - _at(u, s - 1) - _at(pu, s) + _at(pu, s - 1) for s in range(t)}
        for i in range(N):
            ddu[t + i] = float(v[i]) if i < len(v) else 0.0
        dy = [{s: _at(y[i], s) - _at(py[i], s) for s in range(t + 1)} for i in range(S)]
        inner = S - 1
        del dy[inner][t]  # y_{S-1}(t) is not measured yet: it is predicted
        A, B = self.model[inner]
        _recurse(_delta_t(A), B, dy[inner], ddu, t, t + N)  # (9)-(10): Δt A Δk y = B ΔkΔt u
        for j in range(S - 2, -1, -1):  # (8): A_j Δk y_j = B_j Δk y_{j+1}
            A, B = self.model[j]
            _recurse(A, B, dy[j], dy[j + 1], t + 1, t + N + 1)
        return dy

    def increment(self, t, y, u, py, pu):
        S, N, M = self.S, self.N, self.M
        free = self._predict(t, np.zeros(M), y, u, py, pu)
        unit = [self._predict(t, np.eye(M)[j], y, u, py, pu) for j in range(M)]

        def block(i):
            rows = range(t, t + N) if i == S - 1 else range(t + 1, t + N + 1)
            f = np.array([free[i][s] for s in rows])
            G = np.array([[unit[j][i][s] - free[i][s] for j in range(M)] for s in rows])
            return G, f

        # ê = y_r - y_0(k-1) - Δk ŷ_0 over t+1..t+N
        G0, f0 = block(0)
        target = np.array([_held(self.yr, t + i) - _held(py[0], t + i) for i in range(1, N + 1)])
        rows = [np.sqrt(self.q)[:, None] * G0]
        rhs = [np.sqrt(self.q) * (target - f0)]
        for i in range(1, S):
            Gi, fi = block(i)
            rows.append(np.sqrt(self.r[i - 1])[:, None] * Gi)
            rhs.append(-np.sqrt(self.r[i - 1]) * fi)
        rows.append(np.diag(np.sqrt(self.g)))
        rhs.append(np.zeros(M))
        v, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        return float(v[0])


def run_chain_law(plant, model, N, M, alpha, beta, gamma, reference, d):
    """Simulate the closed loop of the cascade law on an S-stage chain.

    Parameters
    ----------
    plant, model
        Sequences of ``(A, B)`` coefficient lists by lag, outermost stage first: the true
        chain and the design model (same number of stages ``S``; every stage but the last
        strictly proper).
    N, M
        Prediction and control horizons.
    alpha, beta, gamma
        Weights: ``alpha`` scalar or length ``N``; ``beta`` scalar, length ``N`` (every stage
        below the outermost), or shape ``(S-1, N)``; ``gamma`` scalar or length ``M``.
    reference
        ``y_r(0..T)``.
    d
        Equation errors, shape ``(S, K, T + 1)``.

    Returns
    -------
    y : ndarray, shape (S, K, T + 1)
    u : ndarray, shape (K, T + 1)
    """
    d = np.asarray(d, dtype=float)
    S, K, Tp1 = d.shape
    law = _ChainLaw(model, N, M, alpha, beta, gamma, reference)
    plant = [([float(v) for v in A], [float(v) for v in B]) for A, B in plant]
    Y = np.zeros((S, K, Tp1))
    U = np.zeros((K, Tp1))
    py, pu = np.zeros((S, Tp1)), np.zeros(Tp1)  # batch 0 is zero
    for k in range(K):
        y, u = np.zeros((S, Tp1)), np.zeros(Tp1)

        def output(i, x, t, y=y, k=k):
            A, B = plant[i]
            acc = d[i, k, t]
            for j in range(len(B)):
                acc += B[j] * _at(x, t - j)
            for j in range(1, len(A)):
                acc -= A[j] * _at(y[i], t - j)
            return acc

        for t in range(Tp1):
            for i in range(S - 2, -1, -1):  # strictly proper: inputs up to t-1 only
                y[i, t] = output(i, y[i + 1], t)
            v0 = law.increment(t, y, u, py, pu)
            u[t] = _at(u, t - 1) + pu[t] - _at(pu, t - 1) + v0  # (34)
            y[S - 1, t] = output(S - 1, u, t)
        Y[:, k], U[k] = y, u
        py, pu = y, u
    return Y, U
