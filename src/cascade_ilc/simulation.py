"""Closed-loop batch simulation: a controller against a true process, batch after batch.

The true process is any object with the step interface of :class:`BatchPlant`; a
:class:`CascadePlant` simulates a CARMA cascade of any orders, which may differ from
the design model. Disturbances are equation errors, ``A0 y0 = B0 y1 + d0`` and
``A1 y1 = B1 u + d1`` (docs/conventions.md, "Disturbances"), given per batch and sample.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._arrays import check_size, finite_number, frozen, real_number, to_float_array
from ._progress import Progress
from .controllers import BatchController, as_reference
from .exceptions import SimulationError
from .faults import BatchAborted
from .metrics import iae, rmse, sae
from .models import Cascade

__all__ = [
    "BatchPlant",
    "CascadePlant",
    "Disturbances",
    "EnsembleResult",
    "FaultyPlant",
    "SaturatingPlant",
    "SignalSpec",
    "SimulationResult",
    "simulate",
    "simulate_ensemble",
]

#: Magnitude beyond which a run is declared divergent and stopped (before overflow).
DIVERGENCE_LIMIT = 1e100


@runtime_checkable
class BatchPlant(Protocol):
    """Step interface of a true process of ``S`` stages, in the causal order of docs/conventions.md.

    Per batch the simulator calls ``start_batch()`` once, then for ``t = 0..T``:
    ``y = measure(d)`` (the outputs ``y_0..y_{S-2}``, which depend on their inputs up
    to ``t - 1`` only), then ``y_inner = apply(u, d)`` (the innermost output after
    ``u(t)`` is applied). ``d`` holds the disturbances of that sample, one per stage; a
    plant may use them as equation errors or ignore them. Any nonlinear plant with
    ``stages`` and these three methods can be simulated.

    A plant whose actuator may change the input (limits, a rate limit) also has an
    attribute ``applied_input``: the ``u`` it really applied at the last
    :meth:`apply`. :func:`simulate` reports it to the controller
    (:meth:`~cascade_ilc.controllers.BatchController.report_applied`).
    """

    stages: int

    def start_batch(self) -> None:
        """Return to rest: every signal is 0 for ``t < 0``."""

    def measure(self, d: np.ndarray) -> Any:
        """Advance the outer stages to the new sample and return their outputs.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances ``d_0..d_{S-1}`` of this sample (equation errors for a CARMA
            plant); a plant may ignore them.

        Returns
        -------
        float or sequence of float
            ``y0(t, k)`` for two stages; ``y_0(t)..y_{S-2}(t)`` for ``S`` stages.
        """

    def apply(self, u: float, d: np.ndarray) -> float:
        """Apply ``u(t)`` to the innermost stage and return its output.

        Parameters
        ----------
        u : float
            Input ``u(t, k)`` computed by the controller.
        d : numpy.ndarray
            Disturbances of this sample, as given to :meth:`measure`.

        Returns
        -------
        float
            ``y_{S-1}(t, k)`` (``y1`` of a two-stage cascade) once ``u(t, k)`` is
            applied.
        """


class CascadePlant:
    """A CARMA cascade as a true process, (1)-(2): ``A_i y_i = B_i y_{i+1} + d_i``.

    The innermost stage is driven by ``u``. Any number of stages and any orders (they
    may differ from the design model).

    Parameters
    ----------
    cascade : Cascade
        The true process.
    """

    def __init__(self, cascade: Cascade):
        if not isinstance(cascade, Cascade):
            raise SimulationError(f"cascade must be a Cascade, got {type(cascade).__name__}")
        self.cascade = cascade
        self.stages = len(cascade.stages)
        # per stage: y_i(t-1), ..., y_i(t-n_i) and its input x_i(t), ..., x_i(t-m_i)
        self._y = [np.zeros(st.n) for st in cascade.stages]
        self._x = [np.zeros(st.m + 1) for st in cascade.stages]
        self._checked: tuple[Any, list[float]] = (None, [])

    @staticmethod
    def _push(buf: np.ndarray, value: float) -> None:
        if buf.size:
            buf[1:] = buf[:-1]
            buf[0] = value

    def start_batch(self) -> None:
        """Return to rest."""
        for buf in (*self._y, *self._x):
            buf[:] = 0.0

    def _advance(self, i: int, x: float, d: float) -> float:
        self._push(self._x[i], x)
        y = self.cascade.stages[i]._output(self._y[i], self._x[i], d)  # may overflow to inf
        self._push(self._y[i], y)
        return y

    def _disturbance(self, d: Any, *, again: bool = False) -> list[float]:
        """``d`` as ``S`` finite numbers; ``again``: apply() given what measure() checked."""
        if again and d is self._checked[0]:
            return self._checked[1]
        arr = to_float_array("d", d, SimulationError, "a sequence of numbers, one per stage")
        if arr.shape != (self.stages,):
            raise SimulationError(
                f"d must hold one disturbance per stage ({self.stages}), got {d!r}"
            )
        values = arr.tolist()
        if not all(map(math.isfinite, values)):
            raise SimulationError(f"d must be finite, got {values}")
        self._checked = (d, values)
        return values

    def measure(self, d: np.ndarray) -> float | list[float]:
        """Outputs of the strictly proper stages at ``t``, from (1).

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances ``d_i(t, k)`` of this sample, one per stage (equation errors).

        Returns
        -------
        float or list of float
            ``y_i(t) = -sum_j a_{i,j} y_i(t-j) + sum_{j>=1} b_{i,j} y_{i+1}(t-j) + d_i(t)``
            for ``i = 0..S-2``, innermost first computed (a float for two stages).
        """
        S = self.stages
        d = self._disturbance(d)
        ys = [0.0] * (S - 1)
        for i in range(S - 2, -1, -1):
            # slot for y_{i+1}(t): b_{i,0} = 0, so it is filled (for the record) later
            x_now = ys[i + 1] if i + 1 < S - 1 else 0.0
            ys[i] = self._advance(i, x_now, d[i])
        return ys[0] if S == 2 else ys

    def apply(self, u: float, d: np.ndarray) -> float:
        """Innermost output ``y_{S-1}(t)`` from (2) once ``u(t)`` is applied.

        Parameters
        ----------
        u : float
            Input ``u(t, k)``.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors); the innermost's is used.

        Returns
        -------
        float
            ``y(t) = -sum_j a_j y(t-j) + sum_j b_j u(t-j) + d(t)``, (2).
        """
        S = self.stages
        u = finite_number("u", u, SimulationError)
        y = self._advance(S - 1, u, self._disturbance(d, again=True)[S - 1])
        self._x[S - 2][0] = y
        return y


def _limit(name: str, value: Any) -> float:
    x = to_float_array(name, value, SimulationError, "a number")
    if x.ndim != 0 or np.isnan(x):
        raise SimulationError(f"{name} must be a number (±inf for none), got {value!r}")
    return float(x)


class SaturatingPlant:
    """An actuator with limits the controller may not know, in front of a plant.

    ``apply(u)`` applies ``clip(u(t), u(t-1) - rate, u(t-1) + rate)`` clipped to
    ``[lower, upper]`` (``u(-1) = 0``: a batch starts from rest), and keeps it in
    :attr:`applied_input`, which :func:`simulate` reports to the controller.

    Parameters
    ----------
    plant : BatchPlant
        The process behind the actuator.
    lower, upper : float, optional
        Limits of the applied input (``-inf`` / ``inf``: none).
    rate : float, optional
        Largest ``|u(t) - u(t-1)|`` the actuator can follow, ``> 0`` (``inf``: none).
    """

    def __init__(
        self, plant: BatchPlant, lower: float = -np.inf, upper: float = np.inf, rate=np.inf
    ):
        if not isinstance(plant, BatchPlant):
            raise SimulationError(f"plant must be a BatchPlant, got {type(plant).__name__}")
        self.plant = plant
        self.lower, self.upper = _limit("lower", lower), _limit("upper", upper)
        self.rate = _limit("rate", rate)
        if not self.lower < self.upper or not self.rate > 0:
            raise SimulationError(
                f"need lower < upper and rate > 0, got lower = {lower}, upper = {upper}, "
                f"rate = {rate}"
            )
        self.applied_input: float | None = None
        self._last = 0.0

    @property
    def stages(self) -> int:
        """Number of stages of the plant."""
        return self.plant.stages

    def start_batch(self) -> None:
        """Return to rest (the actuator too)."""
        self.plant.start_batch()
        self._last = 0.0
        self.applied_input = None

    def measure(self, d: np.ndarray) -> Any:
        """The plant's outer outputs, unchanged.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float or sequence of float
            As the plant's :meth:`BatchPlant.measure`.
        """
        return self.plant.measure(d)

    def apply(self, u: float, d: np.ndarray) -> float:
        """Clip ``u`` as the actuator does, apply it, return the innermost output.

        Parameters
        ----------
        u : float
            Input asked for by the controller.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float
            The plant's innermost output for the applied input.
        """
        ua = min(max(u, self._last - self.rate), self._last + self.rate)
        ua = min(max(ua, self.lower), self.upper)
        self._last = self.applied_input = float(ua)
        return self.plant.apply(self.applied_input, d)


class FaultyPlant:
    """A plant whose sensors fail at given samples: to test fault policies.

    Parameters
    ----------
    plant : BatchPlant
        The process; its state is not touched by a glitch.
    glitches : mapping of (int, int, int) to float
        ``{(cycle, t, i): value}``: in the ``cycle``-th batch run on this plant
        (counted from 0 by :meth:`start_batch`), the measured ``y_i(t)`` reads
        ``value`` (NaN, an infinity, an outlier) instead of the plant's output.
    """

    def __init__(self, plant: BatchPlant, glitches: Mapping[tuple[int, int, int], float]):
        if not isinstance(plant, BatchPlant):
            raise SimulationError(f"plant must be a BatchPlant, got {type(plant).__name__}")
        if not isinstance(glitches, Mapping):
            raise SimulationError(
                f"glitches must map (cycle, t, stage) to a value, got {type(glitches).__name__}"
            )
        S = _plant_stages(plant)
        table = {}
        for key, value in glitches.items():
            ok = isinstance(key, tuple) and len(key) == 3
            ok = ok and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in key)
            if not ok or key[2] >= S:
                raise SimulationError(
                    f"glitches keys must be (cycle, t, stage) with integers >= 0 and stage < "
                    f"{S}, got {key!r}"
                )
            table[key] = float(to_float_array(f"glitches[{key}]", value, SimulationError))
        self.plant = plant
        self.glitches = table
        self._cycle = -1
        self._t = -1

    @property
    def stages(self) -> int:
        """Number of stages of the plant."""
        return self.plant.stages

    @property
    def applied_input(self) -> float | None:
        """The wrapped plant's applied input, if it reports one."""
        return getattr(self.plant, "applied_input", None)

    def start_batch(self) -> None:
        """Return to rest; the next batch is the next cycle."""
        self.plant.start_batch()
        self._cycle += 1
        self._t = -1

    def measure(self, d: np.ndarray) -> Any:
        """The plant's outer outputs, with this sample's glitches.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float or list of float
            As the plant's, some replaced.
        """
        self._t += 1
        ys = self.plant.measure(d)
        out = [float(v) for v in np.atleast_1d(np.asarray(ys, dtype=float))]
        for i in range(len(out)):
            out[i] = self.glitches.get((self._cycle, self._t, i), out[i])
        return out[0] if self.stages == 2 else out

    def apply(self, u: float, d: np.ndarray) -> float:
        """Apply ``u``; the innermost output, with this sample's glitch.

        Parameters
        ----------
        u : float
            Input.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float
            As the plant's, or the glitch.
        """
        y = self.plant.apply(u, d)
        return self.glitches.get((self._cycle, self._t, self.stages - 1), y)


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
        if isinstance(self.sinusoids, str | bytes) or not isinstance(self.sinusoids, Sequence):
            raise SimulationError(f"sinusoids must be {triples}, got {self.sinusoids!r}")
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
        if not isinstance(self.noise_kind, str) or self.noise_kind not in ("uniform", "gaussian"):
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
        T = _count("T", T, 1)
        check_size("a disturbance", [("T + 1", T + 1)], SimulationError)
        t = np.arange(T + 1, dtype=float)
        d = np.full(T + 1, self.offset)
        with np.errstate(over="ignore", invalid="ignore"):
            for amp, freq, phase in self.sinusoids:
                d += amp * np.sin(freq * t + phase)
        if not np.all(np.isfinite(d)):
            raise SimulationError(
                f"the offset and sinusoids {self.sinusoids} overflow: their sum is not finite"
            )
        return d

    def realize(self, batches: int, T: int, rng: np.random.Generator, first: int = 0) -> np.ndarray:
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
        first : int, optional
            Index of the first batch drawn: the rows of a per-batch ``values`` table
            start there. Drawing a campaign in consecutive blocks from one generator
            gives the same numbers as drawing it at once.

        Returns
        -------
        numpy.ndarray
            Shape ``(batches, T + 1)``.
        """
        batches, T = _count("batches", batches, 1), _count("T", T, 1)
        first = _count("first", first, 0)
        if not isinstance(rng, np.random.Generator):
            raise SimulationError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        check_size("a disturbance", [("batches", batches), ("T + 1", T + 1)], SimulationError)
        base = self.repeatable(T)
        if self.noise_kind == "uniform":
            n = rng.uniform(-1.0, 1.0, size=(batches, T + 1))
        else:
            n = rng.standard_normal(size=(batches, T + 1))
        with np.errstate(over="ignore", invalid="ignore"):
            d = base[None, :] + self.noise * n
        if self.values is not None:
            table = self.values
            end = first + batches
            rows = table.shape[0] if table.ndim == 2 else end
            if table.shape[-1] != T + 1 or rows < end:
                raise SimulationError(
                    f"values has shape {table.shape}: expected ({T + 1},) or (K, {T + 1}) with "
                    f"K >= {end} batches"
                )
            with np.errstate(over="ignore", invalid="ignore"):
                d += table[first:end] if table.ndim == 2 else table[None, :]
        if not np.all(np.isfinite(d)):
            raise SimulationError(
                "the disturbance overflows: offset, sinusoids, noise and values are too "
                "large to add up"
            )
        return d


def _count(name: str, value: Any, minimum: int) -> int:
    """An integer argument ``>= minimum``, or a SimulationError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise SimulationError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class Disturbances:
    """Disturbances ``d[i, k, t]`` (equation errors) of every stage, batch and sample.

    Parameters
    ----------
    d : sequence of array_like
        One entry per stage, outermost first (``d0``, ``d1``, ...): shape ``(K, T + 1)``,
        or ``(T + 1,)`` for a disturbance repeated in every batch (broadcast to
        ``batches``); ``T >= 1``. Stored as one read-only array ``(S, K, T + 1)``.
    batches : int, optional
        ``K``; needed only when every entry is one-dimensional.
    """

    d: np.ndarray
    batches: int | None = None

    def __post_init__(self) -> None:
        try:
            entries = list(self.d)
        except TypeError:
            entries = []
        if len(entries) < 2:
            raise SimulationError(
                "d must hold one disturbance per stage (at least 2: d0, d1), "
                f"got {type(self.d).__name__}"
            )
        arrays = []
        for i, entry in enumerate(entries):
            name = f"d{i}"
            arr = to_float_array(name, entry, SimulationError)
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
                raise SimulationError(
                    "give batches=K, or disturbances of shape (K, T+1) with one K"
                )
            K = Ks.pop()
        else:
            K = _count("batches", self.batches, 1)
        width = arrays[0].shape[-1]
        check_size(
            "the disturbances",
            [("stages", len(arrays)), ("batches", K), ("T + 1", width)],
            SimulationError,
        )
        arrays = [np.broadcast_to(a, (K, a.shape[-1])) if a.ndim == 1 else a for a in arrays]
        shapes = [a.shape for a in arrays]
        if len(set(shapes)) != 1 or shapes[0][0] != K:
            raise SimulationError(
                f"every stage's disturbance must have shape ({K}, T+1), got {shapes}"
            )
        object.__setattr__(self, "d", frozen(np.stack(arrays)))
        object.__setattr__(self, "batches", K)

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.d.shape[2] - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.d.shape[0]

    @property
    def d0(self) -> np.ndarray:
        """Outermost stage's disturbance, ``(K, T + 1)``."""
        return self.d[0]

    @property
    def d1(self) -> np.ndarray:
        """Stage 1's disturbance (the inner stage of two; for S >= 3 the second)."""
        return self.d[1]

    @classmethod
    def zeros(cls, batches: int, T: int, stages: int = 2) -> Disturbances:
        """No disturbance.

        Parameters
        ----------
        batches : int
            Number of batches ``K >= 1``.
        T : int
            Last sample index, ``>= 1``.
        stages : int, optional
            Number of stages ``S >= 2``.

        Returns
        -------
        Disturbances
            Zeros of shape ``(stages, batches, T + 1)``.
        """
        T, S = _count("T", T, 1), _count("stages", stages, 2)
        K = _count("batches", batches, 1)
        check_size(
            "the disturbances", [("stages", S), ("batches", K), ("T + 1", T + 1)], SimulationError
        )
        return cls([np.zeros(T + 1)] * S, K)

    @classmethod
    def draw(cls, specs: Sequence[SignalSpec], batches: int, T: int, seed: int) -> Disturbances:
        """Realize one signal specification per stage with a seeded generator.

        Each stage draws from its own stream spawned from ``seed``, so the noise of one
        does not change when another's amplitude does (or when stages are added); the
        same seed gives the same numbers.

        Parameters
        ----------
        specs : sequence of SignalSpec
            ``d0``, ``d1``, ...: one per stage, outermost first.
        batches, T : int
            Number of batches and last sample index.
        seed : int
            Seed (``>= 0``) of the generators: required, so that every run can be
            repeated.

        Returns
        -------
        Disturbances
            Arrays of shape ``(S, batches, T + 1)``.
        """
        specs = list(specs) if isinstance(specs, Sequence) else []
        if len(specs) < 2:
            raise SimulationError("specs must be a sequence of SignalSpec, one per stage (>= 2)")
        for i, spec in enumerate(specs):
            if not isinstance(spec, SignalSpec):
                raise SimulationError(f"d{i} must be a SignalSpec, got {type(spec).__name__}")
        batches, T = _count("batches", batches, 1), _count("T", T, 1)
        streams = np.random.SeedSequence(_count("seed", seed, 0)).spawn(len(specs))
        out = []
        for i, (spec, stream) in enumerate(zip(specs, streams, strict=True)):
            try:
                out.append(spec.realize(batches, T, np.random.default_rng(stream)))
            except SimulationError as exc:
                raise SimulationError(f"d{i}: {exc}") from None
        return cls(out, batches)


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
    the library's own) are kept as they are; others are copied.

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
        ``y_r - y0`` and the IAE of the kept batches.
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
    error: np.ndarray = field(init=False)
    iae: np.ndarray = field(init=False)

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
        error = self.reference - self.y[0]
        error.setflags(write=False)  # computed here: nobody else holds it
        object.__setattr__(self, "error", error)
        names = ("iae",) if self.sae is not None else ("sae", "rmse", "iae")
        values = batch_indices(self.reference, self.y, self.u, self.aborted, names)
        object.__setattr__(self, "iae", _read_only(values["iae"]))
        self._per_batch(shape[0], values)

    def _per_batch(self, rows: int, values: dict[str, np.ndarray]) -> None:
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
            per = {"sae": values["sae"], "rmse": values["rmse"]}
        else:
            per = {name: _taken(name, getattr(self, name)) for name in ("sae", "rmse")}
            K = per["sae"].shape[0] if per["sae"].ndim == 1 else -1
            for name, arr in per.items():
                if arr.shape != (K,):
                    raise SimulationError(f"{name} must have shape (K,), got {arr.shape}")
        K = per["sae"].size
        if rows and (np.any(np.diff(kept) <= 0) or kept[0] < 1 or kept[-1] > K):
            raise SimulationError(f"kept must be increasing batch numbers in 1..{K}, got {kept!r}")
        object.__setattr__(self, "kept", _read_only(kept.astype(np.int64)))
        for name, arr in per.items():
            object.__setattr__(self, name, _read_only(arr))

    def _flags(self, shape: tuple[int, ...]) -> None:
        """Check ``replaced``, ``aborted`` and ``constraint_status``; default them."""
        specs = {
            "replaced": (shape, bool),
            "aborted": (shape[1:2], bool),
            "constraint_status": (shape[1:], np.int8),
        }
        for name, (want, dtype) in specs.items():
            value = getattr(self, name)
            arr = np.zeros(want, dtype=dtype) if value is None else np.asarray(value)
            kind = "b" if dtype is bool else "iu"
            if arr.shape != want or arr.dtype.kind not in kind:
                raise SimulationError(
                    f"{name} must be an array of {np.dtype(dtype).name} of shape {want}, got "
                    f"{arr.dtype} of shape {arr.shape}"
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


def simulate(
    controller: BatchController,
    plant: BatchPlant | Cascade,
    disturbances: Any,
    *,
    keep: str | int = "all",
    label: str = "",
    progress: bool = False,
    feedback_applied: bool = True,
    aborts: Mapping[int, int] | None = None,
    learn_aborted: bool = False,
    supervisor: Any = None,
    engine: str = "auto",
) -> SimulationResult:
    """Run ``K`` batches of a controller against a true process.

    One entry point whatever runs the loop: when the controller is exactly an
    :class:`~cascade_ilc.controllers.IntegratedController` or a
    :class:`~cascade_ilc.controllers.BaselineController` and the plant a
    :class:`~cascade_ilc.models.Cascade` or a plain :class:`CascadePlant`, the batches
    run through the compiled engine (:mod:`cascade_ilc.engine`; with constraints, a
    fault policy, ``aborts`` or a supervisor one batch at a time, a batch the controller
    handles differently, e.g. a screened measurement or a bound the closed-form move
    breaks, being run again step by step);
    otherwise, or with ``engine="python"``, step by step through the controller's own
    :meth:`~cascade_ilc.controllers.BatchController.step`. Both give the same numbers
    to rounding and leave the controller in the same state: advanced in place, its
    memory the last learned batch (after the design's learning filter), ``k`` the next
    batch.

    Parameters
    ----------
    controller : BatchController
        A fresh (or resumed) step-by-step controller; it is advanced in place.
    plant : BatchPlant or Cascade
        The true process, e.g. :class:`CascadePlant` (a :class:`~cascade_ilc.models.
        Cascade` is run as one).
    disturbances : Disturbances or DisturbanceDraw
        ``d[i, k, t]``; their shape sets ``K`` and must match ``T``. A
        :class:`~cascade_ilc.engine.DisturbanceDraw` (one seed) is drawn batch by
        batch, the numbers of :meth:`Disturbances.draw`.
    keep : {"all", "sae"} or int, optional
        Signals to keep: every batch (default), every ``n``-th batch and the last, or
        the last only; the SAE and RMSE of every batch are always kept.
    label : str, optional
        Stored in the result.
    progress : bool, optional
        Show a progress bar over batches.
    feedback_applied : bool, optional
        Report the plant's ``applied_input`` (a :class:`SaturatingPlant`) to the
        controller after every sample (default ``True``); ``False`` runs a naive
        controller that learns from the input it asked for.
    aborts : mapping of int to int, optional
        ``{j: t}``: stop the ``j``-th batch run (0-based) at sample ``t`` (before
        ``y(t)`` is measured; ``0 <= t <= T``), as an operator aborting a cycle.
    learn_aborted : bool, optional
        Whether the batches stopped by ``aborts`` are learned from (default
        ``False``; see :meth:`~cascade_ilc.controllers.BatchController.abort_batch`).
    supervisor : Supervisor, optional
        Judges every complete batch and acts on the controller's memory
        (:mod:`cascade_ilc.supervisor`); a ``stop`` ends the run (later batches NaN).
        Its actions are in the result's ``supervisor_actions``.
    engine : {"auto", "compiled", "python"}, optional
        ``"auto"`` runs the compiled engine where it applies (warning once and running
        step by step when numba is missing); ``"compiled"`` insists on it (an error
        where it does not apply); ``"python"`` always runs step by step (the
        reference).

    Returns
    -------
    SimulationResult
        Every signal of the kept batches, as the controller stored it (replaced
        measurements, applied inputs when reported), and the indices of every batch.
    """
    from .engine import _driver as _engine  # the engine imports this module

    if not isinstance(controller, BatchController):
        raise SimulationError(
            f"controller must be a BatchController, got {type(controller).__name__}"
        )
    _label_progress(label, progress)
    if not isinstance(plant, BatchPlant | Cascade):
        raise SimulationError(
            "plant must have stages, start_batch(), measure(d) and apply(u, d), "
            f"got {type(plant).__name__}"
        )
    T = controller.T
    source = _one_source(disturbances, T)
    S = len(plant.stages) if isinstance(plant, Cascade) else _plant_stages(plant)
    for name, count in (("controller", controller.stages), ("disturbances", source.stages)):
        if count != S:
            raise SimulationError(f"the plant has {S} stages, the {name} {count}")
    K = source.batches
    kept = _engine.kept_batches(keep, K)
    stops = _aborts(aborts, K, T)
    for name, flag in (("feedback_applied", feedback_applied), ("learn_aborted", learn_aborted)):
        if not isinstance(flag, bool):
            raise SimulationError(f"{name} must be True or False, got {flag!r}")
    compiled = _engine.resolve(engine, _engine.compiles(controller, plant))
    whole = controller.faults is None and controller.constraints is None
    if compiled and whole and not stops and supervisor is None:
        with Progress(K, label or "simulate", enabled=progress) as bar:
            out = _engine.run_controller(controller, plant, source, kept, feedback_applied)
            bar.update(K)
        return SimulationResult(
            label=label,
            reference=controller.reference,
            y=out.y,
            u=out.u,
            d=out.d,
            diverged_at=out.diverged_at,
            kept=kept,
            sae=out.sae,
            rmse=out.rmse,
        )
    runner = _engine.batch_runner(
        controller, plant, feedback_applied, learn_aborted, batches=K, engine=engine
    )
    record = _Record(controller, source, kept)
    with Progress(K, label or "simulate", enabled=progress) as bar:
        record.run(runner, stops, supervisor, bar)
    return record.result(label, supervisor)


def _one_source(disturbances: Any, T: int) -> Any:
    """One run's disturbances (Disturbances or a one-seed DisturbanceDraw), checked."""
    from .engine._disturbances import DisturbanceDraw, disturbance_source

    if not isinstance(disturbances, Disturbances | DisturbanceDraw):
        raise SimulationError(
            "disturbances must be Disturbances or a DisturbanceDraw, got "
            f"{type(disturbances).__name__}"
        )
    source = disturbance_source(disturbances, T)
    if source.members != 1:
        raise SimulationError(
            f"disturbances must describe one run, got {source.members} members "
            "(use simulate_ensemble)"
        )
    return source


class _Record:
    """The batches of one run, one at a time: kept signals, indices of every batch."""

    def __init__(self, controller: BatchController, source: Any, kept: np.ndarray):
        self.ctrl, self.source, self.kept = controller, source, kept
        S, T, K = controller.stages, controller.T, source.batches
        n = kept.size
        self.slots = np.full(K, -1, dtype=np.int64)
        self.slots[kept - 1] = np.arange(n)
        self.y = np.full((S, n, T + 1), np.nan)
        self.u = np.full((n, T + 1), np.nan)
        whole = source.whole()
        self.whole = None if whole is None else whole[0]
        if whole is None:
            self.d = np.empty((S, n, T + 1))
        else:  # the caller's array, no copy when every batch is kept
            self.d = self.whole if n == K else self.whole[:, kept - 1]
        self.replaced = np.zeros((S, n, T + 1), dtype=bool)
        self.status = np.zeros((n, T + 1), dtype=np.int8)
        self.aborted = np.zeros(n, dtype=bool)
        self.sae = np.full(K, np.inf)
        self.rmse = np.full(K, np.inf)
        self.diverged: tuple[int, int] | None = None

    def run(self, runner: Any, stops: dict[int, int], supervisor: Any, bar: Progress) -> None:
        """Every batch through ``runner.batch`` (``simulation._Run`` or the engine's)."""
        ctrl, T = self.ctrl, self.ctrl.T
        reader = None if self.whole is not None else self.source.open(0, 1)
        y, u = np.empty((ctrl.stages, T + 1)), np.empty(T + 1)
        running = True
        for j in range(self.slots.size):
            slot = self.slots[j]
            if reader is None:
                d = self.whole[:, j]
            else:  # drawn: every kept batch's disturbances, even after the run stopped
                d = reader.block(j, j + 1)[0, :, 0]
                if slot >= 0:
                    self.d[:, slot] = d
            if not running:
                if reader is None or not np.any(self.slots[j:] >= 0):
                    break
                continue
            y[:], u[:] = np.nan, np.nan
            self.diverged, aborted = runner.batch(d, y, u, stops.get(j))
            self._add(j, y, u, aborted, *runner.flags())
            bar.update()
            running = self.diverged is None
            if running and supervisor is not None and not aborted:
                act = supervisor.after_batch(ctrl, ctrl.k - 1, float(sae(ctrl.reference - y[0])))
                running = act is None or act.kind != "stop"  # (50) above

    def _add(self, j: int, y: np.ndarray, u: np.ndarray, aborted: bool, replaced, status) -> None:
        flags = np.array([aborted])
        values = batch_indices(self.ctrl.reference, y[:, None], u[None], flags, ("sae", "rmse"))
        self.sae[j], self.rmse[j] = values["sae"][0], values["rmse"][0]
        slot = self.slots[j]
        if slot >= 0:
            self.y[:, slot], self.u[slot] = y, u
            self.replaced[:, slot], self.status[slot] = replaced, status
            self.aborted[slot] = aborted

    def result(self, label: str, supervisor: Any) -> SimulationResult:
        """The run as a :class:`SimulationResult`."""
        return SimulationResult(
            label=label,
            reference=self.ctrl.reference,
            y=self.y,
            u=self.u,
            d=self.d,
            diverged_at=self.diverged,
            replaced=self.replaced,
            aborted=self.aborted,
            constraint_status=self.status,
            supervisor_actions=tuple(supervisor.actions) if supervisor is not None else (),
            kept=self.kept,
            sae=self.sae,
            rmse=self.rmse,
        )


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


def _label_progress(label: Any, progress: Any) -> None:
    if not isinstance(label, str):
        raise SimulationError(f"label must be a string, got {type(label).__name__}")
    if not isinstance(progress, bool):
        raise SimulationError(f"progress must be True or False, got {progress!r}")


def _aborts(aborts: Any, K: int, T: int) -> dict[int, int]:
    if aborts is None:
        return {}
    if not isinstance(aborts, Mapping):
        raise SimulationError(f"aborts must map batch rows to samples, got {aborts!r}")
    out = {}
    for j, t in aborts.items():
        for name, v, top in (("row", j, K - 1), ("sample", t, T)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v <= top:
                raise SimulationError(
                    f"aborts {name} must be an integer in 0..{top}, got {v!r} (in {j!r}: {t!r})"
                )
        out[int(j)] = int(t)
    return out


def _plant_stages(plant: BatchPlant) -> int:
    S = getattr(plant, "stages", None)
    if isinstance(S, bool) or not isinstance(S, int | np.integer) or S < 2:
        raise SimulationError(f"plant.stages must be an integer >= 2, got {S!r}")
    return int(S)


class _Run:
    """Batches of one controller against one plant, in the causal order of docs/conventions.md."""

    def __init__(self, controller: BatchController, plant: BatchPlant, feedback: bool, learn):
        self.ctrl, self.plant = controller, plant
        self.feedback, self.learn = feedback, learn
        # Without a fault policy a non-finite output ends the run as divergent (as it
        # always has); with one, it is the controller's to handle.
        self.screened = controller.faults is not None

    def _diverged(self, outer: np.ndarray) -> bool:
        if self.screened:
            return bool(np.any((np.abs(outer) >= DIVERGENCE_LIMIT) & np.isfinite(outer)))
        return not np.all(np.abs(outer) < DIVERGENCE_LIMIT)

    def _diverged_inner(self, u: float, y: float) -> bool:
        if self.screened and not math.isfinite(y):
            return not abs(u) < DIVERGENCE_LIMIT
        return not (abs(u) < DIVERGENCE_LIMIT and abs(y) < DIVERGENCE_LIMIT)

    def batch(
        self, d: np.ndarray, y: np.ndarray, u: np.ndarray, stop: int | None
    ) -> tuple[tuple[int, int] | None, bool]:
        """One batch; ``((k, t) if it diverged, whether it was aborted)``.

        ``d`` is ``(S, T + 1)``; ``y`` (``(S, T + 1)``) and ``u`` are filled in place.
        """
        ctrl, plant = self.ctrl, self.plant
        ctrl.start_batch()
        plant.start_batch()
        S = y.shape[0]
        for t in range(ctrl.T + 1):
            if t == stop:
                return None, self._aborted(ctrl.abort_batch(learn=self.learn), y, u)
            dt = d[:, t]
            measured = plant.measure(dt)  # 1. y_0..y_{S-2}(t, k) are measured
            outer = np.atleast_1d(to_float_array("plant.measure()", measured, SimulationError))
            if outer.shape != (S - 1,):
                raise SimulationError(
                    f"plant.measure() must return {S - 1} output(s), got {measured!r}"
                )
            y[: S - 1, t] = outer
            if self._diverged(outer):
                return (ctrl.k, t), False
            try:
                u[t] = ctrl.step(outer[0] if S == 2 else outer)  # 2. u(t, k) from the law
                inner = plant.apply(u[t], dt)  # 3. u applied, y_{S-1} follows
                y[S - 1, t] = real_number("plant.apply()", inner, SimulationError, finite=False)
                if self._diverged_inner(u[t], y[S - 1, t]):
                    return (ctrl.k, t), False
                applied = getattr(plant, "applied_input", None) if self.feedback else None
                ctrl.observe_inner(y[S - 1, t], applied_u=applied)
            except BatchAborted as exc:
                return None, self._aborted(exc.samples, y, u)
        rec = ctrl.end_batch()
        y[:], u[:] = rec.y, rec.u  # what the controller stored and learns from
        return None, False

    def flags(self) -> tuple[np.ndarray, np.ndarray]:
        """The replaced samples and constraint status of the last batch."""
        return self.ctrl.replaced, self.ctrl.constraint_status

    def _aborted(self, samples: int, y: np.ndarray, u: np.ndarray) -> bool:
        rec = self.ctrl.current
        y[:, :samples], u[:samples] = rec.y[:, :samples], rec.u[:samples]
        y[:, samples:], u[samples:] = np.nan, np.nan
        return True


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
        from .engine import sae_summary

        return sae_summary(self.sae, levels)


def simulate_ensemble(
    controller: BatchController,
    plants: Any,
    disturbances: Any,
    *,
    keep: str | int = "all",
    label: str = "",
    progress: bool = False,
    engine: str = "auto",
    executor: Any = None,
) -> EnsembleResult:
    """Run ``E`` closed loops of one controller: other noise, other plants, or both.

    Every member starts from a copy of the controller's state (its memory and ``k``):
    the controller passed is not advanced. Member ``e`` is :func:`simulate` of that
    copy with plant ``e`` and disturbances ``e`` (one plant or realization is shared
    by every member); on a CARMA cascade the members run at once in the compiled
    engine (as :func:`simulate` decides).

    Parameters
    ----------
    controller : BatchController
        The controller every member runs, from its current state.
    plants : BatchPlant, Cascade, or sequence of them
        One true process for every member, or one per member (e.g. from
        :func:`~cascade_ilc.engine.perturbed_plants`).
    disturbances : Disturbances, DisturbanceDraw, or sequence of Disturbances
        One realization for every member, one per member, or a
        :class:`~cascade_ilc.engine.DisturbanceDraw` with one seed per member.
    keep : {"all", "sae"} or int, optional
        Signals to keep, as in :func:`simulate`.
    label : str, optional
        Stored in the result.
    progress : bool, optional
        Show a progress bar over members.
    engine : {"auto", "compiled", "python"}, optional
        As in :func:`simulate`.
    executor : concurrent.futures.Executor, optional
        Run the members on it, in chunks of consecutive members (each member's run is
        independent of the others: the same numbers as without; the controller must
        then be picklable for a process pool).

    Returns
    -------
    EnsembleResult
        Signals of the kept batches and the SAE and RMSE of every batch, on a leading
        ensemble axis; :meth:`EnsembleResult.summary` gives their statistics.
    """
    from .engine._ensemble import ensemble

    if not isinstance(controller, BatchController):
        raise SimulationError(
            f"controller must be a BatchController, got {type(controller).__name__}"
        )
    _label_progress(label, progress)
    return ensemble(controller, plants, disturbances, keep, label, progress, engine, executor)
