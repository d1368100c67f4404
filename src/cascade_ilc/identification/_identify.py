"""The entry point :func:`identify`: settings, training and held-out batches, every stage."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._arrays import frozen, integer
from ..exceptions import IdentificationError
from ._data import BatchData
from ._fit import HANDLINGS, _fit, _outputs, _Stage
from ._orders import CRITERIA, _criteria, _max_orders, _orders_of, _select, _stage
from ._report import Identification, StageFit, _correlations, _ljung_box, _nrmse_fit

__all__ = ["identify"]

#: Validation schemes of the held-out figures.
VALIDATIONS = ("k-fold", "last")


def _ndtri(p: float) -> float:
    """The standard normal quantile; scipy.special is imported only here."""
    import scipy.special

    return float(scipy.special.ndtri(p))


def _check_choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise IdentificationError(
            f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}"
        )
    return value


def _folds(train: Sequence[int], folds: int) -> list[list[int]]:
    n = min(folds, len(train))
    return [list(part) for part in np.array_split(np.asarray(train), n) if part.size]


def identify(
    data: BatchData,
    *,
    orders: Any = "auto",
    disturbance: str = "profile",
    criterion: str = "bic",
    validate: str = "k-fold",
    max_orders: Sequence[int] = (3, 3, 3),
    folds: int = 5,
    lags: int = 20,
    confidence: float = 0.99,
) -> Identification:
    """Identify every stage of a cascade from recorded batches, each on its own.

    Stage ``i`` is fitted on ``(x_i, y_i)`` = ``(y_{i+1}, y_i)``, the innermost on
    ``(u, y_{S-1})``, by least squares on the equation error of (1)-(2) (QR of each
    batch's regressor, then of the stacked triangular factors: the same solution as
    ``lstsq`` on all rows, never the normal equations).

    Parameters
    ----------
    data : BatchData
        The recorded batches (:func:`read_batches`).
    orders : "auto" or sequence of (int, int, int), optional
        ``(na, nb, delay)`` of every stage, outermost first (an entry may be
        ``"auto"``); ``"auto"`` chooses them over ``max_orders`` by ``criterion``.
    disturbance : str, optional
        Handling of the repeatable disturbance, one of :data:`HANDLINGS`.
    criterion : str, optional
        ``"bic"``, ``"aic"`` or ``"lobo"`` (leave-one-batch-out mean squared
        prediction error; for ``"profile"`` the profile is kept from all batches).
    validate : str, optional
        ``"k-fold"``: the model is fitted on every batch and the held-out figures are
        cross-validated over ``folds`` contiguous groups of batches; ``"last"``: the last
        fifth of the batches (at least one) is held out of the fit.
    max_orders : sequence of int, optional
        Largest ``(na, nb, delay)`` of the search.
    folds : int, optional
        Groups of the k-fold validation.
    lags : int, optional
        Lags ``h`` of the whiteness test and the correlations.
    confidence : float, optional
        Level of the correlation bands.

    Returns
    -------
    Identification
        Every stage's model, standard errors, fit figures and tests.

    Raises
    ------
    IdentificationError
        On unknown settings, or too few batches for the orders.
    """
    if not isinstance(data, BatchData):
        raise IdentificationError(f"data must be a BatchData, got {type(data).__name__}")
    handling = _check_choice("disturbance", disturbance, HANDLINGS)
    crit = _check_choice("criterion", criterion, CRITERIA)
    val = _check_choice("validate", validate, VALIDATIONS)
    given = _orders_of(orders, data.stages)
    mo = _max_orders(max_orders)
    for name, v, lo in (("folds", folds, 2), ("lags", lags, 1)):
        integer(name, v, IdentificationError, minimum=lo)
    if not (isinstance(confidence, float | int) and 0 < confidence < 1):
        raise IdentificationError(f"confidence must be a number in (0, 1), got {confidence!r}")
    K = len(data.records)
    need = 2 if handling in ("difference", "profile") else 1
    held = list(range(K - max(1, K // 5), K)) if val == "last" else []
    train = [k for k in range(K) if k not in held]
    if len(train) < need or (val == "k-fold" and K < need + 1) or (val == "last" and K < 2):
        raise IdentificationError(
            f"{K} batch(es) are too few: the {handling!r} disturbance handling needs "
            f"{need} training batch(es) and validate={val!r} holds "
            + ("one fold" if val == "k-fold" else "the last fifth")
            + " out"
        )
    # Many small QR and triangular solves: one BLAS thread is much faster than several.
    # Imported here (importing the package stays light), scipy before the limit:
    # threadpoolctl limits only the BLAS libraries already loaded.
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        stages = tuple(
            _identify_stage(_stage(data, i, given[i], mo), train, held, handling, crit, val,
                            int(folds), int(lags), float(confidence))
            for i in range(data.stages)
        )  # fmt: skip
    return Identification(
        stages=stages,
        disturbance=handling,
        criterion=crit if any(g is None for g in given) else "given",
        validate=val,
        batches=K,
        held_out=tuple(held),
        source=data.source,
    )


def _identify_stage(
    st: _Stage,
    train: list[int],
    held: list[int],
    handling: str,
    crit: str,
    val: str,
    folds: int,
    lags: int,
    confidence: float,
) -> StageFit:
    table: list[dict] = []
    if len(st.candidates) > 1:
        table = _criteria(st, train, handling, crit)
        o = _select(table, crit, st)
    else:
        o = st.candidates[0]
    m = _fit(st, train, o, handling)
    # training figures, residuals
    pred, sim, eps = _outputs(m, st, train)
    ys = [st.y(k) for k in train]
    # held-out figures: the last batches, or each fold with the model of the others
    hp, hs, hy = [], [], []
    if val == "last":
        hp, hs, _ = _outputs(m, st, held)
        hy = [st.y(k) for k in held]
    else:
        for part in _folds(train, folds):
            rest = [k for k in train if k not in part]
            mk = _fit(st, rest, o, handling)
            a, b, _ = _outputs(mk, st, part)
            hp += a
            hs += b
            hy += [st.y(k) for k in part]
    fit = {
        "simulation": {"training": _nrmse_fit(ys, sim), "held-out": _nrmse_fit(hy, hs)},
        "prediction": {"training": _nrmse_fit(ys, pred), "held-out": _nrmse_fit(hy, hp)},
    }
    h = max(1, min(lags, max(e.size for e in eps) - 1))
    auto, cross = _correlations(list(eps), [st.x(k) for k in train], h)
    n = sum(e.size for e in eps)
    # a noise-free stage (as the paper's outer one) fits to rounding: no whiteness to test
    exact = sum(float(e @ e) for e in eps) <= 1e-20 * sum(float(y @ y) for y in ys)
    return StageFit(
        name=st.name,
        input=st.input,
        orders=o,
        A=frozen(m.A),
        B=frozen(m.B),
        theta=frozen(m.theta),
        stderr=frozen(np.sqrt(np.maximum(np.diag(m.covariance), 0.0))),
        covariance=frozen(m.covariance),
        noise_variance=m.noise_variance,
        profile=frozen(m.profile),
        fit=fit,
        ljung_box=_ljung_box(auto, list(eps))
        if not exact
        else {"statistic": float("nan"), "dof": h, "p_value": float("nan"), "exact_fit": True},
        autocorrelation=frozen(auto),
        cross_correlation=frozen(cross),
        band=float(_ndtri(0.5 + confidence / 2) / math.sqrt(n)),
        criterion=tuple(table),
    )
