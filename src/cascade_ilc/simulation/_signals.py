"""Disturbance signals: a signal's specification and the realized disturbances of a run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._arrays import check_size, frozen, integer, to_float_array
from ..exceptions import SimulationError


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
        T = integer("T", T, SimulationError, minimum=1)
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
        batches, T = (
            integer("batches", batches, SimulationError, minimum=1),
            integer("T", T, SimulationError, minimum=1),
        )
        first = integer("first", first, SimulationError, minimum=0)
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
            K = integer("batches", self.batches, SimulationError, minimum=1)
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
        T, S = (
            integer("T", T, SimulationError, minimum=1),
            integer("stages", stages, SimulationError, minimum=2),
        )
        K = integer("batches", batches, SimulationError, minimum=1)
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
        batches, T = (
            integer("batches", batches, SimulationError, minimum=1),
            integer("T", T, SimulationError, minimum=1),
        )
        streams = np.random.SeedSequence(integer("seed", seed, SimulationError, minimum=0)).spawn(
            len(specs)
        )
        out = []
        for i, (spec, stream) in enumerate(zip(specs, streams, strict=True)):
            try:
                out.append(spec.realize(batches, T, np.random.default_rng(stream)))
            except SimulationError as exc:
                raise SimulationError(f"d{i}: {exc}") from None
        return cls(out, batches)
