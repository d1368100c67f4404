"""Order selection: the candidate orders, the criterion table (BIC, AIC, LOBO), the choice."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..exceptions import IdentificationError
from ._data import BatchData
from ._fit import _Layout, _padded, _solve, _ssr, _Stage, _Units

__all__ = ["CRITERIA"]

#: Order-selection criteria.
CRITERIA = ("bic", "aic", "lobo")


def _criteria(st: _Stage, train: Sequence[int], handling: str, criterion: str) -> list[dict]:
    """The criterion table over the candidate orders (BIC, AIC; LOBO when chosen)."""
    u = st.units(train, handling)
    # An exact fit (a noise-free stage, as the paper's outer one) leaves only rounding in
    # the residual: below this floor every order that fits counts the same, so the
    # criterion's penalty picks the smallest.
    floor = 1e-20 * sum(float(r[:, -1] @ r[:, -1]) for r in u.R)
    # One triangular factor of all rows serves every candidate: |Z c| = |R c| for any c.
    whole = (np.linalg.qr(np.vstack(u.R), mode="r"),)
    table = []
    for o in st.candidates:
        cols = st.layout.columns(*o)
        p = cols.size - 1
        n = u.rows - u.lost
        f = _solve(whole, cols) if n > p else None
        row: dict[str, Any] = {"na": o[0], "nb": o[1], "delay": o[2], "parameters": p}
        if f is None:
            row.update(bic=None, aic=None, lobo=None)
            table.append(row)
            continue
        ll = n * math.log(max(f.ssr, floor, 1e-300) / n)
        row["bic"] = ll + p * math.log(n)  # Schwarz
        row["aic"] = ll + 2 * p  # Akaike
        lobo = _lobo(u, cols, train) if criterion == "lobo" else None
        row["lobo"] = None if lobo is None else max(lobo, floor / u.rows)
        table.append(row)
    return table


def _lobo(u: _Units, cols: np.ndarray, train: Sequence[int]) -> float | None:
    """Leave-one-batch-out: mean squared error of each batch's units, fitted without them."""
    total, rows = 0.0, 0
    for k in train:
        out = [j for j, b in enumerate(u.batches) if k in b]
        keep = [u.R[j] for j in range(len(u.R)) if j not in out]
        if not keep:
            return None
        f = _solve(keep, cols)
        if f is None:
            return None
        total += sum(_ssr(u.R[j], cols, f.theta) for j in out)
        rows += len(out)
    return total / max(rows, 1)


def _select(table: list[dict], criterion: str, st: _Stage) -> tuple[int, int, int]:
    ok = [r for r in table if r[criterion] is not None]
    if not ok:
        raise IdentificationError(
            f"stage {st.name}: no candidate order could be fitted ({criterion}): too few "
            "batches or an input that does not excite the stage"
        )
    best = min(ok, key=lambda r: (r[criterion], r["parameters"]))
    return best["na"], best["nb"], best["delay"]


def _orders_of(orders: Any, S: int) -> list[tuple[int, int, int] | None]:
    if isinstance(orders, str) and orders == "auto":
        return [None] * S
    seq = list(orders) if isinstance(orders, Sequence) and not isinstance(orders, str) else None
    if seq is None or len(seq) != S:
        raise IdentificationError(
            f"orders must be 'auto' or one (na, nb, delay) per stage ({S}), got {orders!r}"
        )
    out: list[tuple[int, int, int] | None] = []
    for i, o in enumerate(seq):
        if isinstance(o, str) and o == "auto":
            out.append(None)
            continue
        ok = (
            isinstance(o, Sequence)
            and len(o) == 3
            and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in o)
        )
        if not ok or o[0] < 0 or o[1] < 1 or o[2] < (1 if i < S - 1 else 0):
            need = ">= 1 (the stage is strictly proper, (4))" if i < S - 1 else ">= 0"
            raise IdentificationError(
                f"orders[{i}] (stage y{i}) must be (na >= 0, nb >= 1, delay {need}) "
                f"integers, got {o!r}"
            )
        out.append((int(o[0]), int(o[1]), int(o[2])))
    return out


def _max_orders(value: Any) -> tuple[int, int, int]:
    ok = (
        isinstance(value, Sequence)
        and len(value) == 3
        and all(
            isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= 0 for v in value
        )
    )
    if not ok or value[0] < 1 or value[1] < 1:
        raise IdentificationError(
            f"max_orders must be (na >= 1, nb >= 1, delay >= 0) integers, got {value!r}"
        )
    return int(value[0]), int(value[1]), int(value[2])


def _stage(data: BatchData, i: int, given: tuple | None, max_orders: tuple) -> _Stage:
    S = data.stages
    dmin = 1 if i < S - 1 else 0
    if given is None:
        na_m, nb_m, d_m = max_orders
        cands = tuple(
            (na, nb, d)
            for na in range(1, na_m + 1)
            for nb in range(1, nb_m + 1)
            for d in range(dmin, max(d_m, dmin) + 1)
        )
    else:
        cands = (given,)
    lay = _Layout(max(c[0] for c in cands), max(c[1] + c[2] for c in cands) - 1)
    return _Stage(data.signals[i], data.signals[i + 1], *_padded(data, i), lay, cands)
