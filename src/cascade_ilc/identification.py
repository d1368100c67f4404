"""From recorded batches to a model: least-squares identification of each sub-process.

Each stage ``i`` of the cascade is the CARMA model ``A_i(q^-1) y_i = B_i(q^-1) x_i + d_i``
of (1)-(6), with ``x_i = y_{i+1}`` for the outer stages and ``x = u`` for the innermost.
It is fitted on its own, from many batches of its measured input and output, by least
squares on the equation error (QR and ``lstsq``, never the normal equations). Every batch
starts from rest (zeros before ``t = 0``, as in the simulation), so every sample of a
batch is a valid row of the regression with zero past; no regressor reaches across the
gap between two batches, and batches may have different lengths.

``B_i`` is written ``[0, ..., 0, b_d, ..., b_{d+nb-1}]``: ``d`` leading zeros (the input
delay; ``d >= 1`` for the outer stages, which are strictly proper, (4)) then ``nb``
coefficients. The orders ``(na, nb, d)`` are given, or chosen over a grid by BIC, AIC or
the leave-one-batch-out prediction error.

The repeatable disturbance (``d0`` of the paper, (44)) is not white: it biases a plain
fit. The handlings (``disturbance=``):

``"profile"`` (default)
    Estimate a free profile ``d(t)`` jointly (one parameter per sample time): the same as
    fitting on deviations from the mean batch at each ``t``. Anything repeatable is
    absorbed exactly.
``"difference"``
    Fit on batch-to-batch differences ``Δk`` (``y(t, k) - y(t, k-1)`` of consecutive
    batches, over their common length): anything repeatable cancels exactly, the ILC
    setting. The noise becomes MA(1) across batches; the covariance accounts for it.
    On closed-loop ILC data it is biased: the input of batch ``k`` depends, through the
    learning, on the noise of batch ``k - 1``, which is in the differenced residual.
``"offset"``, ``"batch-offset"``
    A constant, or a constant per batch.
``"none"``
    The plain fit.

After the fit, the repeatable profile ``d(t)`` (or offset) is estimated as the mean
equation residual of the training batches; it enters the one-step predictions and the
simulations of the fit figures. docs/identification.md compares the handlings.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.special
from threadpoolctl import threadpool_limits

from ._arrays import frozen
from .exceptions import CascadeILCError
from .models import Cascade, SubProcess

__all__ = [
    "CRITERIA",
    "HANDLINGS",
    "BatchData",
    "Identification",
    "IdentificationError",
    "PlantSet",
    "StageFit",
    "UncertaintyReport",
    "assess_uncertainty",
    "fit_table",
    "identify",
    "plausible_plants",
    "plot_identification",
    "read_batches",
    "scenario_toml",
    "write_identification",
]

#: Ways of handling the repeatable disturbance (see the module docstring).
HANDLINGS = ("difference", "profile", "offset", "batch-offset", "none")
#: Order-selection criteria.
CRITERIA = ("bic", "aic", "lobo")
#: Validation schemes of the held-out figures.
VALIDATIONS = ("k-fold", "last")


class IdentificationError(CascadeILCError, ValueError):
    """Recorded batches or identification settings are unusable; the message names them."""


# --- data -----------------------------------------------------------------------------


def _signal_names(signals: Any) -> tuple[str, ...]:
    names = tuple(signals) if isinstance(signals, Sequence) else ()
    S = len(names) - 1
    expected = (*(f"y{i}" for i in range(S)), "u")
    if S < 1 or names != expected:
        raise IdentificationError(
            f"signals must be y0, ..., y(S-1), u (outermost output first, the manipulated "
            f"input last), got {signals!r}"
        )
    return names


@dataclass(frozen=True, eq=False)
class BatchData:
    """Recorded batches of every stage's output and of ``u``.

    Parameters
    ----------
    signals : tuple of str
        ``("y0", ..., "y{S-1}", "u")``: the stage outputs, outermost first, then ``u``.
    batches : tuple of numpy.ndarray
        One ``(S + 1, L_k)`` array per batch (rows as ``signals``, ``L_k >= 1``
        samples from ``t = 0``); lengths may differ.
    labels : tuple of str, optional
        A label per batch for messages (default ``"1"``, ``"2"``, ...).
    source : str, optional
        Where the data came from.

    Raises
    ------
    IdentificationError
        On a non-finite sample (naming the batch, the signal and the sample) or a
        batch of the wrong shape.
    """

    signals: tuple[str, ...]
    batches: tuple[np.ndarray, ...]
    labels: tuple[str, ...] = ()
    source: str = ""

    def __post_init__(self) -> None:
        names = _signal_names(self.signals)
        raw = self.batches if isinstance(self.batches, Sequence) else None
        if not raw:
            raise IdentificationError("batches must be a non-empty sequence of arrays")
        labels = tuple(str(x) for x in self.labels) or tuple(str(k + 1) for k in range(len(raw)))
        if len(labels) != len(raw):
            raise IdentificationError(
                f"labels must give one label per batch: {len(raw)} batches, {len(labels)} labels"
            )
        out = []
        for label, b in zip(labels, raw, strict=True):
            try:
                arr = np.array(b, dtype=float)
            except (TypeError, ValueError) as exc:
                raise IdentificationError(
                    f"batch {label}: not an array of numbers ({exc})"
                ) from None
            if arr.ndim != 2 or arr.shape[0] != len(names) or arr.shape[1] < 1:
                raise IdentificationError(
                    f"batch {label}: expected an array of shape ({len(names)}, samples), "
                    f"got {arr.shape}"
                )
            bad = np.argwhere(~np.isfinite(arr))
            if bad.size:
                r, t = bad[0]
                raise IdentificationError(
                    f"batch {label}, sample t = {t}: {names[r]} is {float(arr[r, t])!r}, expected "
                    "a finite number (a missing or failed measurement)"
                )
            out.append(frozen(arr))
        object.__setattr__(self, "signals", names)
        object.__setattr__(self, "batches", tuple(out))
        object.__setattr__(self, "labels", labels)

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.signals) - 1

    @property
    def lengths(self) -> tuple[int, ...]:
        """Samples of each batch."""
        return tuple(b.shape[1] for b in self.batches)

    @classmethod
    def from_arrays(cls, y: Sequence[Any], u: Any, *, source: str = "") -> BatchData:
        """Batches from batch x time arrays of every output and of ``u``.

        Parameters
        ----------
        y : sequence of array_like
            ``y0, ..., y{S-1}``, each ``(K, T + 1)`` (or a list of ``K`` 1-D batches).
        u : array_like
            ``(K, T + 1)`` (or a list of ``K`` 1-D batches).
        source : str, optional
            Where the data came from.

        Returns
        -------
        BatchData
            One batch per row.
        """
        rows = [list(s) for s in (*y, u)]
        K = len(rows[0])
        if any(len(r) != K for r in rows):
            raise IdentificationError(
                f"every signal needs the same number of batches, got {[len(r) for r in rows]}"
            )
        names = (*(f"y{i}" for i in range(len(y))), "u")
        batches = []
        for k in range(K):
            lens = [np.size(r[k]) for r in rows]
            if len(set(lens)) != 1:
                got = ", ".join(f"{n} {n_}" for n, n_ in zip(names, lens, strict=True))
                raise IdentificationError(
                    f"batch {k + 1}: the signals have unequal lengths ({got} samples)"
                )
            batches.append(np.array([np.ravel(r[k]) for r in rows], dtype=float))
        return cls(names, tuple(batches), source=source)


def _csv_float(text: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise IdentificationError(
            f"{where}: {text.strip()!r} is not a number"
            + (" (an empty cell: a missing sample)" if not text.strip() else "")
        ) from None


def _columns(columns: Mapping[str, str] | None, header: list[str], path: Path) -> dict[str, str]:
    mapping = dict(columns or {})
    bad = [k for k in mapping if k not in ("batch", "t", "u") and not re.fullmatch(r"y\d+", k)]
    if bad:
        raise IdentificationError(
            f"columns maps unknown roles {bad}: expected batch, t, y0, y1, ..., u"
        )
    for role in ("batch", "t", "u"):
        mapping.setdefault(role, role)
    ys = sorted(
        {k for k in mapping if k.startswith("y")} | {h for h in header if re.fullmatch(r"y\d+", h)}
    )
    for y in ys:
        mapping.setdefault(y, y)
    missing = [f"{role} (column {col!r})" for role, col in mapping.items() if col not in header]
    if missing:
        raise IdentificationError(
            f"{path.name}: no column for {', '.join(missing)}; the header has {header}"
        )
    S = len(ys)
    if S < 1 or ys != [f"y{i}" for i in range(S)]:
        raise IdentificationError(
            f"{path.name}: the outputs must be y0, ..., y(S-1) with none missing, got {ys}"
        )
    return mapping


def _long_batches(
    batch: np.ndarray, t: np.ndarray, values: np.ndarray, names: tuple[str, ...], rows: np.ndarray
) -> tuple[list[np.ndarray], list[str]]:
    """Split long-format samples into batches, checking t = 0, 1, 2, ... in each."""
    out, labels, seen = [], [], set()
    starts = np.flatnonzero(np.r_[True, batch[1:] != batch[:-1]])
    ends = np.r_[starts[1:], batch.size]
    for s, e in zip(starts, ends, strict=True):
        label = _label(batch[s])
        if label in seen:
            raise IdentificationError(
                f"batch {label}, row {rows[s]}: the batch appears again after other batches; "
                "the rows of a batch must be contiguous"
            )
        seen.add(label)
        tt = t[s:e]
        if tt[0] != 0:
            raise IdentificationError(
                f"batch {label}, row {rows[s]}: the batch starts at t = {_label(tt[0])}, "
                "expected 0 (every batch starts from rest at t = 0)"
            )
        step = np.diff(tt)
        bad = np.flatnonzero(step != 1)
        if bad.size:
            j = bad[0]
            what = (
                "t is not increasing"
                if step[j] <= 0
                else f"samples {_label(tt[j] + 1)}..{_label(tt[j + 1] - 1)} are missing"
            )
            raise IdentificationError(
                f"batch {label}, row {rows[s + j + 1]}: t goes from {_label(tt[j])} to "
                f"{_label(tt[j + 1])}: {what}"
            )
        nan = np.argwhere(~np.isfinite(values[:, s:e]))
        if nan.size:
            r, j = nan[0]
            raise IdentificationError(
                f"batch {label}, row {rows[s + j]}: {names[r]} is {float(values[r, s + j])!r}, "
                "expected a finite number"
            )
        out.append(values[:, s:e])
        labels.append(label)
    return out, labels


def _label(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _read_csv(path: Path, columns: Mapping[str, str] | None) -> BatchData:
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        mapping = _columns(columns, header, path)
        names = _signal_names([k for k in sorted(mapping) if k.startswith("y")] + ["u"])
        idx = {role: header.index(col) for role, col in mapping.items()}
        data = []
        for r, line in enumerate(reader, start=2):
            if not line or not any(c.strip() for c in line):
                continue
            if len(line) < len(header):
                raise IdentificationError(
                    f"{path.name}, row {r}: {len(line)} cells, the header has {len(header)} "
                    "(a missing sample)"
                )
            data.append(
                [r]
                + [
                    _csv_float(line[idx[role]], f"{path.name}, row {r}, column {mapping[role]!r}")
                    for role in ("batch", "t", *names)
                ]
            )
    if not data:
        raise IdentificationError(f"{path.name}: no samples after the header")
    a = np.array(data)
    batches, labels = _long_batches(a[:, 1], a[:, 2], a[:, 3:].T, names, a[:, 0].astype(int))
    return BatchData(names, tuple(batches), tuple(labels), source=str(path))


def _read_npz(path: Path, solution: str | None) -> BatchData:
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.keys())
        arrays = {k: np.asarray(z[k]) for k in keys}
    if "batch" in arrays and "t" in arrays:  # long layout, as the CSV
        ys = sorted(k for k in arrays if re.fullmatch(r"y\d+", k))
        names = _signal_names([*ys, "u"] if "u" in arrays else ys)
        values = np.array([np.ravel(arrays[n]) for n in names], dtype=float)
        batch, t = np.ravel(arrays["batch"]).astype(float), np.ravel(arrays["t"]).astype(float)
        batches, labels = _long_batches(batch, t, values, names, np.arange(batch.size))
        return BatchData(names, tuple(batches), tuple(labels), source=str(path))
    prefixes = sorted({k.rsplit("_", 1)[0] for k in keys if re.fullmatch(r".+_(y\d+|u)", k)})
    if "u" not in arrays and prefixes:  # signals.npz of `cascade-ilc run`
        if solution is None and len(prefixes) > 1:
            raise IdentificationError(
                f"{path.name} holds the signals of several solutions ({', '.join(prefixes)}): "
                "choose one (solution=)"
            )
        sol = solution or prefixes[0]
        if sol not in prefixes:
            raise IdentificationError(
                f"{path.name} has no solution {sol!r}; it has {', '.join(prefixes)}"
            )
        arrays = {k[len(sol) + 1 :]: v for k, v in arrays.items() if k.startswith(sol + "_")}
    ys = sorted((k for k in arrays if re.fullmatch(r"y\d+", k)), key=lambda k: int(k[1:]))
    if "u" not in arrays or not ys:
        raise IdentificationError(
            f"{path.name}: expected arrays y0, ..., u (batch x time), a long layout with "
            f"batch and t, or a cascade-ilc signals.npz; it holds {keys}"
        )
    sigs = [np.atleast_2d(arrays[n]) for n in (*ys, "u")]
    shapes = {s.shape for s in sigs}
    if len(shapes) != 1:
        got = ", ".join(f"{n} {s.shape}" for n, s in zip((*ys, "u"), sigs, strict=True))
        raise IdentificationError(f"{path.name}: the signals have unequal shapes ({got})")
    data = BatchData.from_arrays(sigs[:-1], sigs[-1], source=str(path))
    return data


def read_batches(
    path: str | Path, *, columns: Mapping[str, str] | None = None, solution: str | None = None
) -> BatchData:
    """Read recorded batches from a CSV or ``.npz`` file.

    Formats:

    * CSV, one row per sample, with a header; columns for the batch, ``t`` and each
      signal (``y0, ..., y{S-1}, u``), names mapped by ``columns``. The rows of a batch
      are contiguous with ``t = 0, 1, 2, ...``.
    * ``.npz`` with arrays ``y0, ..., u`` (batch x time, equal lengths), or 1-D arrays
      ``batch, t, y0, ..., u`` in the CSV's long layout (unequal lengths).
    * ``signals.npz`` written by ``cascade-ilc run`` (arrays ``<solution>_y0``, ...).

    Parameters
    ----------
    path : str or pathlib.Path
        The file (``.csv`` or ``.npz``).
    columns : mapping of str to str, optional
        Role (``batch``, ``t``, ``y0``, ..., ``u``) to CSV column name; roles not given
        use their own name.
    solution : str, optional
        In a ``signals.npz`` of several solutions, the one to read.

    Returns
    -------
    BatchData
        The batches.

    Raises
    ------
    IdentificationError
        On a missing sample or column, a non-number, NaN, non-monotone ``t``, or
        signals of unequal lengths, naming the batch and the row.
    """
    p = Path(path)
    if not p.is_file():
        raise IdentificationError(f"no data file at {p}")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return _read_csv(p, columns)
    if suffix == ".npz":
        return _read_npz(p, solution)
    raise IdentificationError(
        f"{p.name}: expected a .csv or .npz file, got {suffix or 'no suffix'}"
    )


# --- regression -----------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Columns of the full regressor: ``-y(t-1..t-na_max)``, ``x(t-0..t-x_max)``, ``y(t)``."""

    na_max: int
    x_max: int

    @property
    def width(self) -> int:
        return self.na_max + self.x_max + 2

    def columns(self, na: int, nb: int, delay: int) -> np.ndarray:
        a = np.arange(na)
        b = self.na_max + delay + np.arange(nb)
        return np.concatenate([a, b, [self.width - 1]])


@dataclass(frozen=True)
class _Units:
    """The transformed regression of one stage: one block of rows per unit.

    A unit is a batch, or for ``"difference"`` a pair of consecutive batches. ``R`` are
    the triangular factors of the blocks (QR), ``batches`` the batches in each unit,
    ``lost`` the degrees of freedom taken by the handling, ``cross`` the cross products
    of adjacent pairs (the MA(1) correlation of differenced noise).
    """

    R: tuple[np.ndarray, ...]
    rows: int
    lost: int
    batches: tuple[tuple[int, ...], ...]
    cross: np.ndarray | None


def _transform(Z: list[np.ndarray], handling: str) -> tuple[list[np.ndarray], list, int, Any]:
    """Apply the disturbance handling to the per-batch regressors (Frisch-Waugh)."""
    K = len(Z)
    if handling == "none":
        return Z, [(k,) for k in range(K)], 0, None
    if handling == "offset":
        m = np.concatenate(Z).mean(axis=0)
        return [z - m for z in Z], [(k,) for k in range(K)], 1, None
    if handling == "batch-offset":
        return [z - z.mean(axis=0) for z in Z], [(k,) for k in range(K)], K, None
    if handling == "profile":
        Lmax = max(z.shape[0] for z in Z)
        total = np.zeros((Lmax, Z[0].shape[1]))
        count = np.zeros(Lmax)
        for z in Z:
            total[: z.shape[0]] += z
            count[: z.shape[0]] += 1
        mean = total / count[:, None]
        return [z - mean[: z.shape[0]] for z in Z], [(k,) for k in range(K)], Lmax, None
    # difference: consecutive pairs over their common length
    D, units = [], []
    for k in range(1, K):
        L = min(Z[k].shape[0], Z[k - 1].shape[0])
        D.append(Z[k][:L] - Z[k - 1][:L])
        units.append((k - 1, k))
    p = Z[0].shape[1]
    cross = np.zeros((p, p))
    for j in range(len(D) - 1):  # pairs (k-1, k) and (k, k+1) share batch k
        L = min(D[j].shape[0], D[j + 1].shape[0])
        cross += D[j][:L].T @ D[j + 1][:L]
    return D, units, 0, cross


def _units(Z: list[np.ndarray], handling: str, index: Sequence[int]) -> _Units:
    """The units of the batches ``index`` (their regressors ``Z``)."""
    blocks, units, lost, cross = _transform(Z, handling)
    R: list[Any] = [None] * len(blocks)
    for L in {b.shape[0] for b in blocks}:  # one stacked QR per block length
        idx = [j for j, b in enumerate(blocks) if b.shape[0] == L]
        for j, r in zip(
            idx, np.linalg.qr(np.stack([blocks[j] for j in idx]), mode="r"), strict=True
        ):
            R[j] = r
    rows = sum(b.shape[0] for b in blocks)
    return _Units(tuple(R), rows, lost, tuple(tuple(index[j] for j in u) for u in units), cross)


@dataclass(frozen=True)
class _Fit:
    theta: np.ndarray
    ssr: float
    rinv: np.ndarray  # inverse of the triangular factor of the selected regressors


def _solve(R: Sequence[np.ndarray], cols: np.ndarray) -> _Fit | None:
    """Least squares on the stacked triangular factors (the same solution as on the data)."""
    stacked = np.vstack([r[:, cols] for r in R])
    Rc = scipy.linalg.qr(stacked, mode="r", check_finite=False)[0]
    p = cols.size - 1
    if Rc.shape[0] < p + 1:
        Rc = np.vstack([Rc, np.zeros((p + 1 - Rc.shape[0], p + 1))])
    diag = np.abs(np.diag(Rc[:p, :p]))
    if p and (diag.min() <= 1e-10 * max(diag.max(), 1e-300)):
        return None  # rank deficient: the input does not excite these orders
    theta = scipy.linalg.solve_triangular(Rc[:p, :p], Rc[:p, p], check_finite=False)
    rinv = scipy.linalg.solve_triangular(Rc[:p, :p], np.eye(p), check_finite=False)
    return _Fit(theta, float(Rc[p, p] ** 2), rinv)


def _ssr(R: np.ndarray, cols: np.ndarray, theta: np.ndarray) -> float:
    r = R[:, cols[:-1]] @ theta - R[:, cols[-1]]
    return float(r @ r)


def _covariance(u: _Units, cols: np.ndarray, f: _Fit) -> tuple[np.ndarray, float, int]:
    """Parameter covariance and the variance of the (undifferenced) equation error."""
    p = cols.size - 1
    dof = u.rows - p - u.lost
    inv = f.rinv @ f.rinv.T  # (X'X)^-1
    if u.cross is None:
        s2 = f.ssr / dof
        return s2 * inv, s2, dof
    # Δk noise e(t,k) - e(t,k-1): variance 2σ², adjacent pairs correlated by -σ².
    s2 = f.ssr / (2 * dof)
    C = u.cross[np.ix_(cols[:-1], cols[:-1])]
    gram = np.linalg.inv(inv)
    meat = 2 * gram - (C + C.T)
    return s2 * inv @ meat @ inv, s2, dof


# --- the result -----------------------------------------------------------------------


def _ab(theta: np.ndarray, na: int, nb: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
    A = np.concatenate([[1.0], theta[:na]])
    B = np.concatenate([np.zeros(delay), theta[na:]])
    return A, B


@dataclass(frozen=True, eq=False)
class StageFit:
    """The identified model of one stage and its diagnostics.

    Attributes
    ----------
    name : str
        ``"y0"``, ...: the stage's output.
    input : str
        The stage's input signal.
    orders : tuple of int
        ``(na, nb, delay)``.
    A, B : numpy.ndarray
        The identified polynomials by lag, (3)-(6).
    theta : numpy.ndarray
        ``[a_1..a_na, b_delay..b_{delay+nb-1}]``.
    stderr : numpy.ndarray
        Standard errors of ``theta``.
    covariance : numpy.ndarray
        Covariance of ``theta``.
    noise_variance : float
        Variance of the non-repeatable equation error.
    profile : numpy.ndarray
        Estimated repeatable equation error ``d(t)`` (zeros for ``"none"``).
    fit : dict
        Fit % (NRMSE, ``100 (1 - ||y - ŷ|| / ||y - mean y||)``) keyed
        ``"simulation"``/``"prediction"`` then ``"training"``/``"held-out"``.
    ljung_box : dict
        ``statistic``, ``dof``, ``p_value`` of the residual whiteness test (NaN, with
        ``exact_fit: True``, when the fit is exact to rounding: nothing to test).
    autocorrelation : numpy.ndarray
        Residual autocorrelation at lags ``0..h``.
    cross_correlation : numpy.ndarray
        Residual/input cross-correlation at lags ``0..h`` (input leading).
    band : float
        Half-width of the confidence band of both correlations.
    criterion : tuple of dict
        The criterion table: ``na``, ``nb``, ``delay``, ``bic``, ``aic``, ``lobo``.
    """

    name: str
    input: str
    orders: tuple[int, int, int]
    A: np.ndarray
    B: np.ndarray
    theta: np.ndarray
    stderr: np.ndarray
    covariance: np.ndarray
    noise_variance: float
    profile: np.ndarray
    fit: dict[str, dict[str, float]]
    ljung_box: dict[str, float]
    autocorrelation: np.ndarray
    cross_correlation: np.ndarray
    band: float
    criterion: tuple[dict[str, float], ...] = ()

    @property
    def model(self) -> SubProcess:
        """The identified sub-process."""
        return SubProcess(self.A, self.B, f"{self.name} (identified)")

    @property
    def poles(self) -> np.ndarray:
        """Roots of ``A`` in ``z``."""
        return np.roots(self.A) if self.A.size > 1 else np.zeros(0)

    @property
    def zeros(self) -> np.ndarray:
        """Roots of ``B`` in ``z`` (the delay's zeros at the origin left out)."""
        b = np.trim_zeros(self.B)
        return np.roots(b) if b.size > 1 else np.zeros(0)

    @property
    def gain(self) -> float:
        """Steady-state gain ``B(1) / A(1)``."""
        return self.model.steady_state_gain()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report.

        Returns
        -------
        dict of str to Any
            Every attribute as plain lists, with the poles, zeros and gain.
        """
        na, nb, d = self.orders
        names = [f"a{j}" for j in range(1, na + 1)] + [f"b{j}" for j in range(d, d + nb)]
        cx = lambda z: [[float(v.real), float(v.imag)] for v in z]  # noqa: E731
        return {
            "output": self.name,
            "input": self.input,
            "orders": {"na": na, "nb": nb, "delay": d},
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "parameters": names,
            "theta": self.theta.tolist(),
            "stderr": self.stderr.tolist(),
            "covariance": self.covariance.tolist(),
            "noise_variance": self.noise_variance,
            "profile": self.profile.tolist(),
            "fit_percent": self.fit,
            "ljung_box": self.ljung_box,
            "autocorrelation": self.autocorrelation.tolist(),
            "cross_correlation": self.cross_correlation.tolist(),
            "band": self.band,
            "criterion": list(self.criterion),
            "poles": cx(self.poles),
            "zeros": cx(self.zeros),
            "gain": _finite(self.gain),
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class Identification:
    """Every stage identified from the same batches.

    Attributes
    ----------
    stages : tuple of StageFit
        Outermost first.
    disturbance : str
        The handling of repeatable disturbances (:data:`HANDLINGS`).
    criterion : str
        The order-selection criterion (:data:`CRITERIA`), or ``"given"``.
    validate : str
        ``"k-fold"`` or ``"last"``.
    batches : int
        Batches read.
    held_out : tuple of int
        Batches (0-based) held out from the final fit (``"last"``); empty for k-fold,
        where every batch is held out once.
    source : str
        Where the data came from.
    """

    stages: tuple[StageFit, ...]
    disturbance: str
    criterion: str
    validate: str
    batches: int
    held_out: tuple[int, ...] = ()
    source: str = ""

    @property
    def model(self) -> Cascade | SubProcess:
        """The identified cascade (a single :class:`SubProcess` for one stage)."""
        if len(self.stages) == 1:
            return self.stages[0].model
        return Cascade(tuple(s.model for s in self.stages))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report (``identification.json``).

        Returns
        -------
        dict of str to Any
            The settings and every stage's :meth:`StageFit.to_dict`.
        """
        return {
            "format": "cascade-ilc identification 1",
            "source": self.source,
            "disturbance": self.disturbance,
            "criterion": self.criterion,
            "validate": self.validate,
            "batches": self.batches,
            "held_out": list(self.held_out),
            "stages": [s.to_dict() for s in self.stages],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Identification:
        """Rebuild from :meth:`to_dict` (e.g. a read ``identification.json``).

        Parameters
        ----------
        data : mapping
            The report.

        Returns
        -------
        Identification
            The same identification.
        """
        try:
            if data.get("format") != "cascade-ilc identification 1":
                raise KeyError("format")
            stages = []
            for s in data["stages"]:
                o = s["orders"]
                stages.append(
                    StageFit(
                        name=s["output"],
                        input=s["input"],
                        orders=(int(o["na"]), int(o["nb"]), int(o["delay"])),
                        A=frozen(np.array(s["A"], float)),
                        B=frozen(np.array(s["B"], float)),
                        theta=frozen(np.array(s["theta"], float)),
                        stderr=frozen(np.array(s["stderr"], float)),
                        covariance=frozen(np.array(s["covariance"], float).reshape(
                            len(s["theta"]), len(s["theta"])
                        )),
                        noise_variance=float(s["noise_variance"]),
                        profile=frozen(np.array(s["profile"], float)),
                        fit=dict(s["fit_percent"]),
                        ljung_box=dict(s["ljung_box"]),
                        autocorrelation=frozen(np.array(s["autocorrelation"], float)),
                        cross_correlation=frozen(np.array(s["cross_correlation"], float)),
                        band=float(s["band"]),
                        criterion=tuple(s.get("criterion", ())),
                    )
                )  # fmt: skip
            return cls(
                stages=tuple(stages),
                disturbance=str(data["disturbance"]),
                criterion=str(data["criterion"]),
                validate=str(data["validate"]),
                batches=int(data["batches"]),
                held_out=tuple(int(k) for k in data["held_out"]),
                source=str(data.get("source", "")),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise IdentificationError(
                f"not a cascade-ilc identification report: bad or missing {exc}"
            ) from None

    @classmethod
    def load(cls, path: str | Path) -> Identification:
        """Read an ``identification.json``.

        Parameters
        ----------
        path : str or pathlib.Path
            The file written by ``cascade-ilc identify``.

        Returns
        -------
        Identification
            The identification it holds.
        """
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise IdentificationError(f"cannot read the identification {p}: {exc}") from None
        if not isinstance(data, dict):
            raise IdentificationError(f"{p}: not a cascade-ilc identification report")
        return cls.from_dict(data)

    def model_toml(self) -> str:
        """The identified stages as ``[[model.stages]]`` tables of a scenario file.

        Returns
        -------
        str
            TOML text to paste into a scenario.
        """
        lines = [
            f"# Identified by cascade-ilc from {self.source or 'recorded batches'} "
            f"({self.batches} batches, disturbance handling {self.disturbance!r}).",
        ]
        for s in self.stages:
            lines += [
                "",
                "[[model.stages]]",
                f'name = "{s.name} (identified, orders na={s.orders[0]}, nb={s.orders[1]}, '
                f'delay={s.orders[2]})"',
                f"A = {_toml_value(s.A.tolist())}",
                f"B = {_toml_value(s.B.tolist())}",
            ]
        return "\n".join(lines) + "\n"


# --- diagnostics ----------------------------------------------------------------------


def _nrmse_fit(y: list[np.ndarray], yhat: list[np.ndarray]) -> float:
    if not y:
        return float("nan")
    a, b = np.concatenate(y), np.concatenate(yhat)
    den = np.linalg.norm(a - a.mean())
    return float(100.0 * (1.0 - np.linalg.norm(a - b) / den)) if den > 0 else float("nan")


def _correlations(
    eps: list[np.ndarray], x: list[np.ndarray], h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pooled within-batch auto- and cross-correlation at lags 0..h (no pair spans a gap)."""
    mean_x = np.concatenate(x).mean()
    ee, ex = np.zeros(h + 1), np.zeros(h + 1)
    for e, u in zip(eps, x, strict=True):
        u = u - mean_x
        for tau in range(min(h, e.size - 1) + 1):
            ee[tau] += e[tau:] @ e[: e.size - tau]
            ex[tau] += e[tau:] @ u[: e.size - tau]  # e(t) against x(t - tau)
    e2 = ee[0]
    x2 = sum(float((u - mean_x) @ (u - mean_x)) for u in x)
    auto = ee / e2 if e2 > 0 else np.zeros(h + 1)
    cross = ex / math.sqrt(e2 * x2) if e2 > 0 and x2 > 0 else np.zeros(h + 1)
    return auto, cross


def _ljung_box(auto: np.ndarray, eps: list[np.ndarray]) -> dict[str, float]:
    """Ljung-Box ``Q = n (n + 2) Σ r_τ² / (n - τ)``, pooled: ``n - τ`` is the pairs at ``τ``.

    Compared with χ² of ``h`` degrees of freedom (the lags tested).
    """
    n = sum(e.size for e in eps)
    taus = np.arange(1, auto.size)
    pairs = np.array([sum(max(e.size - t, 0) for e in eps) for t in taus], dtype=float)
    q = float(n * (n + 2) * np.sum(auto[1:] ** 2 / np.maximum(pairs, 1.0)))
    h = int(taus.size)
    return {"statistic": q, "dof": h, "p_value": float(scipy.special.chdtrc(h, q)) if h else 1.0}


# --- fitting one stage ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Stage:
    """One stage's signals (batch x time, zero-padded), regressors and candidate orders."""

    name: str
    input: str
    Y: np.ndarray
    X: np.ndarray
    lengths: tuple[int, ...]
    layout: _Layout
    candidates: tuple[tuple[int, int, int], ...]
    Z: tuple[np.ndarray, ...] = ()

    def __post_init__(self) -> None:
        lay = self.layout
        full = np.concatenate(
            [-_shifted(self.Y, np.arange(1, lay.na_max + 1)),
             _shifted(self.X, np.arange(lay.x_max + 1)), self.Y[:, :, None]],
            axis=2,
        )  # fmt: skip
        object.__setattr__(self, "Z", tuple(full[k, :L] for k, L in enumerate(self.lengths)))

    def y(self, k: int) -> np.ndarray:
        return self.Y[k, : self.lengths[k]]

    def x(self, k: int) -> np.ndarray:
        return self.X[k, : self.lengths[k]]

    def units(self, batches: Sequence[int], handling: str) -> _Units:
        return _units([self.Z[k] for k in batches], handling, batches)

    def residuals(self, A: np.ndarray, B: np.ndarray, batches: Sequence[int]) -> np.ndarray:
        """Equation errors ``A y - B x`` from rest, (1)-(2), of the batches (padded rows)."""
        idx = list(batches)
        return scipy.signal.lfilter(A, [1.0], self.Y[idx], axis=1) - scipy.signal.lfilter(
            B, [1.0], self.X[idx], axis=1
        )


def _shifted(S: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``S(t - j)`` along axis 1 for every ``j`` in ``lags`` (zeros before ``t = 0``)."""
    K, L = S.shape
    out = np.zeros((K, L, lags.size))
    for c, j in enumerate(lags):
        if j < L:
            out[:, j:, c] = S[:, : L - j]
    return out


@dataclass(frozen=True)
class _Model:
    orders: tuple[int, int, int]
    theta: np.ndarray
    A: np.ndarray
    B: np.ndarray
    covariance: np.ndarray
    noise_variance: float
    dof: int
    profile: np.ndarray  # d(t) of the training batches (a constant row for offsets)
    offsets: dict[int, float] = field(default_factory=dict)  # batch-offset: per batch


def _too_few(st: _Stage, batches: Sequence[int], u: _Units, handling: str, o: tuple) -> str:
    p = o[0] + o[1]
    return (
        f"stage {st.name}: {len(batches)} batch(es) give {u.rows} equations"
        + (f" ({u.lost} taken by the {handling!r} disturbance handling)" if u.lost else "")
        + f" for the {p} parameters of orders na = {o[0]}, nb = {o[1]}, delay = {o[2]}: "
        "too few batches for these orders (record more batches or lower the orders)"
    )


def _fit(
    st: _Stage, batches: Sequence[int], o: tuple, handling: str, u: _Units | None = None
) -> _Model:
    u = u or st.units(batches, handling)
    cols = st.layout.columns(*o)
    f = _solve(u.R, cols) if u.rows - u.lost > cols.size - 1 else None
    if f is None:
        if u.rows - u.lost <= cols.size - 1:
            raise IdentificationError(_too_few(st, batches, u, handling, o))
        raise IdentificationError(
            f"stage {st.name}: the regressors of orders na = {o[0]}, nb = {o[1]}, delay = "
            f"{o[2]} are linearly dependent: the input {st.input} does not excite them "
            "(a richer input, or lower orders)"
        )
    cov, s2, dof = _covariance(u, cols, f)
    A, B = _ab(f.theta, *o)
    res = st.residuals(A, B, batches)
    r = {k: res[j, : st.lengths[k]] for j, k in enumerate(batches)}
    offsets: dict[int, float] = {}
    if handling == "none":
        profile = np.zeros(1)
    elif handling == "offset":
        profile = np.array([np.concatenate(list(r.values())).mean()])
    elif handling == "batch-offset":
        offsets = {k: float(v.mean()) for k, v in r.items()}
        profile = np.array([np.mean(list(offsets.values()))])
    else:  # profile, difference: the mean residual at each t
        Lmax = max(v.size for v in r.values())
        total, count = np.zeros(Lmax), np.zeros(Lmax)
        for v in r.values():
            total[: v.size] += v
            count[: v.size] += 1
        profile = total / count
    return _Model(o, f.theta, A, B, cov, s2, dof, profile, offsets)


def _d(m: _Model, k: int, L: int) -> np.ndarray:
    """The estimated repeatable equation error of batch ``k`` (``L`` samples)."""
    if k in m.offsets:
        return np.full(L, m.offsets[k])
    p = m.profile
    if p.size == 1:
        return np.full(L, p[0])
    return np.concatenate([p[:L], np.full(max(L - p.size, 0), p[-1])])


def _outputs(m: _Model, st: _Stage, batches: Sequence[int]) -> tuple[list, list, list]:
    """One-step predictions, simulations and residuals (minus ``d``) of the batches."""
    idx = list(batches)
    D = np.array([_d(m, k, st.Y.shape[1]) for k in idx])
    r = st.residuals(m.A, m.B, idx) - D
    pred = st.Y[idx] - r
    sim = scipy.signal.lfilter(m.B, m.A, st.X[idx], axis=1) + scipy.signal.lfilter(
        [1.0], m.A, D, axis=1
    )
    cut = [st.lengths[k] for k in idx]
    return tuple([a[j, :L] for j, L in enumerate(cut)] for a in (pred, sim, r))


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


# --- the public entry point -----------------------------------------------------------


def _check_choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise IdentificationError(
            f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}"
        )
    return value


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


def _padded(data: BatchData, i: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Output ``i`` and its input as batch x time arrays, zero-padded to the longest batch."""
    L = data.lengths
    Y, X = np.zeros((2, len(L), max(L)))
    for k, b in enumerate(data.batches):
        Y[k, : L[k]], X[k, : L[k]] = b[i], b[i + 1]
    return Y, X, L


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
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise IdentificationError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(confidence, float | int) and 0 < confidence < 1):
        raise IdentificationError(f"confidence must be a number in (0, 1), got {confidence!r}")
    K = len(data.batches)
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
        band=float(scipy.special.ndtri(0.5 + confidence / 2) / math.sqrt(n)),
        criterion=tuple(table),
    )


# --- uncertainty ----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PlantSet(Sequence):
    """Plausible plants drawn from an identification: a sequence of :class:`Cascade`.

    Attributes
    ----------
    plants : tuple of Cascade
        The identified model first, then the stable draws.
    drawn : int
        Draws made in all.
    rejected : int
        Draws rejected because a stage had a pole on or outside the unit circle.
    seed : int
        Seed of the draws.
    """

    plants: tuple[Cascade, ...]
    drawn: int
    rejected: int
    seed: int

    def __len__(self) -> int:
        return len(self.plants)

    def __getitem__(self, i: Any) -> Any:
        return self.plants[i]


def plausible_plants(identification: Identification, count: int, seed: int = 0) -> PlantSet:
    """Draw stable plants from the estimated parameter covariance of every stage.

    Each stage's ``theta`` is drawn from ``N(theta_hat, covariance)``, the stages
    independently (each is fitted on its own); a draw with a pole ``|z| >= 1`` in a stage
    is rejected and counted. Also reached as ``uncertainty_set(identification, count,
    seed)`` of :mod:`cascade_ilc.analysis`.

    Parameters
    ----------
    identification : Identification
        A cascade identification (2 or more stages).
    count : int
        Stable draws wanted (``>= 1``).
    seed : int, optional
        Seed of the draws.

    Returns
    -------
    PlantSet
        The identified model followed by ``count`` stable draws.

    Raises
    ------
    IdentificationError
        If fewer than one draw in 100 is stable (the model is too uncertain).
    """
    if not isinstance(identification, Identification):
        raise IdentificationError(
            f"identification must be an Identification, got {type(identification).__name__}"
        )
    if len(identification.stages) < 2:
        raise IdentificationError("plausible plants need a cascade of 2 or more stages, got 1")
    for name, v, lo in (("count", count, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise IdentificationError(f"{name} must be an integer >= {lo}, got {v!r}")
    rng = np.random.default_rng(int(seed))
    nominal = identification.model
    plants, drawn, rejected = [nominal], 0, 0
    while len(plants) < count + 1:
        if drawn >= 100 * count:
            raise IdentificationError(
                f"only {len(plants) - 1} of {drawn} draws are stable: the identified model "
                "is too uncertain to draw plausible plants (record more batches)"
            )
        drawn += 1
        stages = []
        for s in identification.stages:
            theta = rng.multivariate_normal(s.theta, s.covariance, method="eigh")
            A, B = _ab(theta, *s.orders)
            if A.size > 1 and np.max(np.abs(np.roots(A))) >= 1.0:
                break
            if not np.any(B != 0):
                break
            stages.append(SubProcess(A, B, f"{s.name} (drawn)"))
        if len(stages) < len(identification.stages):
            rejected += 1
            continue
        plants.append(Cascade(tuple(stages)))
    return PlantSet(tuple(plants), drawn, rejected, int(seed))


@dataclass(frozen=True, eq=False)
class UncertaintyReport:
    """How a design fares over the plants plausible after an identification.

    Attributes
    ----------
    share : float
        Fraction of the plants for which the design converges.
    worst_plant : int
        Index (in the plant set) of the plant with the largest spectral radius.
    worst_spectral_radius : float
        That spectral radius.
    learning_filter : LearningFilter or None
        A filter making every plant converge (``None``: none found, or none needed).
    filtered_share : float
        Fraction converging with that filter (``share`` when no filter).
    plants : int
        Number of plants.
    rejected : int
        Unstable draws rejected while drawing them.
    failed : tuple of int
        Plants whose analysis failed (an SVD that did not converge): left out of the
        share.
    """

    share: float
    worst_plant: int
    worst_spectral_radius: float
    learning_filter: Any
    filtered_share: float
    plants: int
    rejected: int
    failed: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Returns
        -------
        dict of str to Any
            Every attribute, the filter as its own dict.
        """
        lf = self.learning_filter
        return {
            "plants": self.plants,
            "rejected_unstable_draws": self.rejected,
            "share_converging": self.share,
            "worst_plant": self.worst_plant,
            "worst_spectral_radius": _finite(self.worst_spectral_radius),
            "learning_filter": None if lf is None else lf.to_dict(),
            "share_converging_with_filter": self.filtered_share,
            "analysis_failed": list(self.failed),
        }


def assess_uncertainty(
    design: Any, plants: PlantSet, reference: Any, disturbances: Any = None, *, cutoffs: Any = None
) -> UncertaintyReport:
    """The share of plausible plants for which a design converges, and a filter for all.

    Runs :func:`~cascade_ilc.analysis.robustness` on each plant of ``plants``; when some plant does
    not converge and ``design`` is Solution 2, :func:`~cascade_ilc.analysis.choose_filter`
    looks for a learning filter making every one converge.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design (usually on the identified model).
    plants : PlantSet
        From :func:`plausible_plants`.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    cutoffs : array_like, optional
        Cut-offs :func:`~cascade_ilc.analysis.choose_filter` tries (its default grid of
        20 when omitted; every one costs an analysis of every plant).

    Returns
    -------
    UncertaintyReport
        The share, the worst plant and the filter.
    """
    from .analysis import choose_filter, robustness
    from .design import CascadeDesign

    if not isinstance(plants, PlantSet):
        raise IdentificationError(f"plants must be a PlantSet, got {type(plants).__name__}")
    verdicts, failed = [], []
    for i, plant in enumerate(plants):
        try:
            rob = robustness(design, [plant], reference, disturbances, transient=False)
            verdicts.append((i, rob.verdicts[0]))
        except np.linalg.LinAlgError:  # the analysis's SVD did not converge on this plant
            failed.append(i)
    if not verdicts:
        raise IdentificationError("the analysis failed on every plausible plant")
    ok = [v.kind == "converges" for _, v in verdicts]
    share = float(np.mean(ok))
    radius = [v.spectral_radius for _, v in verdicts]
    j = int(np.nanargmax(radius))
    lf, fshare = None, share
    if not all(ok) and isinstance(design, CascadeDesign):
        kept = [plants[i] for i, _ in verdicts]
        try:
            choice = choose_filter(design, kept, reference, disturbances, cutoffs=cutoffs)
        except np.linalg.LinAlgError:
            choice = None
        if choice is not None and choice.learning_filter is not None:
            lf = choice.learning_filter
            fr = robustness(choice.design, kept, reference, disturbances, transient=False)
            fshare = float(np.mean([v.kind == "converges" for v in fr.verdicts]))
    return UncertaintyReport(
        share=share,
        worst_plant=verdicts[j][0],
        worst_spectral_radius=float(radius[j]),
        learning_filter=lf,
        filtered_share=fshare,
        plants=len(plants),
        rejected=plants.rejected,
        failed=tuple(failed),
    )


# --- TOML -----------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isfinite(v):
            return repr(v)
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, Sequence):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise IdentificationError(f"cannot write {v!r} to TOML")


def _toml_table(data: Mapping[str, Any], prefix: str) -> list[str]:
    def is_tables(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)

    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in data.items()
        if not (isinstance(v, Mapping) or is_tables(v))
    ]
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping):
            lines += ["", f"[{name}]", *_toml_table(v, name)]
        elif is_tables(v):
            for x in v:
                lines += ["", f"[[{name}]]", *_toml_table(x, name)]
    return lines


def scenario_toml(scenario: Any, model: Cascade, *, note: str = "") -> str:
    """A complete scenario file: ``scenario`` with its design model replaced by ``model``.

    Parameters
    ----------
    scenario : Scenario
        Gives the plant, horizons, weights, reference and disturbances.
    model : Cascade
        The identified model (as many stages as the scenario's plant).
    note : str, optional
        Appended to the scenario's notes.

    Returns
    -------
    str
        TOML text that :func:`~cascade_ilc.scenarios.load_scenario` reads back.
    """
    from dataclasses import replace

    from .scenarios import Scenario

    if not isinstance(scenario, Scenario):
        raise IdentificationError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    notes = (*scenario.notes, note) if note else scenario.notes
    try:
        new = replace(scenario, model=model, notes=notes)
    except CascadeILCError as exc:
        raise IdentificationError(
            f"the identified model does not fit the scenario: {exc}"
        ) from None
    return "\n".join(_toml_table(new.to_dict(), "")).lstrip() + "\n"


# --- figures and files ----------------------------------------------------------------


def _shown_batches(ident: Identification) -> tuple[list[int], str]:
    if ident.held_out:
        return list(ident.held_out[-3:]), "held-out"
    return list(
        range(max(0, ident.batches - 3), ident.batches)
    ), "training (k-fold: every batch is in the final fit)"


def plot_identification(ident: Identification, data: BatchData) -> dict[str, Any]:
    """The identification's figures, one dict entry per file stem.

    ``<stage>_fit``: measured against simulated output (and one-step prediction) on
    held-out batches; ``<stage>_residuals``: residual autocorrelation and
    residual/input cross-correlation with their bands; ``<stage>_criterion``: the
    criterion against the number of parameters (when orders were selected).

    Parameters
    ----------
    ident : Identification
        The result of :func:`identify` on ``data``.
    data : BatchData
        The batches identified.

    Returns
    -------
    dict of str to matplotlib.figure.Figure
        The figures (not saved).
    """
    from matplotlib.figure import Figure

    figs: dict[str, Any] = {}
    shown, kind = _shown_batches(ident)
    for i, s in enumerate(ident.stages):
        m = _Model(s.orders, s.theta, s.A, s.B, s.covariance, s.noise_variance, 0, s.profile)
        st = _Stage(s.name, s.input, *_padded(data, i), _Layout(0, 0), ())
        fig = Figure(figsize=(8, 2.2 * len(shown) + 0.6), layout="constrained")
        axes = fig.subplots(len(shown), 1, squeeze=False)[:, 0]
        preds, sims, _ = _outputs(m, st, shown)
        for ax, k, pred, sim in zip(axes, shown, preds, sims, strict=True):
            ax.plot(st.y(k), color="k", lw=1.2, label="measured")
            ax.plot(sim, color="C0", lw=1.0, label="simulated (from the input)")
            ax.plot(pred, color="C1", lw=0.8, ls="--", label="one-step prediction")
            ax.set_ylabel(f"{s.name}, batch {data.labels[k]}")
        axes[0].legend(loc="best", fontsize="small")
        axes[-1].set_xlabel("t")
        f = s.fit
        fig.suptitle(
            f"{s.name}: {kind} batches; fit % simulation {f['simulation']['held-out']:.1f}, "
            f"prediction {f['prediction']['held-out']:.1f} (held-out)",
            fontsize="medium",
        )
        figs[f"{s.name}_fit"] = fig

        fig = Figure(figsize=(8, 5), layout="constrained")
        a1, a2 = fig.subplots(2, 1)
        lags = np.arange(s.autocorrelation.size)
        for ax, r, title in (
            (
                a1,
                s.autocorrelation,
                f"residual autocorrelation (Ljung-Box p = {s.ljung_box['p_value']:.3g})",
            ),
            (a2, s.cross_correlation, f"cross-correlation of the residual with {s.input}(t - τ)"),
        ):
            ax.vlines(lags, 0, r, color="C0")
            ax.plot(lags, r, "o", color="C0", ms=3)
            ax.axhspan(-s.band, s.band, color="0.85", zorder=0, label="confidence band")
            ax.axhline(0, color="k", lw=0.6)
            ax.set_title(f"{s.name}: {title}", fontsize="medium")
        a2.set_xlabel("lag τ")
        a1.legend(loc="upper right", fontsize="small")
        figs[f"{s.name}_residuals"] = fig

        rows = [r for r in s.criterion if r.get(ident.criterion) is not None]
        if rows:
            fig = Figure(figsize=(7, 4), layout="constrained")
            ax = fig.subplots()
            p = np.array([r["parameters"] for r in rows])
            v = np.array([r[ident.criterion] for r in rows])
            ax.plot(p, v, "o", color="C0", ms=4)
            j = next(j for j, r in enumerate(rows) if (r["na"], r["nb"], r["delay"]) == s.orders)
            ax.plot(
                p[j], v[j], "*", color="C3", ms=14, label=f"chosen (na, nb, delay) = {s.orders}"
            )
            ax.set_xlabel("parameters na + nb")
            ax.set_ylabel(ident.criterion.upper())
            ax.set_title(f"{s.name}: order selection over (na, nb, delay)", fontsize="medium")
            ax.legend(fontsize="small")
            figs[f"{s.name}_criterion"] = fig
    return figs


def write_identification(ident: Identification, data: BatchData, out: str | Path) -> list[str]:
    """Write ``model.toml``, ``identification.json`` and the figures to ``out``.

    Parameters
    ----------
    ident : Identification
        The result of :func:`identify`.
    data : BatchData
        The batches identified (for the figures).
    out : str or pathlib.Path
        The folder (created).

    Returns
    -------
    list of str
        The file names written.
    """
    from .plotting import save_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model.toml").write_text(ident.model_toml(), encoding="utf-8")
    text = json.dumps(_json_ready(ident.to_dict()), indent=2, allow_nan=False)
    (out / "identification.json").write_text(text + "\n", encoding="utf-8")
    names = ["model.toml", "identification.json"]
    for stem, fig in plot_identification(ident, data).items():
        names.append(save_figure(fig, out / f"{stem}.png").name)
    return names


def _json_ready(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_ready(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_ready(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def fit_table(ident: Identification) -> str:
    """A plain-text table of every stage's orders, gain, fit % and whiteness.

    Parameters
    ----------
    ident : Identification
        The identification.

    Returns
    -------
    str
        One line per stage.
    """
    head = (
        f"{'stage':>6} {'input':>6} {'na,nb,d':>8} {'gain':>9} {'sim tr%':>8} {'sim ho%':>8} "
        f"{'pred tr%':>8} {'pred ho%':>8} {'LB p':>7}"
    )
    lines = [head]
    for s in ident.stages:
        f = s.fit
        lines.append(
            f"{s.name:>6} {s.input:>6} {','.join(map(str, s.orders)):>8} {s.gain:>9.4g} "
            f"{f['simulation']['training']:>8.2f} {f['simulation']['held-out']:>8.2f} "
            f"{f['prediction']['training']:>8.2f} {f['prediction']['held-out']:>8.2f} "
            + (
                f"{'exact':>7}"
                if s.ljung_box.get("exact_fit")
                else f"{s.ljung_box['p_value']:>7.3g}"
            )
        )
        coef = ", ".join(f"{v:.4g} ± {e:.2g}" for v, e in zip(s.theta, s.stderr, strict=True))
        lines.append(f"{'':>6} theta = [{coef}]")
    return "\n".join(lines)
