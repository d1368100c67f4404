"""Designs: the cascade law (Solution 2, sections 3-4) and the non-cascade baseline (Solution 1).

A design is computed once from a model, horizons and weights, and holds every matrix
the control law needs; running batches never recomputes any of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._arrays import check_size, finite_matrix, frozen, integer, to_float_array
from .exceptions import DesignError
from .law import CollapsedLaw, collapse
from .learning_filter import LearningFilter
from .models import Cascade, SubProcess, fmt_number
from .prediction import BandedPredictor, banded_predictor, delta_t

__all__ = [
    "BaselineDesign",
    "CascadeDesign",
    "Weights",
    "design_baseline",
    "design_cascade",
    "stage_predictors",
]


def _horizons(N: Any, M: Any) -> tuple[int, int]:
    for name, value in (("N", N), ("M", M)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise DesignError(f"{name} must be an integer horizon, got {value!r}")
    if N < 1:
        raise DesignError(f"N must be at least 1 (prediction horizon), got {N}")
    check_size("N x N matrices", [("N", N), ("N", N)], DesignError)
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
        Weights on the batch increment of the intermediate variable (30), ``>= 0``:
        a number or ``N`` numbers (every stage below the outermost), or, for a chain
        of ``S`` stages, a table of ``S - 1`` rows (stages ``1..S-1``) of ``1`` or ``N``
        numbers (docs/multistage.md). Ignored by the baseline.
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
        object.__setattr__(self, "beta", _beta(self.beta, N))
        object.__setattr__(self, "gamma", _weight("gamma", self.gamma, M, positive=True))

    def betas(self, count: int) -> np.ndarray:
        """``β`` of each of ``count`` penalized stages, shape ``(count, N)``.

        Parameters
        ----------
        count : int
            Number of stages below the outermost (``S - 1``).

        Returns
        -------
        numpy.ndarray
            One row per stage ``1..S-1``; a one-row ``beta`` is repeated.
        """
        integer("count", count, DesignError, minimum=1, what="(stages below the outermost)")
        check_size("the beta table", [("count", count), ("N", self.N)], DesignError)
        rows = np.atleast_2d(self.beta)
        if rows.shape[0] == count:
            return rows
        if self.beta.ndim == 1:
            return np.broadcast_to(self.beta, (count, self.N))
        raise DesignError(
            f"beta has {rows.shape[0]} rows, expected {count} (one per stage below the "
            "outermost), or a single number or row for all of them"
        )

    @property
    def Q(self) -> np.ndarray:
        """``diag(α)``, (29)."""
        return np.diag(self.alpha)

    @property
    def R(self) -> np.ndarray:
        """``diag(β)``, (30) (the two-stage case: ``beta`` of one row)."""
        if self.beta.ndim != 1:
            raise DesignError("beta has one row per stage: use betas(count) instead of R")
        return np.diag(self.beta)

    @property
    def S(self) -> np.ndarray:
        """``diag(γ)``, (31)."""
        return np.diag(self.gamma)


def _beta(value: Any, N: int) -> np.ndarray:
    """``beta`` as ``(N,)``, or ``(rows, N)`` when given per stage."""
    what = "a number, N numbers, or one row of 1 or N numbers per stage below the outermost"
    if isinstance(value, list | tuple) and value and all(np.ndim(r) == 1 for r in value):
        rows = list(value)  # one row per stage, each of 1 or N numbers (may differ)
    else:
        arr = to_float_array("beta", value, DesignError, what)
        if arr.ndim < 2:
            return _weight("beta", arr, N, positive=False)
        if arr.ndim > 2 or arr.shape[0] == 0:
            raise DesignError(f"beta must be {what} (N = {N}), got shape {arr.shape}")
        rows = list(arr)
    out = []
    for i, row in enumerate(rows):
        r = to_float_array(f"beta[{i}]", row, DesignError, what)
        if r.ndim != 1 or r.size not in (1, N):
            raise DesignError(
                f"beta must be {what} (N = {N}), got shape {np.shape(row)} in row {i}"
            )
        out.append(_weight(f"beta[{i}]", r if r.size > 1 else r[0], N, positive=False))
    return frozen(np.stack(out))


def _solve_spd(H: np.ndarray, rhs: np.ndarray, what: str) -> np.ndarray:
    import scipy.linalg  # here: importing the package does not pay for scipy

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


def _law_arrays(law: CollapsedLaw) -> dict[str, np.ndarray]:
    """The law's coefficient arrays by name, for :func:`_finite_design`."""
    arrays = {"E": law.error, "U": law.moves}
    arrays.update({f"Y{i}": c for i, c in enumerate(law.outputs)})
    return arrays


def _check_parts(design: Any, model_kind: type, stages: int) -> None:
    """Types and shapes of a design built by hand (design_* build them right)."""
    kinds = {"model": model_kind, "weights": Weights, "law": CollapsedLaw}
    for name, kind in kinds.items():
        if not isinstance(getattr(design, name), kind):
            raise DesignError(
                f"{name} must be a {kind.__name__}, got {type(getattr(design, name)).__name__}"
            )
    preds = design.predictors
    w = design.weights
    if (
        not isinstance(preds, tuple)
        or len(preds) != stages
        or not all(isinstance(p, BandedPredictor) and p.N == w.N for p in preds)
    ):
        raise DesignError(
            f"the design needs {stages} BandedPredictor of N = {w.N} (one per stage), got {preds!r}"
        )
    law = design.law
    if law.error.shape != (w.M, w.N) or len(law.outputs) != (stages if stages > 1 else 1):
        raise DesignError(
            f"law must have M x N = ({w.M}, {w.N}) error coefficients and one output block "
            f"per stage read, got {law.error.shape} and {len(law.outputs)}"
        )
    K = finite_matrix("K", design.K, w.M, w.N, DesignError)
    object.__setattr__(design, "K", K)


@dataclass(frozen=True, eq=False)
class CascadeDesign:
    """The integrated cascade 2D predictive ILC (Solution 2), sections 3.1-4.

    Build it with :func:`design_cascade`. For a chain of ``S`` stages the names follow
    docs/multistage.md; for ``S = 2`` they are the paper's. All arrays are read-only.

    Attributes
    ----------
    model : Cascade
        The design model, outermost stage first.
    weights : Weights
        Horizons and weights.
    predictors : tuple of BandedPredictor
        Stacked equations of each stage, outermost first: (12) with (14)-(15), ...,
        (13) with (16)-(17).
    K : numpy.ndarray
        ``H^-1 G_{S-1,M}'``, ``M x N``; for two stages
        ``(G1M' G0' Q G0 G1M + G1M' R G1M + S)^-1 G1M'`` of (32).
    H : numpy.ndarray
        Hessian of the cost in the moves, ``M x M``.
    P : tuple of numpy.ndarray
        ``P_1..P_{S-1}`` with ``P_0 = Q``, ``P_j = G_{j-1}' P_{j-1} G_{j-1} + R_j``;
        for two stages ``(P_1,) = (G0' Q G0 + R,)``.
    C : tuple of numpy.ndarray
        ``K1 Π_j' P_j`` for ``j = 0..S-1``, the rows that multiply each stage's free
        response in the law; ``C[0] = Gamma``, ``C[-1] = K10``.
    Gamma : numpy.ndarray
        ``K1 Π_0' Q``, for two stages ``K1 G0' Q``: the row that multiplies
        ``y_r - F0 - H0`` in (33).
    K10 : numpy.ndarray
        ``K1 P_{S-1}``, the inner feedback gain of (38).
    L : tuple of numpy.ndarray or None
        ``L_j = P_j^-1 G_{j-1}' P_{j-1}``, ``j = 1..S-1``; for two stages
        ``(P^-1 G0' Q,)`` of (39)-(40). ``None`` when a ``P_j`` is singular, in which
        case the loop form does not exist (the integrated law still does).
    law : CollapsedLaw
        The law's coefficients over its regressors, computed once.
    learning_filter : LearningFilter or None
        Optional learning filter (Q-filter): at the end of every batch the whole stored
        record (every stage's output and the input) is replaced by its zero-phase
        low-pass ``Q f`` before the next batch learns from it (docs/analysis.md).
        ``None`` (the paper's law) by default; set it with ``design_cascade(...,
        learning_filter=...)`` or ``dataclasses.replace(design, learning_filter=...)``.
    G0, G1, G1M, K1, K01, K02, K11, K12, Pi : numpy.ndarray
        Properties, see below.
    """

    model: Cascade
    weights: Weights
    predictors: tuple[BandedPredictor, ...]
    K: np.ndarray
    H: np.ndarray
    P: tuple[np.ndarray, ...]
    C: tuple[np.ndarray, ...]
    Gamma: np.ndarray
    K10: np.ndarray
    L: tuple[np.ndarray, ...] | None
    law: CollapsedLaw
    learning_filter: LearningFilter | None = None

    def __post_init__(self) -> None:
        _check_parts(
            self, Cascade, len(self.model.stages) if isinstance(self.model, Cascade) else 0
        )
        if self.learning_filter is not None and not isinstance(
            self.learning_filter, LearningFilter
        ):
            raise DesignError(
                "learning_filter must be a LearningFilter or None, got "
                f"{type(self.learning_filter).__name__}"
            )

    @property
    def N(self) -> int:
        """Prediction horizon."""
        return self.weights.N

    @property
    def M(self) -> int:
        """Control horizon."""
        return self.weights.M

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.predictors)

    @property
    def outer(self) -> BandedPredictor:
        """Stacked equations of the outermost stage, (12)."""
        return self.predictors[0]

    @property
    def inner(self) -> BandedPredictor:
        """Stacked equations of the innermost stage, (13)."""
        return self.predictors[-1]

    @property
    def Pi(self) -> tuple[np.ndarray, ...]:
        """``Π_j = G_j ... G_{S-2}``, ``Π_{S-1} = I``: stage ``j``'s response to ``Δk y_{S-1}``."""
        out = [np.eye(self.N)]
        for pred in reversed(self.predictors[:-1]):
            out.append(pred.G @ out[-1])
        return tuple(frozen(x) for x in reversed(out))

    @property
    def G0(self) -> np.ndarray:
        """``A01^-1 B01``, (20), ``N x N`` (outermost stage)."""
        return self.outer.G

    @property
    def G1(self) -> np.ndarray:
        """``A11^-1 B11``, (23), ``N x N`` (innermost stage)."""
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


def stage_predictors(model: Cascade, N: int) -> tuple[BandedPredictor, ...]:
    """Stacked equations of every stage of a cascade, outermost first.

    Stage ``j < S-1`` (strictly proper) is (12) with ``w = Δk y_j``, ``x = Δk y_{j+1}``;
    when ``y_{j+1}`` is itself measured before ``u(t)`` (``j < S-2``), ``x(t)`` is known
    and the future ``x`` starts at ``t + 1`` (docs/multistage.md). The innermost stage
    is (13) with ``A'`` of (10).

    Parameters
    ----------
    model : Cascade
        The design model.
    N : int
        Prediction horizon.

    Returns
    -------
    tuple of BandedPredictor
        One per stage.
    """
    if not isinstance(model, Cascade):
        raise DesignError(f"model must be a Cascade, got {type(model).__name__}")
    S = len(model.stages)
    preds = [
        banded_predictor(st.A, st.B, N, shift=1, x_shift=int(j < S - 2))  # (12), (14)-(15)
        for j, st in enumerate(model.stages[:-1])
    ]
    preds.append(banded_predictor(delta_t(model.inner.A), model.inner.B, N, shift=0))  # (13)
    return tuple(preds)


def design_cascade(
    model: Cascade,
    N: int,
    M: int,
    alpha: Any = 1.0,
    beta: Any = 1.0,
    gamma: Any = 1.0,
    *,
    learning_filter: LearningFilter | None = None,
) -> CascadeDesign:
    r"""Design Solution 2, the cascade 2D model predictive ILC, (12)-(41).

    Minimizes, at every ``t`` of every batch ``k``, the 2D cost (7)/(28)

    .. math::

        J = \tfrac12 \hat e^T Q \hat e + \tfrac12 Δ_k \hat y_1^T R Δ_k \hat y_1
            + \tfrac12 Δ_kΔ_t u^T S Δ_kΔ_t u

    with the predictors (25) and (27). For a chain of ``S > 2`` stages the cost has one
    ``β`` term per stage below the outermost and the predictors are chained
    (docs/multistage.md); ``S = 2`` is the paper's design.

    Parameters
    ----------
    model : Cascade
        Design model, outermost stage (1) first, innermost (2) last.
    N, M : int
        Prediction horizon and control horizon, ``1 <= M <= N``.
    alpha, beta, gamma : float or array_like
        Weights of (29)-(31); scalars are repeated. ``beta`` may give one row per
        stage below the outermost (see :class:`Weights`).
    learning_filter : LearningFilter, optional
        A learning filter applied to the stored record between batches (not in the
        paper; see :class:`CascadeDesign`).

    Returns
    -------
    CascadeDesign
        Every matrix of the law, computed once.

    Raises
    ------
    DesignError
        On bad horizons or weights, or a horizon too short for the input to act
        within it.
    """
    if not isinstance(model, Cascade):
        raise DesignError(f"model must be a Cascade, got {type(model).__name__}")
    w = Weights(N, M, alpha, beta, gamma)
    S = len(model.stages)
    R = [np.diag(b) for b in w.betas(S - 1)]  # (30), one per stage below the outermost
    preds = stage_predictors(model, w.N)
    GM = preds[-1].G[:, : w.M]  # (27)
    with np.errstate(over="ignore", invalid="ignore"):
        P = [w.Q]  # P_0 = Q; P_j = G_{j-1}' P_{j-1} G_{j-1} + R_j (docs/multistage.md)
        for j in range(1, S):
            P.append(preds[j - 1].G.T @ P[-1] @ preds[j - 1].G + R[j - 1])
        H = GM.T @ P[-1] @ GM + w.S  # G1'G0'QG0G1 + G1'RG1 + S, (32)
    _finite_design(
        "design_cascade", **{f"G{j}": p.G for j, p in enumerate(preds)}, P=np.stack(P), H=H
    )
    Pi = [np.eye(w.N)]  # Π_{S-1} = I, Π_j = G_j Π_{j+1}
    for pred in reversed(preds[:-1]):
        Pi.insert(0, pred.G @ Pi[0])
    _check_reaches(w.alpha, Pi[0] @ GM, w.N)
    K = _solve_spd(H, GM.T, "the Hessian G1'G0'QG0G1 + G1'RG1 + S")  # (32)
    with np.errstate(over="ignore", invalid="ignore"):
        W = [Pi[j].T @ P[j] for j in range(S)]  # bracket: Π_0'Q e - sum_j Π_j' P_j F_j
        C = [K[0] @ Wj for Wj in W]  # (33): C_0 = K1 G0'Q = Gamma, C_{S-1} = K1 P = K10
        law = collapse(K, preds, tuple(W), W[0], H)
    _finite_design("design_cascade", K=K, C=np.stack(C), **_law_arrays(law))
    C = [frozen(x) for x in C]
    return CascadeDesign(
        model=model,
        weights=w,
        predictors=preds,
        K=frozen(K),
        H=frozen(H),
        P=tuple(frozen(x) for x in P[1:]),
        C=tuple(frozen(x) for x in C),
        Gamma=C[0],
        K10=C[-1],
        L=_loop_gains(preds, P),
        law=law,
        learning_filter=learning_filter,
    )


def _loop_gains(preds: tuple[BandedPredictor, ...], P: list[np.ndarray]) -> tuple | None:
    """``L_j = P_j^-1 G_{j-1}' P_{j-1}`` (39), or ``None`` if some ``P_j`` is singular.

    Judged by singular values, not by a solver's warning.
    """
    gains = []
    for j in range(1, len(P)):
        sv = np.linalg.svd(P[j], compute_uv=False)
        if not sv[-1] > 1e-12 * sv[0]:
            return None
        gains.append(frozen(np.linalg.solve(P[j], preds[j - 1].G.T @ P[j - 1])))
    return tuple(gains)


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
        Stacked equations of ``Δt A`` and ``B`` (docs/conventions.md, "The non-cascade
        baseline"); ``G`` is its dynamic matrix.
    K : numpy.ndarray
        ``(GM' Q GM + S)^-1 GM' Q``, ``M x N``: the minimizer of (49).
    law : CollapsedLaw
        The law's coefficients over its regressors (it reads ``y0`` only).
    GM, K1 : numpy.ndarray
        Properties, see below.
    """

    model: SubProcess
    weights: Weights
    predictor: BandedPredictor
    K: np.ndarray
    law: CollapsedLaw

    def __post_init__(self) -> None:
        _check_parts(self, SubProcess, 1)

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
    # 2D CARIMA form of (48): Δt A Δk y0 = B ΔkΔt u, stacked as (12) (docs/conventions.md)
    pred = banded_predictor(delta_t(model.A), model.B, w.N, shift=1)
    GM = pred.G[:, : w.M]
    Q = w.Q
    with np.errstate(over="ignore", invalid="ignore"):
        H = GM.T @ Q @ GM + w.S  # Hessian of (49)
    _finite_design("design_baseline", G=pred.G, H=H)
    _check_reaches(w.alpha, GM, w.N)
    KG = _solve_spd(H, GM.T, "G'QG + S")
    with np.errstate(over="ignore", invalid="ignore"):
        K = KG @ Q
        law = collapse(KG, (pred,), (Q,), Q, H)
    _finite_design("design_baseline", K=K, **_law_arrays(law))
    return BaselineDesign(model=model, weights=w, predictor=pred, K=frozen(K), law=law)
