"""Closed-loop batch simulation: a controller against a true process, batch after batch.

The true process is any object with the step interface of :class:`BatchPlant`; a
:class:`CascadePlant` simulates a CARMA cascade of any orders, which may differ from
the design model. Disturbances are equation errors, ``A0 y0 = B0 y1 + d0`` and
``A1 y1 = B1 u + d1`` (method.md), given per batch and sample.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from tqdm.auto import tqdm

from ._arrays import frozen, to_float_array
from .controllers import BatchController
from .exceptions import SimulationError
from .metrics import iae, rmse, sae
from .models import Cascade

__all__ = [
    "BatchPlant",
    "CascadePlant",
    "Disturbances",
    "EnsembleResult",
    "SignalSpec",
    "SimulationResult",
    "simulate",
    "simulate_ensemble",
]

#: Magnitude beyond which a run is declared divergent and stopped (before overflow).
DIVERGENCE_LIMIT = 1e100


@runtime_checkable
class BatchPlant(Protocol):
    """Step interface of a true process, in the causal order of method.md.

    Per batch the simulator calls ``start_batch()`` once, then for ``t = 0..T``:
    ``y0 = measure(d0)`` (the outer output, which may depend on ``y1`` up to
    ``t - 1`` only), then ``y1 = apply(u, d1)`` (the inner output after ``u(t)`` is
    applied). ``d0`` and ``d1`` are the disturbances of that sample; a plant may use
    them as equation errors or ignore them. Any nonlinear plant with these three
    methods can be simulated.
    """

    def start_batch(self) -> None:
        """Return to rest: every signal is 0 for ``t < 0``."""

    def measure(self, d0: float) -> float:
        """Advance the outer process to the new sample and return ``y0(t)``.

        Parameters
        ----------
        d0 : float
            Outer disturbance ``d0(t, k)`` of this sample (the equation error of (1)
            for a CARMA plant); a plant may ignore it.

        Returns
        -------
        float
            ``y0(t, k)``, which may depend on ``y1`` up to ``t - 1`` only.
        """

    def apply(self, u: float, d1: float) -> float:
        """Apply ``u(t)`` to the inner process and return ``y1(t)``.

        Parameters
        ----------
        u : float
            Input ``u(t, k)`` computed by the controller.
        d1 : float
            Inner disturbance ``d1(t, k)`` of this sample (the equation error of (2)
            for a CARMA plant); a plant may ignore it.

        Returns
        -------
        float
            ``y1(t, k)``, the intermediate variable once ``u(t, k)`` is applied.
        """


class CascadePlant:
    """A two-stage CARMA cascade as a true process, (1)-(2).

    Parameters
    ----------
    cascade : Cascade
        The true process (any orders; it may differ from the design model).
    """

    def __init__(self, cascade: Cascade):
        if not isinstance(cascade, Cascade):
            raise SimulationError(f"cascade must be a Cascade, got {type(cascade).__name__}")
        if len(cascade.stages) != 2:
            raise SimulationError(
                f"CascadePlant simulates two stages (the paper's case), got {len(cascade.stages)}"
            )
        self.cascade = cascade
        outer, inner = cascade.outer, cascade.inner
        self._y0 = np.zeros(outer.n)  # y0(t-1), ..., y0(t-n0)
        self._x0 = np.zeros(outer.m + 1)  # y1(t), y1(t-1), ..., y1(t-m0)
        self._y1 = np.zeros(inner.n)  # y1(t-1), ..., y1(t-n1)
        self._x1 = np.zeros(inner.m + 1)  # u(t), ..., u(t-m1)

    @staticmethod
    def _push(buf: np.ndarray, value: float) -> None:
        if buf.size:
            buf[1:] = buf[:-1]
            buf[0] = value

    def start_batch(self) -> None:
        """Return to rest."""
        for buf in (self._y0, self._x0, self._y1, self._x1):
            buf[:] = 0.0

    def measure(self, d0: float) -> float:
        """``y0(t)`` from (1); ``b_{0,0} = 0``, so ``y1(t)`` is not needed yet.

        Parameters
        ----------
        d0 : float
            Equation error ``d0(t, k)`` of (1).

        Returns
        -------
        float
            ``y0(t) = -sum_j a_{0,j} y0(t-j) + sum_{j>=1} b_{0,j} y1(t-j) + d0(t)``, (1).
        """
        self._push(self._x0, 0.0)  # slot for y1(t), filled by apply()
        y0 = self.cascade.outer.output(self._y0, self._x0, d0)
        self._push(self._y0, y0)
        return y0

    def apply(self, u: float, d1: float) -> float:
        """``y1(t)`` from (2) once ``u(t)`` is applied.

        Parameters
        ----------
        u : float
            Input ``u(t, k)``.
        d1 : float
            Equation error ``d1(t, k)`` of (2).

        Returns
        -------
        float
            ``y1(t) = -sum_j a_{1,j} y1(t-j) + sum_j b_{1,j} u(t-j) + d1(t)``, (2).
        """
        self._push(self._x1, u)
        y1 = self.cascade.inner.output(self._y1, self._x1, d1)
        self._push(self._y1, y1)
        self._x0[0] = y1
        return y1


@dataclass(frozen=True, eq=False)
class SignalSpec:
    """A disturbance signal: a repeatable part and a non-repeatable noise.

    ``d(t, k) = offset + sum_i a_i sin(w_i t + phi_i) + values(t, k) + noise * n(t, k)``,
    with ``n`` uniform on ``[-1, 1]`` (or standard normal), drawn afresh for every
    ``t`` and ``k``. The paper's (44) is ``SignalSpec(sinusoids=((5, 0.05, 0),))`` and
    (45) is ``SignalSpec(noise=2)``.

    Parameters
    ----------
    offset : float, optional
        Constant part.
    sinusoids : sequence of (amplitude, frequency, phase), optional
        Repeatable sinusoids; frequency in radians per sample.
    noise : float, optional
        Amplitude of the non-repeatable part, ``>= 0``.
    noise_kind : {"uniform", "gaussian"}, optional
        Distribution of ``n(t, k)``.
    values : array_like, optional
        Explicit samples added to the rest: ``T + 1`` values repeated in every batch,
        or a ``K x (T + 1)`` table, one row per batch (at least as many rows as batches
        are run). Stored as a read-only array (``None`` when not given).
    """

    offset: float = 0.0
    sinusoids: tuple[tuple[float, float, float], ...] = ()
    noise: float = 0.0
    noise_kind: str = "uniform"
    values: np.ndarray | None = None

    def __post_init__(self) -> None:
        triples = "a sequence of (amplitude, frequency, phase) triples"
        sins = to_float_array("sinusoids", list(self.sinusoids), SimulationError, triples)
        if sins.size and (sins.ndim != 2 or sins.shape[1] != 3):
            raise SimulationError(f"sinusoids must be {triples}, got {self.sinusoids!r}")
        scalars = {}
        for name in ("offset", "noise"):
            x = to_float_array(name, getattr(self, name), SimulationError, "a number")
            if x.ndim != 0 or not np.isfinite(x):
                raise SimulationError(
                    f"{name} must be a finite number, got {getattr(self, name)!r}"
                )
            scalars[name] = float(x)
        if not np.all(np.isfinite(sins)):
            raise SimulationError(f"sinusoids must be finite, got {sins.tolist()}")
        if scalars["noise"] < 0:
            raise SimulationError(f"noise must be >= 0 (an amplitude), got {self.noise}")
        if self.noise_kind not in ("uniform", "gaussian"):
            raise SimulationError(
                f"noise_kind must be 'uniform' or 'gaussian', got {self.noise_kind!r}"
            )
        table = None
        if self.values is not None:
            table = to_float_array("values", self.values, SimulationError, "a table of numbers")
            if table.ndim not in (1, 2) or table.size == 0 or not np.all(np.isfinite(table)):
                raise SimulationError(
                    f"values must be finite, of shape (T+1,) or (K, T+1), got shape {table.shape}"
                )
            table = frozen(table)
        object.__setattr__(self, "sinusoids", tuple(map(tuple, sins.reshape(-1, 3).tolist())))
        object.__setattr__(self, "offset", scalars["offset"])
        object.__setattr__(self, "noise", scalars["noise"])
        object.__setattr__(self, "values", table)

    def _key(self) -> tuple:
        table = None if self.values is None else (self.values.shape, self.values.tobytes())
        return (self.offset, self.sinusoids, self.noise, self.noise_kind, table)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SignalSpec):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def repeatable(self, T: int) -> np.ndarray:
        """The offset and sinusoids over ``t = 0..T``.

        Parameters
        ----------
        T : int
            Last sample index.

        Returns
        -------
        numpy.ndarray
            Shape ``(T + 1,)``.
        """
        t = np.arange(T + 1, dtype=float)
        d = np.full(T + 1, self.offset)
        for amp, freq, phase in self.sinusoids:
            d += amp * np.sin(freq * t + phase)
        return d

    def realize(self, batches: int, T: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``d(t, k)`` for ``batches`` batches.

        Parameters
        ----------
        batches : int
            Number of batches ``K``.
        T : int
            Last sample index.
        rng : numpy.random.Generator
            Source of the non-repeatable noise (drawn even when ``noise = 0``, so that
            a stream does not depend on the amplitude).

        Returns
        -------
        numpy.ndarray
            Shape ``(batches, T + 1)``.
        """
        if self.noise_kind == "uniform":
            n = rng.uniform(-1.0, 1.0, size=(batches, T + 1))
        else:
            n = rng.standard_normal(size=(batches, T + 1))
        d = self.repeatable(T)[None, :] + self.noise * n
        if self.values is not None:
            table = self.values
            rows = table.shape[0] if table.ndim == 2 else batches
            if table.shape[-1] != T + 1 or rows < batches:
                raise SimulationError(
                    f"values has shape {table.shape}: expected ({T + 1},) or (K, {T + 1}) with "
                    f"K >= {batches} batches"
                )
            d += table[:batches] if table.ndim == 2 else table[None, :]
        return d


def _count(name: str, value: Any, minimum: int) -> int:
    """An integer argument ``>= minimum``, or a SimulationError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise SimulationError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class Disturbances:
    """Equation errors ``d0[k, t]`` and ``d1[k, t]`` for every batch and sample.

    Parameters
    ----------
    d0, d1 : array_like
        Shape ``(K, T + 1)``, or ``(T + 1,)`` for a disturbance repeated in every
        batch (broadcast to ``batches``); ``T >= 1``.
    batches : int, optional
        ``K``; needed only when both arrays are one-dimensional.
    """

    d0: np.ndarray
    d1: np.ndarray
    batches: int | None = None

    def __post_init__(self) -> None:
        arrays = []
        for name in ("d0", "d1"):
            arr = to_float_array(name, getattr(self, name), SimulationError)
            if arr.ndim not in (1, 2) or arr.shape[-1] < 2:
                raise SimulationError(
                    f"{name} must have shape (K, T+1) or (T+1,) with T >= 1, got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise SimulationError(f"{name} must be finite, got a NaN or an infinity")
            arrays.append(arr)
        if self.batches is None:
            Ks = {a.shape[0] for a in arrays if a.ndim == 2}
            if len(Ks) != 1:
                raise SimulationError("give batches=K, or d0/d1 of shape (K, T+1) with one K")
            K = Ks.pop()
        else:
            K = _count("batches", self.batches, 1)
        arrays = [np.broadcast_to(a, (K, a.shape[-1])) if a.ndim == 1 else a for a in arrays]
        if arrays[0].shape != arrays[1].shape or arrays[0].shape[0] != K:
            raise SimulationError(
                f"d0 and d1 must both have shape ({K}, T+1), "
                f"got {arrays[0].shape} and {arrays[1].shape}"
            )
        object.__setattr__(self, "d0", frozen(arrays[0]))
        object.__setattr__(self, "d1", frozen(arrays[1]))
        object.__setattr__(self, "batches", K)

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.d0.shape[1] - 1

    @classmethod
    def zeros(cls, batches: int, T: int) -> Disturbances:
        """No disturbance.

        Parameters
        ----------
        batches : int
            Number of batches ``K >= 1``.
        T : int
            Last sample index, ``>= 1``.

        Returns
        -------
        Disturbances
            Zeros of shape ``(batches, T + 1)``.
        """
        z = np.zeros(_count("T", T, 1) + 1)
        return cls(z, z, batches)

    @classmethod
    def draw(cls, d0: SignalSpec, d1: SignalSpec, batches: int, T: int, seed: int) -> Disturbances:
        """Realize two signal specifications with a seeded generator.

        ``d0`` and ``d1`` draw from independent streams spawned from ``seed``, so the
        noise of one does not change when the other's amplitude does; the same seed
        gives the same numbers.

        Parameters
        ----------
        d0, d1 : SignalSpec
            Outer and inner disturbances.
        batches, T : int
            Number of batches and last sample index.
        seed : int
            Seed (``>= 0``) of the generators: required, so that every run can be
            repeated.

        Returns
        -------
        Disturbances
            Arrays of shape ``(batches, T + 1)``.
        """
        for name, spec in (("d0", d0), ("d1", d1)):
            if not isinstance(spec, SignalSpec):
                raise SimulationError(f"{name} must be a SignalSpec, got {type(spec).__name__}")
        batches, T = _count("batches", batches, 1), _count("T", T, 1)
        streams = np.random.SeedSequence(_count("seed", seed, 0)).spawn(2)
        out = []
        for name, spec, stream in (("d0", d0, streams[0]), ("d1", d1, streams[1])):
            try:
                out.append(spec.realize(batches, T, np.random.default_rng(stream)))
            except SimulationError as exc:
                raise SimulationError(f"{name}: {exc}") from None
        return cls(out[0], out[1], batches)


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Signals of ``K`` closed-loop batches, each ``(K, T + 1)`` (batch x time).

    Row ``j`` is batch ``k = j + 1``. When a run diverged, ``diverged_at`` holds
    ``(k, t)`` of the first sample beyond :data:`DIVERGENCE_LIMIT`, later samples are
    NaN and the SAE of the unfinished batches is ``inf``.

    Attributes
    ----------
    label : str
        Which controller produced it.
    reference : numpy.ndarray
        ``y_r(0..T)``.
    y0, y1, u : numpy.ndarray
        Outer output, intermediate variable, input.
    d0, d1 : numpy.ndarray
        The disturbances the run used.
    diverged_at : tuple of int or None
        ``(k, t)`` where the run was stopped, if it was.
    error, sae, rmse, iae : numpy.ndarray
        ``y_r - y0`` and the per-batch indices (50).
    """

    label: str
    reference: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    u: np.ndarray
    d0: np.ndarray
    d1: np.ndarray
    diverged_at: tuple[int, int] | None = None
    error: np.ndarray = field(init=False)
    sae: np.ndarray = field(init=False)
    rmse: np.ndarray = field(init=False)
    iae: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        arrays = {
            name: to_float_array(name, getattr(self, name), SimulationError)
            for name in ("reference", "y0", "y1", "u", "d0", "d1")
        }
        shape = arrays["y0"].shape
        if len(shape) != 2:
            raise SimulationError(f"y0 must have shape (K, T+1), got {shape}")
        for name in ("y1", "u", "d0", "d1"):
            if arrays[name].shape != shape:
                raise SimulationError(f"{name} has shape {arrays[name].shape}, expected {shape}")
        if arrays["reference"].shape != shape[-1:]:
            raise SimulationError(
                f"reference has shape {arrays['reference'].shape}, expected {shape[-1:]}"
            )
        for name, arr in arrays.items():
            object.__setattr__(self, name, frozen(arr))
        error = self.reference - self.y0
        values = {"error": error, "sae": sae(error), "rmse": rmse(error), "iae": iae(error)}
        for name, value in values.items():
            value = np.where(np.isnan(value), np.inf, value) if name != "error" else value
            object.__setattr__(self, name, frozen(value))

    @property
    def batches(self) -> int:
        """Number of batches ``K``."""
        return self.y0.shape[-2]

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.y0.shape[-1] - 1


def simulate(
    controller: BatchController,
    plant: BatchPlant,
    disturbances: Disturbances,
    *,
    label: str = "",
    progress: bool = False,
) -> SimulationResult:
    """Run ``K`` batches of a controller against a true process.

    Parameters
    ----------
    controller : BatchController
        A fresh (or resumed) step-by-step controller; it is advanced in place.
    plant : BatchPlant
        The true process, e.g. :class:`CascadePlant`.
    disturbances : Disturbances
        ``d0[k, t]``, ``d1[k, t]``; their shape sets ``K`` and must match ``T``.
    label : str, optional
        Stored in the result.
    progress : bool, optional
        Show a progress bar over batches.

    Returns
    -------
    SimulationResult
        Every signal of every batch.
    """
    if not isinstance(controller, BatchController):
        raise SimulationError(
            f"controller must be a BatchController, got {type(controller).__name__}"
        )
    if not isinstance(plant, BatchPlant):
        raise SimulationError(
            "plant must have start_batch(), measure(d0) and apply(u, d1), "
            f"got {type(plant).__name__}"
        )
    if not isinstance(disturbances, Disturbances):
        raise SimulationError(
            f"disturbances must be Disturbances, got {type(disturbances).__name__}"
        )
    T = controller.T
    if disturbances.T != T:
        raise SimulationError(
            f"disturbances cover t = 0..{disturbances.T}, the reference t = 0..{T}"
        )
    K = disturbances.batches
    out = {name: np.full((K, T + 1), np.nan) for name in ("y0", "y1", "u")}
    diverged = None
    for j in tqdm(range(K), disable=not progress, desc=label or "batches", unit="batch"):
        diverged = _run_batch(controller, plant, disturbances, j, out)
        if diverged is not None:
            break
    return SimulationResult(
        label=label,
        reference=controller.reference,
        y0=out["y0"],
        y1=out["y1"],
        u=out["u"],
        d0=disturbances.d0,
        d1=disturbances.d1,
        diverged_at=diverged,
    )


def _run_batch(
    controller: BatchController,
    plant: BatchPlant,
    dist: Disturbances,
    j: int,
    out: dict[str, np.ndarray],
) -> tuple[int, int] | None:
    """One batch in the causal order of method.md; ``(k, t)`` if it diverged."""
    controller.start_batch()
    plant.start_batch()
    y0s, y1s, us = out["y0"][j], out["y1"][j], out["u"][j]
    d0, d1 = dist.d0[j], dist.d1[j]
    for t in range(controller.T + 1):
        y0 = float(plant.measure(float(d0[t])))  # 1. y0(t, k) is measured
        if not abs(y0) < DIVERGENCE_LIMIT:
            return controller.k, t
        u = controller.step(y0)  # 2. u(t, k) from the law
        y1 = float(plant.apply(u, float(d1[t])))  # 3. u applied, y1(t, k) follows
        y0s[t], us[t], y1s[t] = y0, u, y1
        if not (abs(u) < DIVERGENCE_LIMIT and abs(y1) < DIVERGENCE_LIMIT):
            return controller.k, t
        controller.observe_inner(y1)
    controller.end_batch()
    return None


@dataclass(frozen=True, eq=False)
class EnsembleResult:
    """``E`` runs of one design, stacked on a leading ensemble axis.

    Attributes
    ----------
    runs : tuple of SimulationResult
        One per member.
    y0, y1, u, error : numpy.ndarray
        Shape ``(E, K, T + 1)``.
    sae : numpy.ndarray
        Shape ``(E, K)``.
    """

    runs: tuple[SimulationResult, ...]

    def __len__(self) -> int:
        return len(self.runs)

    def __getitem__(self, i: int) -> SimulationResult:
        return self.runs[i]

    def _stack(self, name: str) -> np.ndarray:
        return frozen(np.stack([getattr(r, name) for r in self.runs]))

    @property
    def y0(self) -> np.ndarray:
        """Outer outputs, ``(E, K, T + 1)``."""
        return self._stack("y0")

    @property
    def y1(self) -> np.ndarray:
        """Intermediate variables, ``(E, K, T + 1)``."""
        return self._stack("y1")

    @property
    def u(self) -> np.ndarray:
        """Inputs, ``(E, K, T + 1)``."""
        return self._stack("u")

    @property
    def error(self) -> np.ndarray:
        """Tracking errors, ``(E, K, T + 1)``."""
        return self._stack("error")

    @property
    def sae(self) -> np.ndarray:
        """SAE (50) of every member and batch, ``(E, K)``."""
        return self._stack("sae")


def simulate_ensemble(
    make_controller: Callable[[], BatchController],
    plants: BatchPlant | Sequence[BatchPlant],
    disturbances: Disturbances | Sequence[Disturbances],
    *,
    label: str = "",
    progress: bool = False,
) -> EnsembleResult:
    """Run ``E`` closed loops of one design: different noise, different plants, or both.

    Parameters
    ----------
    make_controller : callable
        Returns a fresh controller for each member.
    plants : BatchPlant or sequence of BatchPlant
        One plant for all members, or one per member.
    disturbances : Disturbances or sequence of Disturbances
        One realization for all members, or one per member.
    label : str, optional
        Stored in every result.
    progress : bool, optional
        Show a progress bar over members.

    Returns
    -------
    EnsembleResult
        The runs, with a leading ensemble axis.
    """
    if not callable(make_controller):
        raise SimulationError(
            f"make_controller must be a callable returning a fresh controller, "
            f"got {type(make_controller).__name__}"
        )
    plant_list = _members("plants", plants, BatchPlant)
    dist_list = _members("disturbances", disturbances, Disturbances)
    E = max(len(plant_list), len(dist_list))
    for name, items in (("plants", plant_list), ("disturbances", dist_list)):
        if len(items) not in (1, E):
            raise SimulationError(f"{name} must have 1 or {E} members, got {len(items)}")
    runs = []
    for e in tqdm(range(E), disable=not progress, desc=label or "ensemble", unit="run"):
        plant = plant_list[e if len(plant_list) > 1 else 0]
        dist = dist_list[e if len(dist_list) > 1 else 0]
        runs.append(simulate(make_controller(), plant, dist, label=label))
    shapes = {r.y0.shape for r in runs}
    if len(shapes) != 1:
        raise SimulationError(f"ensemble members must share K and T, got shapes {sorted(shapes)}")
    return EnsembleResult(tuple(runs))


def _members(name: str, value: Any, kind: type) -> list[Any]:
    if isinstance(value, kind):
        return [value]
    try:
        items = list(value)
    except TypeError:
        items = []
    if not items or not all(isinstance(v, kind) for v in items):
        raise SimulationError(f"{name} must be a {kind.__name__} or a non-empty sequence of them")
    return items
