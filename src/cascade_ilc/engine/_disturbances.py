"""Disturbances of a run, given or drawn batch by batch, handed out in blocks of batches.

Given: :class:`~cascade_ilc.simulation.Disturbances`; drawn: :class:`DisturbanceDraw`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exceptions import SimulationError
from ..simulation import Disturbances, SignalSpec


def _seeds(value: Any) -> tuple[int, ...]:
    items = [value] if isinstance(value, int | np.integer) else value
    try:
        items = list(items)
    except TypeError:
        items = []
    ok = bool(items) and all(
        isinstance(s, int | np.integer) and not isinstance(s, bool) and s >= 0 for s in items
    )
    if not ok:
        raise SimulationError(
            f"seeds must be an integer >= 0 or a non-empty sequence of them, got {value!r}"
        )
    return tuple(int(s) for s in items)


@dataclass(frozen=True, eq=False)
class DisturbanceDraw:
    """Disturbances drawn batch by batch: the numbers of :meth:`Disturbances.draw`.

    Member ``e`` of an ensemble gets ``Disturbances.draw(specs, batches, T,
    seeds[e])``, drawn in blocks of batches as the run goes, so a long campaign never
    holds every batch's disturbances.

    Parameters
    ----------
    specs : sequence of SignalSpec
        One per stage, outermost first (``d0``, ``d1``, ...).
    batches : int
        Number of batches ``K >= 1``.
    seeds : int or sequence of int
        Seed (``>= 0``) of each member; one for a single run.
    """

    specs: tuple[SignalSpec, ...]
    batches: int
    seeds: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        specs = tuple(self.specs) if isinstance(self.specs, Sequence) else ()
        if len(specs) < 2 or not all(isinstance(s, SignalSpec) for s in specs):
            raise SimulationError(
                f"specs must be a sequence of SignalSpec, one per stage (>= 2), got {self.specs!r}"
            )
        if isinstance(self.batches, bool) or not isinstance(self.batches, int | np.integer):
            raise SimulationError(f"batches must be an integer >= 1, got {self.batches!r}")
        if self.batches < 1:
            raise SimulationError(f"batches must be an integer >= 1, got {self.batches!r}")
        object.__setattr__(self, "specs", specs)
        object.__setattr__(self, "batches", int(self.batches))
        object.__setattr__(self, "seeds", _seeds(self.seeds))

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.specs)

    def realize(self, T: int, member: int = 0) -> Disturbances:
        """Every batch of one member at once (what :func:`simulate` needs).

        Parameters
        ----------
        T : int
            Last sample index.
        member : int, optional
            Index into :attr:`seeds`.

        Returns
        -------
        Disturbances
            ``Disturbances.draw(specs, batches, T, seeds[member])``.
        """
        ok = isinstance(member, int | np.integer) and not isinstance(member, bool)
        if not ok or not 0 <= member < len(self.seeds):
            raise SimulationError(
                f"member must be an integer in 0..{len(self.seeds) - 1}, got {member!r}"
            )
        return Disturbances.draw(self.specs, self.batches, T, self.seeds[member])

    def _streams(self, member: int) -> list[np.random.Generator]:
        # as Disturbances.draw: stream i is child i of the member's SeedSequence
        # (SeedSequence(seed).spawn(S)[i], default_rng's PCG64), made directly (cheaper)
        seed, seq, gen = self.seeds[member], np.random.SeedSequence, np.random.PCG64
        return [np.random.Generator(gen(seq(seed, spawn_key=(i,)))) for i in range(self.stages)]


class _Source:
    """Disturbance blocks ``(1 or e1-e0, S, k1-k0, T+1)``, read-only, C-ordered."""

    def __init__(self, value: Any, T: int):
        self.T = T
        self.draw = value if isinstance(value, DisturbanceDraw) else None
        self.fixed: dict[int, tuple[np.ndarray | None, float]] = {}  # see _Reader.fixed
        self.plan: tuple | None = None  # see _Reader.plan
        if self.draw is not None:
            self.members = len(self.draw.seeds)
            self.batches = self.draw.batches
            self.stages = self.draw.stages
            return
        items = [value] if isinstance(value, Disturbances) else value
        self.items = list(items)
        self.members = len(self.items)
        self.batches = self.items[0].batches
        self.stages = self.items[0].stages
        for x in self.items:
            if x.T != T:
                raise SimulationError(f"disturbances cover t = 0..{x.T}, the reference t = 0..{T}")
            if (x.batches, x.stages) != (self.batches, self.stages):
                raise SimulationError(
                    "every member's disturbances must have the same shape "
                    f"({self.stages}, {self.batches}, {T + 1}), got {x.d.shape}"
                )

    @property
    def shared(self) -> bool:
        return self.members == 1

    def open(self, e0: int, e1: int, compiled: bool = False) -> _Reader:
        """A reader of members ``e0 .. e1 - 1``; ``compiled``: draws by :mod:`._pcg`."""
        return _Reader(self, e0, e1, compiled)

    def whole(self) -> np.ndarray | None:
        """The one shared array (no copy), when there is one."""
        return self.items[0].d[None] if self.draw is None and self.shared else None


class _Reader:
    """Consecutive blocks of batches for members ``e0 .. e1 - 1``."""

    def __init__(self, source: _Source, e0: int, e1: int, compiled: bool = False):
        self.src = source
        self.sel = range(0, 1) if source.shared else range(e0, e1)
        draw = source.draw
        self.pcg: tuple | None = None  # (fill, states, kinds, scales, bases), see _compiled
        self.drawn: set[int] = set()  # the stages drawn by compiled code
        self.rngs: list | None = None  # per member, per stage its Generator (None: unused)
        if draw is None:
            return
        if compiled:
            self.pcg = self._compiled()
        if self.pcg is None or (self.plan()[0] == 0).any():  # (0: _pcg.SKIP) rngs draw
            self.rngs = [draw._streams(e) for e in self.sel]
        else:  # every stage drawn by compiled code or without noise: no Generator needed
            self.rngs = [[None] * source.stages for _ in self.sel]

    def plan(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per stage, how compiled code draws it: kinds, factors, repeatable parts.

        ``kinds[i]`` is one of :mod:`._pcg`'s: ``BASE`` without noise (and values
        table), ``UNIFORM`` or ``NORMAL`` where :meth:`draw_into` draws with ``rng``
        (noise, no values table, a finite factor), else ``SKIP``; ``scales[i]`` and
        ``bases[i]`` (``(T + 1,)``, zeros for a ``None`` base: ``x + 0`` is ``x`` there,
        see :meth:`fixed`) as :meth:`fixed` gives them. The same for every member.
        """
        from . import _pcg  # (imports numba: only the compiled engine asks for this)

        src = self.src
        if src.plan is None:
            S, T = src.stages, src.T
            kinds, scales, bases = np.zeros(S, dtype=np.int64), np.zeros(S), np.zeros((S, T + 1))
            for i, spec in enumerate(src.draw.specs):
                if spec.values is not None:
                    continue
                try:
                    base, scale = self.fixed(i, spec)
                except SimulationError as exc:  # as block() says it
                    raise SimulationError(f"d{i}: {exc}") from None
                if spec.noise == 0:
                    kinds[i], bases[i] = _pcg.BASE, base
                elif not math.isnan(scale):
                    kinds[i] = _pcg.UNIFORM if spec.noise_kind == "uniform" else _pcg.NORMAL
                    scales[i] = scale
                    bases[i] = 0.0 if base is None else base
            src.plan = (kinds, scales, bases)
        return src.plan

    def _compiled(self) -> tuple | None:
        """What :func:`._pcg.fill` needs to draw this reader's noise (``None``: none).

        The streams' states ``(members, S, 4)`` (those of ``DisturbanceDraw._streams``,
        made at once by :func:`._pcg.seeded`) are advanced by every draw of compiled
        code (:func:`._pcg.fill`, or a kernel that draws, :mod:`cascade_ilc._kernels`).
        """
        from . import _pcg

        kinds, scales, bases = self.plan()
        self.drawn = {i for i, k in enumerate(kinds.tolist()) if k in (_pcg.UNIFORM, _pcg.NORMAL)}
        if not self.drawn:
            return None
        draw, states = self.src.draw, None
        if len(self.sel) >= 8:  # (numpy's per-call cost: a Generator is cheaper for a few)
            states = _pcg.seeded([draw.seeds[e] for e in self.sel], self.src.stages)
        if states is None:  # (or a seed of 2**128 or more) from the Generators themselves
            streams = [draw._streams(e) for e in self.sel]
            states = np.array([[_pcg.state_of(rng) for rng in rngs] for rngs in streams])
        return _pcg.fill, states, kinds, scales, bases

    def fixed(self, i: int, spec: SignalSpec) -> tuple[np.ndarray | None, float]:
        """Stage ``i``'s repeatable part and the factor of its draws (``nan``: see below).

        The factor is ``2 noise`` (uniform) or ``noise`` (gaussian); it is ``nan`` when
        ``max |base|`` plus the reach of the noise (``2 noise``, or 40 standard deviations)
        may overflow, and the block is then left to ``realize``, which checks. The base
        is ``None`` when adding it changes no draw: a zero base under uniform noise of
        at least ``2**-1000`` (``x + 0`` is ``x`` for every ``x`` but ``-0.0``, and
        ``(2 noise) (r - 0.5)`` is never ``-0.0``: ``r - 0.5`` is ``0`` or at least
        ``2**-53`` in size, so the product does not underflow).
        """
        known = self.src.fixed  # one per source: the same for every member
        if i not in known:
            base = spec.repeatable(self.src.T)
            uniform = spec.noise_kind == "uniform"
            # Python floats: an overflow is inf (the case handled), without a warning
            scale = 2.0 * spec.noise if uniform else spec.noise
            bound = float(np.max(np.abs(base))) + scale * (1.0 if uniform else 40.0)
            skip = uniform and scale >= 2.0**-1000 and not base.any()
            scale = scale if math.isfinite(bound) else math.nan
            known[i] = (None if skip else base, scale)
        return known[i]

    def draw_into(self, out: np.ndarray, i: int, spec: SignalSpec, rng: Any) -> None:
        """``spec.realize`` (without a values table) written into ``out``: the same numbers.

        ``realize`` computes ``base + noise * n`` with ``n = uniform(-1, 1) = -1 + 2 r``
        (``r = rng.random()``) or ``n = standard_normal()``. Here the draws go straight
        into ``out`` and the arithmetic is done in place; uniform noise as ``base +
        (2 noise) (r - 0.5)``, one pass fewer and the same number to the bit (``r`` is a
        multiple of ``2**-53`` in ``[0, 1)``, so ``r - 0.5`` and ``-1 + 2 r`` are exact,
        and ``noise (2 r - 1)`` and ``(2 noise) (r - 0.5)`` are one exact product
        rounded once). A stage without noise draws nothing (``realize`` would multiply
        its draws by 0; every stage has its own stream, so the others do not change).
        """
        base, scale = self.fixed(i, spec)
        if spec.noise == 0:
            out[:] = base  # (never None: no noise)
        elif math.isnan(scale):  # may overflow: realize checks and says so
            out[:] = spec.realize(out.shape[0], self.src.T, rng)
        else:
            if spec.noise_kind == "uniform":
                rng.random(out=out)
                out -= 0.5
            else:
                rng.standard_normal(out=out)
            out *= scale
            if base is not None:
                out += base

    def block(
        self, k0: int, k1: int, out: np.ndarray | None = None, whole: bool = True
    ) -> np.ndarray:
        """Batches ``k0 .. k1 - 1``, read-only; written into ``out`` if given.

        ``out`` is a writable C-ordered array of the block's shape. With ``whole=False``
        it holds a block of this source drawn before, and the rows of a stage that is
        its repeatable part alone (no noise, no values table) are left as they are.
        """
        src = self.src
        if self.rngs is None:
            given = src.whole()
            if given is not None and (k0, k1) == (0, src.batches):
                return given
            parts = [src.items[e].d[:, k0:k1] for e in self.sel]
            block = np.stack(parts) if out is None else np.stack(parts, out=out)
            view = block.view()
            view.setflags(write=False)
            return view
        block = np.empty((len(self.sel), src.stages, k1 - k0, src.T + 1)) if out is None else out
        pcg = self.pcg
        if pcg is not None:
            fill, states, kinds, scales, bases = pcg
            fill(block, states, kinds, scales, bases)
        for j, rngs in enumerate(self.rngs):
            for i, (spec, rng) in enumerate(zip(src.draw.specs, rngs, strict=True)):
                try:
                    if i in self.drawn:
                        continue  # drawn above
                    if spec.values is not None:
                        block[j, i] = spec.realize(k1 - k0, src.T, rng, first=k0)
                    elif whole or spec.noise != 0:
                        self.draw_into(block[j, i], i, spec, rng)
                except SimulationError as exc:
                    raise SimulationError(f"d{i}: {exc}") from None
        view = block.view()
        view.setflags(write=False)
        return view


class _Blocks:
    """Disturbance blocks in the order of a plan, drawn (or copied) on the calling thread.

    Blocks are written into one buffer allocated once (the size of the plan's
    first block, its largest), so memory is not taken and given back block after
    block, and the rows of a stage that is its repeatable part alone (the same for
    every member and batch) are written once per shape of block. Draws go in plan
    order: the numbers are those of the whole draw.
    """

    def __init__(self, source: _Source):
        self.src = source
        self.reader: tuple[int, _Reader] | None = None
        self.space: np.ndarray | None = None
        self.held: tuple[int, ...] = ()  # the shape of the block in the buffer

    def reader_of(self, e0: int, e1: int) -> _Reader:
        """The reader of members ``e0 .. e1 - 1`` (opened when the group changes)."""
        if self.reader is None or self.reader[0] != e0:
            self.reader = (e0, self.src.open(e0, e1, compiled=True))
        return self.reader[1]

    def get(self, item: tuple[int, int, int, int]) -> np.ndarray:
        """The block of ``item = (e0, e1, k0, k1)``, read-only, valid until the next call.

        Batches ``k0 .. k1 - 1`` of members ``e0 .. e1 - 1`` (of every member for a
        shared source); a group of members is drawn from its first batch on.
        """
        e0, e1, k0, k1 = item
        reader = self.reader_of(e0, e1)
        shape = (len(reader.sel), self.src.stages, k1 - k0, self.src.T + 1)
        size = math.prod(shape)
        if self.space is None:
            self.space = np.empty(size)
        if size > self.space.size:  # larger than the plan's first: a block of its own
            return reader.block(k0, k1)
        again, self.held = self.held == shape, shape
        return reader.block(k0, k1, self.space[:size].reshape(shape), whole=not again)


def disturbance_source(value: Any, T: int) -> _Source:
    """``value`` (one or more members' disturbances) checked, as a :class:`_Source`."""
    if isinstance(value, DisturbanceDraw | Disturbances):
        return _Source(value, T)
    try:
        items = list(value)
    except TypeError:
        items = []
    if not items or not all(isinstance(x, Disturbances) for x in items):
        raise SimulationError(
            "disturbances must be Disturbances, a DisturbanceDraw, or a non-empty sequence "
            f"of Disturbances (one per member), got {type(value).__name__}"
        )
    return _Source(items, T)


def batch_of(source: _Source, j: int) -> np.ndarray:
    """The disturbances ``(S, T + 1)`` of batch row ``j`` of a one-member source.

    Drawn ones are drawn again from the start (the streams are sequential), in blocks
    of at most ``DRAW_BATCHES`` batches.
    """
    reader = source.open(0, 1, compiled=True)
    if source.draw is None:
        return reader.block(j, j + 1)[0, :, 0]
    for k0 in range(0, j, DRAW_BATCHES):
        reader.block(k0, min(j, k0 + DRAW_BATCHES))
    return reader.block(j, j + 1)[0, :, 0]


#: :func:`batch_of` draws the batches before the one asked for in blocks of this many.
DRAW_BATCHES = 128
