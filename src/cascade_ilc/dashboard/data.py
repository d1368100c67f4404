"""Store rows into plot data: pure functions, no Panel, no Bokeh, no file.

Everything the dashboard draws is computed here from what a
:class:`~cascade_ilc.store.LearningStore` returns (history, events, design description,
the last batch), so that it can be tested without a browser. Every function bounds the
size of what it returns (``max_points``, ``max_rows``, ``max_cols``): a store of 10^5
batches gives plot data of a few thousand numbers.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import integer
from ..exceptions import PlottingError
from ..store import Event

__all__ = [
    "MARKS",
    "Heatmap",
    "LastBatch",
    "SAESeries",
    "Timing",
    "design_rows",
    "downsample",
    "error_heatmap",
    "event_rows",
    "last_batch",
    "sae_series",
    "timing_series",
]

#: How an event kind marks a batch on the SAE plot (kinds not listed mark nothing).
MARKS = {
    "aborted": "aborted",
    "faulted": "faulted",
    "warn": "supervisor",
    "freeze": "supervisor",
    "revert": "supervisor",
    "stop": "supervisor",
}


def _budget(name: str, value: Any, minimum: int) -> int:
    return integer(name, value, PlottingError, minimum=minimum)


def downsample(x: Any, y: Any, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` points of a series, keeping its extremes (min-max decimation).

    The series is cut into ``max_points // 2`` runs of consecutive points; each run
    gives its lowest and its highest point, in the order of ``x``. The global minimum
    and maximum, so the best batch and any spike, are always kept; a series of at most
    ``max_points`` points is returned whole. NaN values count as neither.

    Parameters
    ----------
    x, y : array_like
        The series, of equal length, ``x`` increasing.
    max_points : int
        Bound on the points returned, ``>= 2``.

    Returns
    -------
    tuple of numpy.ndarray
        ``(x, y)`` of the points kept (new arrays).
    """
    max_points = _budget("max_points", max_points, 2)
    x, y = np.asarray(x), np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape:
        raise PlottingError(
            f"x and y must be 1-D of equal length, got shapes {x.shape} and {y.shape}"
        )
    n = x.size
    if n <= max_points:
        return x.copy(), y.copy()
    runs = max_points // 2
    edges = np.linspace(0, n, runs + 1).astype(np.int64)
    safe_lo = np.where(np.isnan(y), np.inf, y)
    safe_hi = np.where(np.isnan(y), -np.inf, y)
    lo = np.array([a + np.argmin(safe_lo[a:b]) for a, b in itertools.pairwise(edges)])
    hi = np.array([a + np.argmax(safe_hi[a:b]) for a, b in itertools.pairwise(edges)])
    keep = np.unique(np.concatenate([lo, hi]))
    return x[keep], y[keep]


@dataclass(frozen=True, eq=False)
class SAESeries:
    """The SAE (50) plot of one entry: the (downsampled) series, its best batch, its marks.

    Attributes
    ----------
    name : str
        The entry.
    k, sae : numpy.ndarray
        Batches and their SAE, at most ``max_points`` of them; SAE values that a log
        axis cannot show (``<= 0``) are NaN.
    best_k : int or None
        Batch of the lowest SAE (``None`` before the first batch).
    best_sae : float
        Its SAE (NaN before the first batch).
    marks : dict of str to tuple of numpy.ndarray
        For each of ``"aborted"``, ``"faulted"``, ``"supervisor"`` (:data:`MARKS`):
        ``(k, sae, reason)`` of the batches marked, the SAE being the batch's own, or
        the last one recorded before it (an aborted batch that was not learned from
        has no SAE).
    batches : int
        Number of batches the history holds (before downsampling).
    """

    name: str
    k: np.ndarray
    sae: np.ndarray
    best_k: int | None
    best_sae: float
    marks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    batches: int


def sae_series(
    name: str, k: Any, sae: Any, events: Iterable[Event] = (), *, max_points: int = 2000
) -> SAESeries:
    """The SAE plot data of one entry from its history and events.

    Parameters
    ----------
    name : str
        The entry; events of other entries are ignored.
    k, sae : array_like
        The history (:meth:`~cascade_ilc.store.LearningStore.history`), ``k`` increasing.
    events : iterable of Event, optional
        The store's events; those of a kind in :data:`MARKS` mark their batch.
    max_points : int, optional
        Bound on the points of the series (:func:`downsample`), and on the marks of
        each category (the latest are kept).

    Returns
    -------
    SAESeries
        The plot data.
    """
    k = np.asarray(k, dtype=np.int64)
    sae = np.asarray(sae, dtype=float)
    if k.ndim != 1 or k.shape != sae.shape:
        raise PlottingError(
            f"k and sae must be 1-D of equal length, got shapes {k.shape} and {sae.shape}"
        )
    shown = np.where(sae > 0, sae, np.nan)
    if np.all(np.isnan(shown)):
        best_k, best_sae = None, float("nan")
    else:
        i = int(np.nanargmin(shown))
        best_k, best_sae = int(k[i]), float(shown[i])
    xs, ys = downsample(k, shown, max_points)
    found: dict[str, list[tuple[int, str]]] = {m: [] for m in dict.fromkeys(MARKS.values())}
    for ev in events:
        if ev.name == name and ev.kind in MARKS:
            found[MARKS[ev.kind]].append((ev.k, f"{ev.kind}: {ev.detail.get('reason', '')}"))
    marks = {}
    for cat, rows in found.items():
        rows = rows[-max_points:]
        mk = np.array([r[0] for r in rows], dtype=np.int64)
        at = np.searchsorted(k, mk, side="right") - 1  # the batch, or the last before it
        value = np.where(at >= 0, shown[np.clip(at, 0, None)] if k.size else np.nan, np.nan)
        marks[cat] = (mk, value.astype(float), np.array([r[1] for r in rows], dtype=object))
    return SAESeries(name, xs, ys, best_k, best_sae, marks, int(k.size))


def _side(value: Any, T: int, default: float) -> np.ndarray:
    """One side of stored bounds (number, ``"-inf"``/``"inf"`` or T + 1 numbers) over 0..T."""
    if value is None:
        value = default
    arr = np.asarray(value if isinstance(value, list) else [value], dtype=float)
    return np.broadcast_to(arr, (T + 1,)).copy()


@dataclass(frozen=True, eq=False)
class LastBatch:
    """The last complete batch of one entry, ready to draw.

    Attributes
    ----------
    t : numpy.ndarray
        Sample times kept (all of ``0..T``, or a downsampled subset).
    outputs : numpy.ndarray
        ``(S, len(t))``: ``y_0`` (outermost) to ``y_{S-1}``.
    reference : numpy.ndarray
        ``y_r`` at ``t`` (the reference of ``y_0``).
    u : numpy.ndarray
        The input at ``t``.
    bounds : dict of str to tuple of numpy.ndarray
        ``{"u": (lower, upper), "y1": ...}`` at ``t`` for every signal the design
        constrains (``-inf``/``inf`` where a side is free).
    """

    t: np.ndarray
    outputs: np.ndarray
    reference: np.ndarray
    u: np.ndarray
    bounds: dict[str, tuple[np.ndarray, np.ndarray]]


def last_batch(design: Mapping[str, Any], y: Any, u: Any, *, max_points: int = 2000) -> LastBatch:
    """The last batch's signals with the reference and bounds of the design in force.

    Parameters
    ----------
    design : mapping
        The entry's design description (:func:`~cascade_ilc.store.describe_design`).
    y : array_like
        ``(S, T + 1)`` outputs of the batch.
    u : array_like
        ``(T + 1,)`` input of the batch.
    max_points : int, optional
        Bound on the samples kept (every ``ceil((T + 1) / max_points)``-th, and ``T``).

    Returns
    -------
    LastBatch
        The plot data.
    """
    max_points = _budget("max_points", max_points, 2)
    y, u = np.atleast_2d(np.asarray(y, dtype=float)), np.asarray(u, dtype=float)
    ref = np.asarray(design.get("reference", []), dtype=float)
    if ref.ndim != 1 or y.shape[1:] != ref.shape or u.shape != ref.shape:
        raise PlottingError(
            f"y must be (S, T + 1) and u (T + 1,) with T + 1 = {ref.size} (the reference), "
            f"got {y.shape} and {u.shape}"
        )
    T = ref.size - 1
    step = -(-(T + 1) // max_points)
    t = np.unique(np.append(np.arange(0, T + 1, step), T))
    bounds = {}
    c = design.get("constraints") or {}
    named = [("u", c.get("u"))] + [(f"y{i}", b) for i, b in c.get("outputs") or []]
    for key, b in named:
        if b:
            lo = _side(b.get("lower"), T, -np.inf)
            hi = _side(b.get("upper"), T, np.inf)
            bounds[key] = (lo[t], hi[t])
    return LastBatch(t, y[:, t], ref[t], u[t], bounds)


@dataclass(frozen=True, eq=False)
class Heatmap:
    """The error ``y_r(t) - y_0(t, k)`` over time (across) and batch (down), binned.

    Attributes
    ----------
    image : numpy.ndarray
        ``(rows, cols)``; row ``i`` covers batches ``k0 + i * dk`` to
        ``k0 + (i + 1) * dk - 1`` (the latest batch seen among them), column ``j``
        the mean error over samples ``j * dt`` to ``(j + 1) * dt - 1``. NaN where no
        batch of the row was seen.
    k0, dk : int
        First batch and batches per row.
    dt : int
        Samples per column.
    """

    image: np.ndarray
    k0: int
    dk: int
    dt: int


def error_heatmap(
    k: Sequence[int], errors: Sequence[Any], *, max_rows: int = 200, max_cols: int = 400
) -> Heatmap:
    """The heat map of the batches seen: their error signals on a bounded grid.

    Parameters
    ----------
    k : sequence of int
        Batch numbers seen, increasing (not necessarily consecutive).
    errors : sequence of array_like
        The error ``y_r - y_0`` of each of those batches, all of length ``T + 1``.
    max_rows, max_cols : int, optional
        Bounds on the grid (batches down, time across).

    Returns
    -------
    Heatmap
        ``image`` is ``(0, 0)`` when no batch was seen.
    """
    max_rows, max_cols = _budget("max_rows", max_rows, 1), _budget("max_cols", max_cols, 1)
    ks = np.asarray(k, dtype=np.int64)
    if ks.size == 0:
        return Heatmap(np.zeros((0, 0)), 0, 1, 1)
    e = np.asarray(errors, dtype=float)
    if e.ndim != 2 or e.shape[0] != ks.size or np.any(np.diff(ks) <= 0):
        raise PlottingError(
            f"errors must be one signal per batch in k (k increasing), got {e.shape} for "
            f"{ks.size} batches"
        )
    n = e.shape[1]
    dt = -(-n // max_cols)
    cols = -(-n // dt)
    pad = np.full((e.shape[0], cols * dt), np.nan)
    pad[:, :n] = e
    with np.errstate(invalid="ignore"):
        binned = np.nanmean(pad.reshape(e.shape[0], cols, dt), axis=2)
    k0 = int(ks[0])
    span = int(ks[-1]) - k0 + 1
    dk = -(-span // max_rows)
    rows = -(-span // dk)
    image = np.full((rows, cols), np.nan)
    image[(ks - k0) // dk] = binned  # later batches of a row overwrite earlier ones
    return Heatmap(image, k0, dk, dt)


@dataclass(frozen=True, eq=False)
class Timing:
    """Per-cycle latency of live control, one row per ``timing`` event.

    Attributes
    ----------
    k : numpy.ndarray
        Batches.
    p50, p99, max : numpy.ndarray
        Latency statistics of the batch's cycles (NaN where the event lacks one), in
        the unit the recorder gave (``detail["unit"]``, seconds by default).
    misses : numpy.ndarray
        Deadline misses of the batch (0 where the event lacks the count).
    unit : str
        The unit of the latencies.
    """

    k: np.ndarray
    p50: np.ndarray
    p99: np.ndarray
    max: np.ndarray
    misses: np.ndarray
    unit: str


def _number(detail: Mapping[str, Any], *keys: str, default: float = float("nan")) -> float:
    for key in keys:
        value = detail.get(key)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    return default


def timing_series(name: str, events: Iterable[Event], *, max_points: int = 2000) -> Timing:
    """The ``timing`` events of one entry as series (the latest ``max_points``).

    Parameters
    ----------
    name : str
        The entry.
    events : iterable of Event
        The store's events; ``timing`` ones carry ``p50``, ``p99``, ``max`` and
        ``misses`` (or ``deadline_misses``) in their detail.
    max_points : int, optional
        Bound on the rows returned.

    Returns
    -------
    Timing
        The series, oldest first.
    """
    max_points = _budget("max_points", max_points, 1)
    rows = [ev for ev in events if ev.name == name and ev.kind == "timing"][-max_points:]
    unit = str(rows[-1].detail.get("unit", "s")) if rows else "s"
    cols = {
        key: np.array([_number(ev.detail, key) for ev in rows]) for key in ("p50", "p99", "max")
    }
    misses = np.array([_number(ev.detail, "misses", "deadline_misses", default=0) for ev in rows])
    k = np.array([ev.k for ev in rows], dtype=np.int64)
    return Timing(k, cols["p50"], cols["p99"], cols["max"], misses, unit)


def _text(value: Any) -> str:
    if isinstance(value, list) and value and all(isinstance(v, int | float) for v in value):
        if len(set(value)) == 1:
            return f"{value[0]:g} (x{len(value)})"
        return ", ".join(f"{v:g}" for v in value[:8]) + (" ..." if len(value) > 8 else "")
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, Mapping):
        return "; ".join(f"{k} = {_text(v)}" for k, v in value.items() if v not in (None, []))
    return "none" if value is None else str(value)


def design_rows(design: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The design in force as ``(label, text)`` rows: form, horizons, weights, filter.

    Parameters
    ----------
    design : mapping
        A design description (:func:`~cascade_ilc.store.describe_design`).

    Returns
    -------
    list of tuple of str
        In a fixed order; the reference and the model's coefficients are summarised.
    """
    ref = design.get("reference") or []
    rows = [
        ("form", f"{design.get('form')}, {design.get('stages')} stages"),
        ("horizons", f"N = {design.get('N')}, M = {design.get('M')}"),
    ]
    for key in ("alpha", "beta", "gamma"):
        if key in design:
            rows.append((key, _text(design[key])))
    if "learning_filter" in design:
        rows.append(("learning filter", _text(design["learning_filter"])))
    rows.append(("constraints", _text(design.get("constraints"))))
    rows.append(("faults", _text(design.get("faults"))))
    if ref:
        rows.append(("reference", f"T = {len(ref) - 1}, from {min(ref):g} to {max(ref):g}"))
    return rows


def event_rows(events: Sequence[Event], *, limit: int = 50) -> list[tuple[int, str, int, str, str]]:
    """The latest events, newest first, as ``(id, entry, batch, kind, text)`` rows.

    ``timing`` events are left out (they are plotted, one per batch).

    Parameters
    ----------
    events : sequence of Event
        The store's events, oldest first.
    limit : int, optional
        Bound on the rows.

    Returns
    -------
    list of tuple
        At most ``limit`` rows; ``text`` is the reason, or the detail as ``key = value``.
    """
    limit = _budget("limit", limit, 1)
    out = []
    for ev in reversed(events):
        if ev.kind == "timing":
            continue
        detail = dict(ev.detail)
        reason = detail.pop("reason", None)
        text = "; ".join(filter(None, [reason, _text(detail) if detail else ""]))
        out.append((ev.id, ev.name, ev.k, ev.kind, text))
        if len(out) == limit:
            break
    return out
