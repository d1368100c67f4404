"""The batch direction: the batch-to-batch map on the part that reaches the error and is learned."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .._arrays import frozen
from ..long_run import LongRun, long_run
from ..metrics import sae
from ..models import Cascade
from ._lifted import _Built
from ._spectra import HUGE, _null_split, _powers_norms, _spectrum, _svd
from ._terms import _causal, _disturbance_response, _frozen_complex, _lfilter

__all__ = ["LIMIT_DOUBLINGS", "BatchDirection"]


#: With unlearned directions, the SAE limit is the error after 2**LIMIT_DOUBLINGS batches.
LIMIT_DOUBLINGS = 30


@dataclass(frozen=True, eq=False)
class BatchDirection:
    """The batch-to-batch map ``Φ`` on the part that reaches the error and is learned.

    Attributes
    ----------
    eigenvalues : numpy.ndarray
        Eigenvalues of that part, by decreasing modulus.
    spectral_radius : float
        Their largest modulus: the asymptotic factor per batch.
    spectral_radius_error : float
        Estimate of its rounding error (``Φ`` is far from normal): the larger of the
        first-order bound after a diagonal similarity ``diag(r^t)`` that makes the
        dominant eigenvector flat, and the spread over nearby similarities
        (docs/analysis.md). About ``1e-3`` for the paper's ``T = 200``.
    norm : float
        Induced 2-norm of ``Φ`` on that part: below 1, the record converges
        monotonically in the 2-norm.
    norms : numpy.ndarray
        ``||Φ^k||_2`` for ``k = 1..K`` on that part (exact; ``inf`` past ``1e200``). For
        the decision only (``beyond=False``, the tuning maps), NaN at the batches that
        cannot hold the largest (:func:`_powers_norms`): ``transient_growth``,
        ``peak_batch``, ``norm`` and ``norm_growth`` are the same.
    transient_growth : float
        ``max_k ||Φ^k||_2`` over ``k <= K``.
    peak_batch : int
        The ``k`` where it is reached.
    norm_growth : float
        ``(||Φ^K|| / ||Φ^(K-q)||)^(1/q)`` over the last quarter of the ``K`` batches
        (``q = K // 4``): how ``||Φ^k||`` grows per batch at the end of the horizon.
        Singular values are well conditioned where the eigenvalues are not: when the
        spectral radius is 1 within its error, this decides (docs/analysis.md).
    invisible_inputs : tuple of int
        Samples ``t`` of ``u`` whose effect falls beyond ``T`` (the plant's delay):
        they never reach the error. Without a filter each sits on the unit circle
        (``u(t)`` is a pure integrator across batches).
    invisible_eigenvalues : numpy.ndarray
        Eigenvalues of ``Φ`` on those inputs.
    unlearned : tuple of int
        Directions of the error that the learning does not act on (``Φ v = v``): a
        sample the law never reads (the model's delay exceeds the plant's), a blind
        spot of the horizon (an error shape ``λ^t`` at the start of the batch, ``λ`` a
        root of the first row of ``E`` inside the unit disc, of gain ``|λ|^T``), an input
        shape the plant does not pass (the zero of a non-minimum-phase plant, of gain
        ``|zero|^-T``). Each has eigenvalue 1 (to ``UNLEARNED_TOL``), is left out of the
        spectral radius and keeps the value the first batches give it; reported by the
        sample where it peaks.
    uncontrollable : tuple of int
        Samples ``t`` of the error that no input can change (``t`` below the plant's
        delay): constant from batch to batch.
    input_drift : float
        At the limit, ``max |u(t,k) - u(t,k-1)|`` over the invisible inputs (0 when they
        settle; otherwise they ramp without bound while the error stays put).
    predicted_sae : numpy.ndarray
        SAE (50) of batches ``1..K`` predicted by iterating the exact map (no noise).
    error_limit : numpy.ndarray or None
        Converged error ``y_r - y0`` over ``t = 0..T`` (the fixed point reached from a
        zero batch 0), ``None`` when the learning does not converge.
    sae_limit : float or None
        Its SAE.
    drifting : bool
        The learned part converges but the unlearned directions are driven at the
        limit: they ramp by the same amount every batch (a marginal case).
    long_run : LongRun or None
        Growth rate bounds, worst transient over all batches and the batch where the
        error settles or blows up (:mod:`cascade_ilc.long_run`); ``None`` when the batch
        does not stay finite in time.
    """

    eigenvalues: np.ndarray
    spectral_radius: float
    spectral_radius_error: float
    norm: float
    norms: np.ndarray
    transient_growth: float
    peak_batch: int
    norm_growth: float
    invisible_inputs: tuple[int, ...]
    invisible_eigenvalues: np.ndarray
    unlearned: tuple[int, ...]
    uncontrollable: tuple[int, ...]
    input_drift: float
    predicted_sae: np.ndarray
    error_limit: np.ndarray | None
    sae_limit: float | None
    drifting: bool
    long_run: LongRun | None


def _tail(b: _Built) -> int:
    """Start of the invisible inputs: ``u(s)``, ``s >= start``, never reach the error."""
    n = b.T + 1
    start = max(n - b.plant.delay, 1)  # P_0[:, s] = 0 for s > T - delay
    assert not np.any(b.P[0][:, start:]), "inputs beyond T - delay reach y0"
    while start < n and np.any(b.phi_u[:start, start:] != 0.0):
        start += 1  # a filter on the stored input mixes them back: not invisible
    return start


@dataclass(frozen=True, eq=False)
class _Learning:
    """The learned part of the batch map: its spectrum, and the limit of the error."""

    eigenvalues: np.ndarray
    rho: float
    rho_err: float
    unlearned: tuple[int, ...]  # sample where each unlearned direction peaks
    e_star: np.ndarray | None  # error at the limit (None if it drifts)
    drift: np.ndarray  # increment per batch of the invisible inputs at the limit


def _error_space(
    b: _Built,
    ref: np.ndarray,
    g: np.ndarray,
    u1: np.ndarray,
    U_: np.ndarray,
    start: int,
    stable: bool,
) -> _Learning:
    """Without a filter on the stored input and outputs: ``e_k = M e_{k-1} + m``.

    ``M = I - B``, ``B = P_0 Λ^-1 E Q_e`` (``Q_e`` the filter on the error alone, if
    any), ``m = -P_0 Λ^-1 E (I - Q_e) y_r``. Samples ``U_`` below the plant's delay are
    constant. On the controllable samples ``C`` the directions the law does not learn
    from (``B z = 0``: an unread sample, an input direction the plant does not pass, such
    as the zero of a non-minimum-phase plant) have eigenvalue 1 and keep the value batch
    1 gives them; the rest converges to ``B e = M_CU e_U + m_C`` when its spectral radius
    is below 1.
    """
    n, P0 = b.T + 1, b.P[0]
    filt_e = b.filtered[2]
    # P_0 Λ^-1 = (B_0..B_{S-1} / Π A)(Π A / χ) = B_0..B_{S-1} / χ: one stable filter (the
    # product of the two matrices would lose the decay of its far entries to cancellation)
    pl = (b.plant.num[0], b.plant.char)
    with np.errstate(all="ignore"):
        EQ = b.Ew @ b.Q if filt_e else b.Ew.toarray()
        PL = _causal(*pl, EQ)
        m = -_causal(*pl, b.Ew @ ref - EQ @ ref) if filt_e else np.zeros(n)
    C = np.setdiff1d(np.arange(n), U_)
    tail = slice(start, n)
    if not np.all(np.isfinite(PL)):
        return _Learning(np.full(C.size, np.nan + 0j), math.inf, math.inf, (), None, np.zeros(0))
    B = PL[np.ix_(C, C)]
    p, Ul, sv, Vt = _null_split(B)
    if not stable:  # Λ^-1 grows like |pole|^T: no singular value is small in earnest
        p = 0
    eigenvalues, rho, err = _spectrum(np.eye(C.size) - B, skip=p)
    force = -PL[np.ix_(C, U_)] @ g[U_] + m[C]  # M_CU e_U + m_C
    keep = sv.size - p
    e_p = Vt[:keep].T @ ((Ul[:, :keep].T @ force) / sv[:keep])  # least squares, B e = f
    e1 = (g - P0 @ u1)[C]
    e_c = e_p
    unlearned: tuple[int, ...] = ()
    if p:
        # Which fixed point batch 1 leads to: iterate e <- (I - B) e + f for 2^LIMIT_DOUBLINGS
        # batches by repeated squaring. (A spectral projector Z (W'Z)^-1 W' onto the
        # directions of tiny singular value is not it: for a far-from-normal B a tiny
        # singular value need not be an eigenvalue near 0, and W'Z is then ill-conditioned.)
        Z = Vt[keep:].T
        A, c = np.eye(C.size) - B, force
        with np.errstate(all="ignore"):
            for _ in range(LIMIT_DOUBLINGS):
                A, c = A @ A, A @ c + c
            e_c = A @ e1 + c
        unlearned = tuple(int(C[np.argmax(np.abs(Z[:, j]))]) for j in range(p))
    scale = max(float(np.max(np.abs(g))), 1.0)
    drifts = np.linalg.norm(B @ e_p - force) > 1e-9 * scale * math.sqrt(C.size)
    e_star = np.array(g, dtype=float)
    e_star[C] = e_c
    # u_k - u_{k-1} = Λ^-1 E (y_r - Q_e y0_{k-1}) at the limit: 0 but on the invisible inputs
    with np.errstate(all="ignore"):
        inc = b.inv(b.Ew @ ref - EQ @ (ref - e_star))[tail]
    ok = not drifts and np.all(np.isfinite(e_star))
    return _Learning(eigenvalues, rho, err, unlearned, e_star if ok else None, inc)


def _input_space(b: _Built, f: np.ndarray, g: np.ndarray, start: int) -> _Learning:
    """With a filter on the stored record: ``u_k = Φ_u u_{k-1} + f`` is the learning part.

    (The filter mixes the inputs beyond the plant's delay back in: there is no invisible
    part unless ``Φ_u`` happens to keep one, ``start < T + 1``.)
    """
    A = b.phi_u[:start, :start]
    eigenvalues, rho, err = _spectrum(A, skip=0)
    with np.errstate(all="ignore"):
        try:
            uh = np.linalg.solve(np.eye(start) - A, f[:start])
        except np.linalg.LinAlgError:
            uh = np.full(start, np.nan)
        e_star = g - b.P[0][:, :start] @ uh
        tt = b.phi_u[start:, start:]
        if np.array_equal(tt, np.eye(tt.shape[0])):  # integrators: their increment
            inc = b.phi_u[start:, :start] @ uh + f[start:]
        elif tt.size and np.max(np.abs(np.linalg.eigvals(tt))) >= 1.0:
            inc = np.full(tt.shape[0], np.inf)
        else:
            inc = np.zeros(tt.shape[0])
    ok = bool(np.all(np.isfinite(e_star)))
    return _Learning(eigenvalues, rho, err, (), e_star if ok else None, inc)


def _batch(
    b: _Built,
    ref: np.ndarray,
    d: np.ndarray,
    K: int,
    transient: bool,
    plant: Cascade,
    stable: bool,
    beyond: bool = True,
) -> BatchDirection:
    n = b.T + 1
    filt_u, filt_y, _ = b.filtered
    start = _tail(b)
    tail = np.arange(start, n)
    P0 = b.P[0]
    yd = _disturbance_response(plant, d)
    g = ref - yd[0]  # error with zero input
    # batch 1 (batch 0 is all zeros), then u_k = Φ_u u_{k-1} + f
    ff = np.zeros(n)
    for row, poly in b.law.Y:
        ff += _lfilter(poly, [1.0], yd[row])
    with np.errstate(all="ignore"):
        u1 = b.inv(b.Ew @ ref + ff)
        f = b.psi @ np.concatenate([*yd, np.zeros(n)]) + u1
    predicted = np.full(K, math.inf)
    u = u1
    with np.errstate(all="ignore"):
        for k in range(K):
            s = float(sae(g - P0 @ u))
            if not s < HUGE:
                break
            predicted[k] = s
            u = b.phi_u @ u + f
    U_ = np.flatnonzero(~np.any(P0 != 0.0, axis=1))
    if filt_u or filt_y:
        lrn = _input_space(b, f, g, start)
    else:
        lrn = _error_space(b, ref, g, u1, U_, start, stable)
    inv_eigs = np.linalg.eigvals(b.phi_u[start:, start:]) if tail.size else np.zeros(0, complex)
    drift = float(np.max(np.abs(lrn.drift))) if lrn.drift.size and lrn.e_star is not None else 0.0
    A = b.phi_u[:start, :start]
    finite = stable and bool(np.all(np.isfinite(b.psi)) and np.all(np.isfinite(b.phi_u)))
    norms = np.full(K, math.nan)
    lr = None
    if finite:
        R1, R2, Zu = _sandwich(b, start, len(lrn.unlearned))
        if transient:
            norms = _powers_norms(R1, A, R2, K, peak_only=not beyond)
        limit = float(sae(lrn.e_star)) if lrn.e_star is not None else None
        lr = long_run(
            A, f[:start], u1[:start], g, P0[:, :start], R1, R2, Zu, predicted, norms, limit,
            beyond,
        )  # fmt: skip
    converging = lr is not None and lr.decided == "converges" and lrn.e_star is not None
    error_limit = frozen(lrn.e_star) if converging else None
    valid = ~np.isnan(norms)
    peak = int(np.argmax(np.where(valid, norms, -1.0))) + 1
    q = max(1, K // 4)
    with np.errstate(all="ignore"):
        growth_rate = float((norms[-1] / norms[-1 - q]) ** (1.0 / q)) if K > q else math.nan
    return BatchDirection(
        eigenvalues=_frozen_complex(lrn.eigenvalues),
        spectral_radius=lrn.rho,
        spectral_radius_error=lrn.rho_err,
        norm=float(norms[0]),
        norms=frozen(norms),
        transient_growth=float(np.max(norms[valid])) if np.any(valid) else math.nan,
        peak_batch=peak,
        norm_growth=growth_rate,
        invisible_inputs=tuple(int(t) for t in tail),
        invisible_eigenvalues=_frozen_complex(inv_eigs),
        unlearned=lrn.unlearned,
        uncontrollable=tuple(int(t) for t in U_),
        input_drift=drift,
        predicted_sae=frozen(predicted),
        error_limit=error_limit,
        sae_limit=float(sae(error_limit)) if error_limit is not None else None,
        drifting=lrn.e_star is None and lr is not None and lr.decided == "converges",
        long_run=lr,
    )


def _sandwich(b: _Built, start: int, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R1``, ``R2`` with ``||Φ^k|| = ||R1 A^(k-1) R2'||`` on the learning part, and ``Z``.

    ``Φ^k = Γ Φ_u^(k-1) Ψ``. The invisible inputs and the outputs they drive form an
    invariant subspace of ``Φ`` that never reaches the rest: rows and columns ``W`` of
    ``X`` outside it carry ``Φ_WW^k = Γ_W A^(k-1) Ψ_W``. The ``p`` unlearned directions
    (``Φ v = v``, ``v = Γ_W z``, ``z`` in the null space ``Z`` of ``I - A``) are factored
    out by projecting both sides onto their orthogonal complement (the quotient norm).
    ``G = Q1 R1`` and ``Ψ' = Q2 R2`` with orthonormal ``Q1``, ``Q2``: the norm is that of
    the square ``R1 A^(k-1) R2'``.
    """
    n = b.T + 1
    Gam = np.vstack([*b.P, np.eye(n)])
    W = ~np.any(Gam[:, start:] != 0.0, axis=1)
    G = Gam[np.ix_(W, np.arange(start))]
    Psi = b.psi[:start][:, W]
    A = b.phi_u[:start, :start]
    Zu = np.zeros((start, 0))
    if p:
        Zu = _svd(np.eye(start) - A)[2][start - p :].T
        V = scipy.linalg.qr(G @ Zu, mode="economic")[0]
        G = G - V @ (V.T @ G)
        Psi = Psi - (Psi @ V) @ V.T
    R1 = scipy.linalg.qr(G, mode="r")[0][: G.shape[1]]
    R2 = scipy.linalg.qr(Psi.T, mode="r")[0][: Psi.shape[0]]
    return R1, R2, Zu
