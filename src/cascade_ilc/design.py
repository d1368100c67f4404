"""Designs: the cascade law (Solution 2, sections 3-4) and the non-cascade baseline (Solution 1).

A design is computed once from a model, horizons and weights, and holds every matrix
the control law needs; running batches never recomputes any of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from ._arrays import frozen, to_float_array
from .exceptions import DesignError
from .models import Cascade, SubProcess, fmt_number
from .prediction import BandedPredictor, banded_predictor, delta_t

__all__ = [
    "BaselineDesign",
    "CascadeDesign",
    "Weights",
    "design_baseline",
    "design_cascade",
]


def _horizons(N: Any, M: Any) -> tuple[int, int]:
    for name, value in (("N", N), ("M", M)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise DesignError(f"{name} must be an integer horizon, got {value!r}")
    if N < 1:
        raise DesignError(f"N must be at least 1 (prediction horizon), got {N}")
    if not 1 <= M <= N:
        raise DesignError(f"M must satisfy 1 <= M <= N = {N} (control horizon, (27)), got {M}")
    return int(N), int(M)


def _weight(name: str, value: Any, length: int, *, positive: bool) -> np.ndarray:
    what = f"a number or a sequence of {length} numbers"
    arr = to_float_array(name, value, DesignError, what)
    if arr.ndim > 1:
        raise DesignError(f"{name} must be {what}, got {arr.tolist()}")
    if arr.ndim == 0:
        arr = np.full(length, float(arr))
    if arr.size != length:
        raise DesignError(f"{name} must have {length} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"{name} must be finite, got {arr.tolist()}")
    if positive and not np.all(arr > 0):
        raise DesignError(
            f"{name} must be > 0 (the paper requires γ_i > 0, (7)), got {arr.tolist()}"
        )
    if not np.all(arr >= 0):
        raise DesignError(f"{name} must be >= 0 ((7)), got {arr.tolist()}")
    return frozen(arr)


@dataclass(frozen=True, eq=False)
class Weights:
    """Weights of the 2D cost (7): ``α_1..α_N``, ``β_0..β_{N-1}``, ``γ_0..γ_{M-1}``.

    Parameters
    ----------
    N, M : int
        Prediction and control horizons, ``1 <= M <= N``.
    alpha : float or array_like
        Tracking-error weights (29), ``>= 0``, not all zero.
    beta : float or array_like
        Weights on the batch increment of the intermediate variable (30), ``>= 0``.
        Ignored by the baseline.
    gamma : float or array_like
        Weights on the 2D input increment (31), ``> 0``.
    """

    N: int
    M: int
    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray

    def __post_init__(self) -> None:
        N, M = _horizons(self.N, self.M)
        alpha = _weight("alpha", self.alpha, N, positive=False)
        if not np.any(alpha > 0):
            raise DesignError("alpha must have a positive entry: the cost (7) would not track y_r")
        object.__setattr__(self, "N", N)
        object.__setattr__(self, "M", M)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "beta", _weight("beta", self.beta, N, positive=False))
        object.__setattr__(self, "gamma", _weight("gamma", self.gamma, M, positive=True))

    @property
    def Q(self) -> np.ndarray:
        """``diag(α)``, (29)."""
        return np.diag(self.alpha)

    @property
    def R(self) -> np.ndarray:
        """``diag(β)``, (30)."""
        return np.diag(self.beta)

    @property
    def S(self) -> np.ndarray:
        """``diag(γ)``, (31)."""
        return np.diag(self.gamma)


def _solve_spd(H: np.ndarray, rhs: np.ndarray, what: str) -> np.ndarray:
    try:
        factor = scipy.linalg.cho_factor(H)
    except np.linalg.LinAlgError:
        raise DesignError(f"{what} is not positive definite; check the weights") from None
    return scipy.linalg.cho_solve(factor, rhs)


def _check_reaches(alpha: np.ndarray, GM: np.ndarray, N: int) -> None:
    """Refuse a design whose moves cannot reach any sample that ``alpha`` weights."""
    if not np.any(GM != 0.0):
        raise DesignError(
            f"the input has no effect on the predicted outputs within N = {N} samples "
            "(the model's delay is at least the horizon): increase N"
        )
    if not np.any(alpha[:, None] * GM != 0.0):
        raise DesignError(
            f"alpha = {alpha.tolist()} weights only samples of the horizon that the input "
            "cannot reach (the model's delay): the law would never move; weight later samples"
        )


def _finite_design(what: str, **arrays: np.ndarray) -> None:
    """Refuse a design whose matrices overflowed (coefficients or weights too large)."""
    for name, arr in arrays.items():
        if not np.all(np.isfinite(arr)):
            raise DesignError(
                f"{what}: {name} is not finite: the model's coefficients or the weights are "
                "too large (or the model too unstable over the horizon) to design with"
            )


@dataclass(frozen=True, eq=False)
class CascadeDesign:
    """The integrated cascade 2D predictive ILC (Solution 2), sections 3.1-4.

    Build it with :func:`design_cascade`. All arrays are read-only.

    Attributes
    ----------
    model : Cascade
        The design model (two stages).
    weights : Weights
        Horizons and weights.
    outer, inner : BandedPredictor
        Stacked equations (12) with (14)-(15), and (13) with (16)-(17).
    K : numpy.ndarray
        ``(G1M' G0' Q G0 G1M + G1M' R G1M + S)^-1 G1M'``, ``M x N``, (32).
    P : numpy.ndarray
        ``G0' Q G0 + R``, ``N x N``.
    Gamma : numpy.ndarray
        ``K1 G0' Q``: the row that multiplies ``y_r - F0 - H0`` in (33).
    K10 : numpy.ndarray
        ``K1 P``, the inner feedback gain of (38).
    L : numpy.ndarray or None
        ``P^-1 G0' Q`` (39)-(40); ``None`` when ``P`` is singular, in which case the
        three-loop form does not exist (the integrated law still does).
    G0, G1, G1M, K1, K01, K02, K11, K12 : numpy.ndarray
        Properties, see below.
    """

    model: Cascade
    weights: Weights
    outer: BandedPredictor
    inner: BandedPredictor
    K: np.ndarray
    P: np.ndarray
    Gamma: np.ndarray
    K10: np.ndarray
    L: np.ndarray | None

    @property
    def N(self) -> int:
        """Prediction horizon."""
        return self.weights.N

    @property
    def M(self) -> int:
        """Control horizon."""
        return self.weights.M

    @property
    def predictors(self) -> tuple[BandedPredictor, ...]:
        """The stages' stacked equations, outermost first."""
        return (self.outer, self.inner)

    @property
    def G0(self) -> np.ndarray:
        """``A01^-1 B01``, (20), ``N x N``."""
        return self.outer.G

    @property
    def G1(self) -> np.ndarray:
        """``A11^-1 B11``, (23), ``N x N``."""
        return self.inner.G

    @property
    def G1M(self) -> np.ndarray:
        """First ``M`` columns of ``G1``: moves beyond ``M`` are zero, (27)."""
        return self.inner.G[:, : self.M]

    @property
    def K1(self) -> np.ndarray:
        """First row of ``K``, (33)."""
        return self.K[0]

    @property
    def K01(self) -> np.ndarray:
        """``A01^-1 B00``, multiplies ``Δk y1(t-m0+1..t-1)`` in (21) and (39)-(40)."""
        return self.outer.Fx

    @property
    def K02(self) -> np.ndarray:
        """``-A01^-1 A00``, multiplies ``y0(t-n0+1..t)`` in (21) and (39)-(40)."""
        return self.outer.Fw

    @property
    def K11(self) -> np.ndarray:
        """``A11^-1 B10``, multiplies ``Δt u(t-m1..t-1)`` in (37)-(38)."""
        return self.inner.Fx

    @property
    def K12(self) -> np.ndarray:
        """``-A11^-1 A10``, multiplies ``y1(t-n1-1..t-1)`` in (37)-(38)."""
        return self.inner.Fw


def design_cascade(
    model: Cascade,
    N: int,
    M: int,
    alpha: Any = 1.0,
    beta: Any = 1.0,
    gamma: Any = 1.0,
) -> CascadeDesign:
    r"""Design Solution 2, the cascade 2D model predictive ILC, (12)-(41).

    Minimizes, at every ``t`` of every batch ``k``, the 2D cost (7)/(28)

    .. math::

        J = \tfrac12 \hat e^T Q \hat e + \tfrac12 Δ_k \hat y_1^T R Δ_k \hat y_1
            + \tfrac12 Δ_kΔ_t u^T S Δ_kΔ_t u

    with the predictors (25) and (27).

    Parameters
    ----------
    model : Cascade
        Two-stage design model, outer (1) then inner (2).
    N, M : int
        Prediction horizon and control horizon, ``1 <= M <= N``.
    alpha, beta, gamma : float or array_like
        Weights of (29)-(31); scalars are repeated.

    Returns
    -------
    CascadeDesign
        Every matrix of the law, computed once.

    Raises
    ------
    DesignError
        On bad horizons or weights, a model with other than two stages, or a horizon
        too short for the input to act within it.
    """
    if not isinstance(model, Cascade):
        raise DesignError(f"model must be a Cascade, got {type(model).__name__}")
    if len(model.stages) != 2:
        raise DesignError(f"design_cascade handles 2 stages, got {len(model.stages)}")
    w = Weights(N, M, alpha, beta, gamma)
    outer = banded_predictor(model.outer.A, model.outer.B, w.N, shift=1)  # (12), (14)-(15)
    inner = banded_predictor(delta_t(model.inner.A), model.inner.B, w.N, shift=0)  # (13), (16)-(17)
    G0, G1 = outer.G, inner.G  # (20), (23)
    G1M = G1[:, : w.M]  # (27)
    Q, R, S = w.Q, w.R, w.S
    with np.errstate(over="ignore", invalid="ignore"):
        P = G0.T @ Q @ G0 + R
        H = G1M.T @ P @ G1M + S  # G1'G0'QG0G1 + G1'RG1 + S, (32)
    _finite_design("design_cascade", G0=G0, G1=G1, P=P, H=H)
    _check_reaches(w.alpha, G0 @ G1M, w.N)
    K = _solve_spd(H, G1M.T, "G1'G0'QG0G1 + G1'RG1 + S")  # (32)
    K1 = K[0]  # (33)
    with np.errstate(over="ignore", invalid="ignore"):
        Gamma = K1 @ G0.T @ Q  # (33)
        K10 = K1 @ P  # (38)
    _finite_design("design_cascade", K=K, Gamma=Gamma, K10=K10)
    # L (39) exists only when P is non-singular; judge by its singular values, not by a
    # solver's warning.
    sv = np.linalg.svd(P, compute_uv=False)
    L = frozen(np.linalg.solve(P, G0.T @ Q)) if sv[-1] > 1e-12 * sv[0] else None
    return CascadeDesign(
        model=model,
        weights=w,
        outer=outer,
        inner=inner,
        K=frozen(K),
        P=frozen(P),
        Gamma=frozen(Gamma),
        K10=frozen(K10),
        L=L,
    )


@dataclass(frozen=True, eq=False)
class BaselineDesign:
    """The non-cascade 2D generalized predictive ILC (Solution 1, ref. [11]).

    Designed from the series model (48) in 2D CARIMA form
    ``Δt A Δk y0 = B ΔkΔt u`` with the cost (49). Build it with
    :func:`design_baseline`.

    Attributes
    ----------
    model : SubProcess
        The series input-output model.
    weights : Weights
        Horizons and weights (``beta`` unused).
    predictor : BandedPredictor
        Stacked equations of ``Δt A`` and ``B`` (method.md); ``G`` is its dynamic
        matrix.
    K : numpy.ndarray
        ``(GM' Q GM + S)^-1 GM' Q``, ``M x N``: the minimizer of (49).
    GM, K1 : numpy.ndarray
        Properties, see below.
    """

    model: SubProcess
    weights: Weights
    predictor: BandedPredictor
    K: np.ndarray

    @property
    def predictors(self) -> tuple[BandedPredictor, ...]:
        """The stacked equations the law reads (one, of the series model)."""
        return (self.predictor,)

    @property
    def GM(self) -> np.ndarray:
        """First ``M`` columns of ``G`` (moves beyond ``M`` are zero)."""
        return self.predictor.G[:, : self.M]

    @property
    def K1(self) -> np.ndarray:
        """First row of ``K``: the move applied at ``t``."""
        return self.K[0]

    @property
    def N(self) -> int:
        """Prediction horizon."""
        return self.weights.N

    @property
    def M(self) -> int:
        """Control horizon."""
        return self.weights.M


def design_baseline(
    model: Cascade | SubProcess,
    N: int,
    M: int,
    alpha: Any = 1.0,
    gamma: Any = 1.0,
) -> BaselineDesign:
    """Design Solution 1, the non-cascade 2D-GPILC, with cost (49).

    Parameters
    ----------
    model : Cascade or SubProcess
        A cascade, whose series product (48) is used, or a strictly proper
        input-output model from ``u`` to ``y0``.
    N, M : int
        Prediction and control horizons, ``1 <= M <= N``.
    alpha, gamma : float or array_like
        Weights of (49).

    Returns
    -------
    BaselineDesign
        The baseline's matrices, computed once.

    Raises
    ------
    DesignError
        On bad horizons or weights, a model that is not strictly proper, or a horizon
        too short for the input to act within it.
    """
    if isinstance(model, Cascade):
        model = model.series()  # (48)
    if not isinstance(model, SubProcess):
        raise DesignError(f"model must be a Cascade or SubProcess, got {type(model).__name__}")
    if not model.strictly_proper:
        raise DesignError(
            f"the baseline's model must be strictly proper (y0 is measured before u is "
            f"applied): its lag-0 coefficient is {fmt_number(model.B[0])}, expected 0"
        )
    w = Weights(N, M, alpha, 0.0, gamma)
    # 2D CARIMA form of (48): Δt A Δk y0 = B ΔkΔt u, stacked as (12) (method.md)
    pred = banded_predictor(delta_t(model.A), model.B, w.N, shift=1)
    GM = pred.G[:, : w.M]
    Q = w.Q
    with np.errstate(over="ignore", invalid="ignore"):
        H = GM.T @ Q @ GM + w.S  # Hessian of (49)
    _finite_design("design_baseline", G=pred.G, H=H)
    _check_reaches(w.alpha, GM, w.N)
    K = _solve_spd(H, GM.T @ Q, "G'QG + S")
    return BaselineDesign(model=model, weights=w, predictor=pred, K=frozen(K))
