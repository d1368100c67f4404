"""What a run returns: :class:`SimulationResult`, :class:`EnsembleResult` and their checks."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import to_float_array
from ..controllers import as_reference
from ..exceptions import SimulationError
from ..metrics import iae, rmse, sae
from ._plants import DIVERGENCE_LIMIT


def _kept_or_copied(name: str, value: Any) -> np.ndarray:
    """``value`` itself if nothing can write it, else a new float array to make read-only.

    Nothing can write a float array that is read-only, as is every array it views
    (as :func:`~cascade_ilc._arrays.frozen` makes them).
    """
    arr = value
    while isinstance(arr, np.ndarray) and not arr.flags.writeable:
        if arr.base is None:
            if value.dtype == np.float64:
                return value
            break
        arr = arr.base
    return to_float_array(name, value, SimulationError)


def _read_only(arr: np.ndarray) -> np.ndarray:
    """``arr`` made read-only in place (a fresh array nobody else writes)."""
    if arr.flags.writeable:
        arr.setflags(write=False)
    return arr


def _taken(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array that cannot be written (copied unless nothing can)."""
    return _read_only(_kept_or_copied(name, value))


def batch_indices(
    reference: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    aborted: np.ndarray | None = None,
    names: tuple[str, ...] = ("sae", "rmse", "iae"),
) -> dict[str, np.ndarray]:
    """SAE (50), RMSE and IAE of batches, with the rules of :class:`SimulationResult`.

    A batch with a NaN in its error or a signal beyond :data:`DIVERGENCE_LIMIT` is
    unfinished (``inf``); an aborted one gets NaN.

    Parameters
    ----------
    reference : numpy.ndarray
        ``y_r(0..T)``.
    y : numpy.ndarray
        ``(S, R, T + 1)``: outputs of ``R`` batches.
    u : numpy.ndarray
        ``(R, T + 1)``: their inputs.
    aborted : numpy.ndarray, optional
        ``(R,)`` booleans.
    names : tuple of str, optional
        Which of ``"sae"``, ``"rmse"`` and ``"iae"`` to compute.

    Returns
    -------
    dict
        ``{"sae": ..., "rmse": ..., "iae": ...}`` (those named), each of shape ``(R,)``.
    """
    error = reference - y[0]
    done = np.all(np.isfinite(error[..., 1:]), axis=-1)
    done &= np.all(np.abs(y) < DIVERGENCE_LIMIT, axis=(0, 2))
    done &= np.all(np.abs(u) < DIVERGENCE_LIMIT, axis=-1)
    clean = np.where(np.isfinite(error), error, 0.0)
    flags = np.zeros(u.shape[0], dtype=bool) if aborted is None else aborted
    return {
        name: np.where(flags, np.nan, np.where(done, index(clean), np.inf))
        for name, index in (("sae", sae), ("rmse", rmse), ("iae", iae))
        if name in names
    }


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Signals of the kept batches of a closed-loop run, and the indices of every batch.

    Row ``j`` of every ``(len(kept), T + 1)`` array is the ``kept[j]``-th batch run
    (every batch by default: row ``j`` is then the ``j + 1``-th): batch
    ``k = kept[j]`` unless an earlier batch was aborted without being learned from
    (``aborted``; docs/real_machine.md). When a run diverged, ``diverged_at`` holds
    ``(k, t)`` of the first sample beyond :data:`DIVERGENCE_LIMIT`, later samples are
    NaN and the SAE (and RMSE, IAE) of the unfinished batches, those with a NaN or a
    signal beyond the limit, is ``inf``. Arrays that nothing can write (read-only, like
    the library's own) are kept as they are; others are copied. ``error`` and ``iae``
    are computed when first read.

    Attributes
    ----------
    label : str
        Which controller produced it.
    reference : numpy.ndarray
        ``y_r(0..T)``.
    y : numpy.ndarray
        Outputs of every stage of the kept batches, ``(S, len(kept), T + 1)``,
        outermost first.
    u : numpy.ndarray
        Input of the kept batches, ``(len(kept), T + 1)``.
    d : numpy.ndarray
        The disturbances the kept batches used, ``(S, len(kept), T + 1)``.
    diverged_at : tuple of int or None
        ``(k, t)`` where the run was stopped, if it was.
    replaced : numpy.ndarray, optional
        ``(S, len(kept), T + 1)`` booleans: the samples a fault policy replaced (their
        value in ``y`` is the replacement the controller stored). All ``False`` by
        default.
    aborted : numpy.ndarray, optional
        ``(len(kept),)`` booleans: the kept batches aborted before ``T``; their samples
        after the abort are NaN and their SAE, RMSE and IAE NaN. All ``False`` by
        default.
    constraint_status : numpy.ndarray, optional
        ``(len(kept), T + 1)`` ``int8``: the
        :class:`~cascade_ilc.constraints.ConstraintStatus` of every sample (0 by
        default).
    supervisor_actions : tuple of Action, optional
        What a :class:`~cascade_ilc.supervisor.Supervisor` did during the run.
    kept : numpy.ndarray, optional
        Numbers (from 1, increasing) of the batches run whose signals are kept; every
        batch by default.
    sae, rmse : numpy.ndarray, optional
        SAE (50) and RMSE over ``t = 1..T`` of every batch run, ``(K,)``, ``K >=
        kept[-1]``; computed from the signals when not given (then every batch must be
        kept).
    error, iae : numpy.ndarray
        Properties: ``y_r - y0`` and the IAE of the kept batches (read-only).
    y0, y1, d0, d1 : numpy.ndarray
        Properties: stages 0 and 1.
    """

    label: str
    reference: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    diverged_at: tuple[int, int] | None = None
    replaced: np.ndarray | None = None
    aborted: np.ndarray | None = None
    constraint_status: np.ndarray | None = None
    supervisor_actions: tuple = ()
    kept: np.ndarray | None = None
    sae: np.ndarray | None = None
    rmse: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.label, str):
            raise SimulationError(f"label must be a string, got {type(self.label).__name__}")
        _diverged_at(self.diverged_at)
        arrays = {
            name: _kept_or_copied(name, getattr(self, name))
            for name in ("reference", "y", "u", "d")
        }
        shape = arrays["u"].shape
        if len(shape) != 2:
            raise SimulationError(f"u must have shape (K, T+1), got {shape}")
        y = arrays["y"]
        if y.ndim != 3 or y.shape[0] < 2 or y.shape[1:] != shape:
            raise SimulationError(f"y has shape {y.shape}, expected (S, {shape[0]}, {shape[1]})")
        if arrays["d"].shape != y.shape:
            raise SimulationError(f"d has shape {arrays['d'].shape}, expected {y.shape}")
        if arrays["reference"].shape != shape[-1:]:
            raise SimulationError(
                f"reference has shape {arrays['reference'].shape}, expected {shape[-1:]}"
            )
        for name, arr in arrays.items():
            if arr.flags.writeable:
                arr.setflags(write=False)  # a fresh copy already: no second one
            object.__setattr__(self, name, arr)
        self._flags(y.shape)
        self._per_batch(shape[0])

    @functools.cached_property
    def error(self) -> np.ndarray:
        """``y_r - y0`` of the kept batches, ``(len(kept), T + 1)`` (read-only)."""
        return _read_only(self.reference - self.y[0])

    @functools.cached_property
    def iae(self) -> np.ndarray:
        """IAE of the kept batches, ``(len(kept),)``, by the rules of the SAE (read-only)."""
        values = batch_indices(self.reference, self.y, self.u, self.aborted, ("iae",))
        return _read_only(values["iae"])

    def _per_batch(self, rows: int) -> None:
        """``kept``, ``sae`` and ``rmse``: checked, or from the signals of every batch."""
        if self.kept is None:
            kept = np.arange(1, rows + 1)
        else:
            kept = np.asarray(self.kept)
            if kept.ndim != 1 or kept.dtype.kind not in "iu" or kept.size != rows:
                raise SimulationError(
                    f"kept must be {rows} batch numbers (one per row of u), got {self.kept!r}"
                )
        if (self.sae is None) != (self.rmse is None):
            raise SimulationError("give both sae and rmse, or neither")
        if self.sae is None:
            if not np.array_equal(kept, np.arange(1, rows + 1)):
                raise SimulationError("sae and rmse must be given when not every batch is kept")
            values = batch_indices(self.reference, self.y, self.u, self.aborted, ("sae", "rmse"))
            per = {"sae": values["sae"], "rmse": values["rmse"]}
        else:
            per = {name: _taken(name, getattr(self, name)) for name in ("sae", "rmse")}
            K = per["sae"].shape[0] if per["sae"].ndim == 1 else -1
            for name, arr in per.items():
                if arr.shape != (K,):
                    raise SimulationError(f"{name} must have shape (K,), got {arr.shape}")
        K = per["sae"].size
        if rows and (kept[0] < 1 or kept[-1] > K or (rows > 1 and (kept[1:] <= kept[:-1]).any())):
            raise SimulationError(f"kept must be increasing batch numbers in 1..{K}, got {kept!r}")
        object.__setattr__(self, "kept", _read_only(kept.astype(np.int64)))
        for name, arr in per.items():
            object.__setattr__(self, name, _read_only(arr))

    def _flags(self, shape: tuple[int, ...]) -> None:
        """Check ``replaced``, ``aborted`` and ``constraint_status``; default them."""
        specs = (
            ("replaced", shape, bool),
            ("aborted", shape[1:2], bool),
            ("constraint_status", shape[1:], np.int8),
        )
        for name, want, dtype in specs:
            value = getattr(self, name)
            if value is None:  # the default: all zero, made here (nobody else holds it)
                arr = np.zeros(want, dtype=dtype)
            else:
                arr = np.asarray(value)
                kind = "b" if dtype is bool else "iu"
                if arr.shape != want or arr.dtype.kind not in kind:
                    raise SimulationError(
                        f"{name} must be an array of {np.dtype(dtype).name} of shape {want}, "
                        f"got {arr.dtype} of shape {arr.shape}"
                    )
                arr = arr.astype(dtype, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.y.shape[0]

    @property
    def y0(self) -> np.ndarray:
        """Outermost output, ``(K, T + 1)``."""
        return self.y[0]

    @property
    def y1(self) -> np.ndarray:
        """Output of stage 1 (the intermediate variable), ``(K, T + 1)``."""
        return self.y[1]

    @property
    def d0(self) -> np.ndarray:
        """Outermost stage's disturbance, ``(K, T + 1)``."""
        return self.d[0]

    @property
    def d1(self) -> np.ndarray:
        """Stage 1's disturbance, ``(K, T + 1)``."""
        return self.d[1]

    @property
    def batches(self) -> int:
        """Number of batches ``K`` run (``sae`` has one value per batch)."""
        return self.sae.shape[-1]

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.u.shape[-1] - 1


def _diverged_at(value: Any) -> None:
    """``None`` or ``(k, t)`` with ``k >= 1``, ``t >= 0`` integers."""
    ok = value is None or (
        isinstance(value, tuple)
        and len(value) == 2
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in value)
        and value[0] >= 1
        and value[1] >= 0
    )
    if not ok:
        raise SimulationError(
            f"diverged_at must be None or (k, t) with integers k >= 1, t >= 0, got {value!r}"
        )


def _check_kept(
    kept: Any, y: Any, u: Any, d: Any, sae: Any, rmse: Any, E: int
) -> dict[str, np.ndarray]:
    """Shapes of an ensemble's arrays (``E`` members), read-only."""
    arrays = {
        name: _taken(name, value)
        for name, value in (("y", y), ("u", u), ("d", d), ("sae", sae), ("rmse", rmse))
    }
    raw = np.asarray(kept)
    if raw.ndim != 1 or raw.size == 0 or raw.dtype.kind not in "iu":
        raise SimulationError(f"kept must be a non-empty sequence of batch numbers, got {kept!r}")
    sae_shape = arrays["sae"].shape
    if len(sae_shape) != 2 or sae_shape[0] != E:
        raise SimulationError(f"sae has shape {sae_shape}, expected ({E}, K)")
    K = sae_shape[-1]
    if np.any(np.diff(raw) <= 0) or raw[0] < 1 or raw[-1] > K:
        raise SimulationError(f"kept must be increasing batch numbers in 1..{K}, got {kept!r}")
    y = arrays["y"]
    if y.ndim != 4 or y.shape[0] != E or y.shape[1] < 2 or y.shape[2] != raw.size:
        raise SimulationError(f"y has shape {y.shape}, expected ({E}, S, {raw.size}, T+1)")
    S, T1 = y.shape[1], y.shape[-1]
    expected = {"u": (E, raw.size, T1), "d": (E, S, raw.size, T1), "rmse": sae_shape}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise SimulationError(f"{name} has shape {arrays[name].shape}, expected {shape}")
    arrays["kept"] = _read_only(np.array(raw, dtype=np.int64))
    return arrays


@dataclass(frozen=True, eq=False)
class EnsembleResult:
    """``E`` runs of one controller on a leading ensemble axis (read-only arrays).

    Member ``e`` (``result[e]``, a :class:`SimulationResult`) is the run of
    :func:`simulate` from the controller's state with plant ``e`` and disturbances
    ``e``.

    Parameters
    ----------
    label : str
        Which controller produced it.
    reference : array_like
        ``y_r(0..T)``.
    kept : array_like of int
        Batch numbers ``k`` (from 1, increasing) whose signals are kept.
    y : array_like
        ``(E, S, len(kept), T + 1)``.
    u : array_like
        ``(E, len(kept), T + 1)``.
    d : array_like
        ``(E, S, len(kept), T + 1)``: the disturbances of the kept batches.
    sae, rmse : array_like
        ``(E, K)``: every batch of every member.
    diverged_at : tuple
        Per member, ``(k, t)`` where its run was stopped, or ``None``.
    """

    label: str
    reference: np.ndarray
    kept: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    sae: np.ndarray
    rmse: np.ndarray
    diverged_at: tuple[tuple[int, int] | None, ...]

    def __post_init__(self) -> None:
        E = np.shape(self.sae)[0] if np.ndim(self.sae) == 2 else -1
        arrays = _check_kept(self.kept, self.y, self.u, self.d, self.sae, self.rmse, E)
        ref = as_reference(self.reference)
        if ref.size != arrays["y"].shape[-1]:
            raise SimulationError(
                f"reference has {ref.size} samples, the signals {arrays['y'].shape[-1]}"
            )
        arrays["reference"] = ref
        div = tuple(self.diverged_at)
        if len(div) != E:
            raise SimulationError(
                f"diverged_at must have one entry per member ({E}), got {len(div)}"
            )
        for name, value in arrays.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "diverged_at", div)

    def __len__(self) -> int:
        return self.sae.shape[0]

    def __getitem__(self, e: int) -> SimulationResult:
        if not isinstance(e, int | np.integer) or not -len(self) <= e < len(self):
            raise SimulationError(
                f"member index must be an integer in 0..{len(self) - 1}, got {e!r}"
            )
        return SimulationResult(
            label=self.label,
            reference=self.reference,
            y=self.y[e],
            u=self.u[e],
            d=self.d[e],
            diverged_at=self.diverged_at[e],
            kept=self.kept,
            sae=self.sae[e],
            rmse=self.rmse[e],
        )

    @property
    def batches(self) -> int:
        """Number of batches ``K`` run."""
        return self.sae.shape[-1]

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.reference.size - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.y.shape[1]

    @property
    def y0(self) -> np.ndarray:
        """Outermost outputs of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.y[:, 0]

    @property
    def y1(self) -> np.ndarray:
        """Outputs of stage 1 of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.y[:, 1]

    @property
    def error(self) -> np.ndarray:
        """``y_r - y0`` of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.reference - self.y[:, 0]

    def summary(self, levels: Sequence[float] = (0.05, 0.5, 0.95)) -> Any:
        """SAE per batch over the members: mean, spread, quantiles, best and worst.

        Parameters
        ----------
        levels : sequence of float, optional
            Probability levels of the quantiles.

        Returns
        -------
        SaeSummary
            See :func:`cascade_ilc.engine.sae_summary`.
        """
        from ..engine import sae_summary

        return sae_summary(self.sae, levels)
