"""The compiled driver: a controller's request checked, run in blocks, its state handed back.

:func:`run_controller` is what :func:`~cascade_ilc.simulation.simulate` calls when the
controller is exactly an :class:`~cascade_ilc.controllers.IntegratedController` or a
:class:`~cascade_ilc.controllers.BaselineController` and the plant a CARMA cascade.
Without constraints, a fault policy, aborts or a supervisor every batch goes through
the kernel in large blocks; with one of them the kernel runs one batch at a time and a
batch the step-by-step controller would have handled differently (a measurement the
policy screens, a bound the closed-form move breaks, an abort, a divergence) is run
again step by step from the same memory (:class:`BatchByBatch`). Either way the
controller is left as the step-by-step run leaves it: its memory the last learned batch
(after the design's learning filter) and ``k`` advanced.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..constraints import ConstrainedMove
from ..controllers import BaselineController, IntegratedController
from ..design import BaselineDesign, CascadeDesign
from ..exceptions import SimulationError
from ..law import StepLaw
from ..learning_filter import LearningFilter
from ..models import Cascade
from ..simulation import CascadePlant, _Run
from ._compiled import _ENGINES, _Compiled, _use_compiled, lanes_for
from ._compiled import _Run as _Fill
from ._disturbances import _Blocks, _Source, batch_of
from ._flat import _Plants, _plants_of

#: Bytes of disturbance samples handed to the kernel at once (draws and copies are
#: made in blocks of at most this size, so memory does not grow with the campaign): a
#: block is whole batches of a group of members (large groups: an ensemble's kernel
#: runs members side by side), at least one batch of one member.
BLOCK_BYTES = 4 << 20

#: Of one member, a block holds at most this many bytes (a single run costs the same
#: in blocks of 256 kB to 4 MB, so it takes the least memory of the two).
MEMBER_BYTES = 1 << 20

#: The controllers whose law the kernel evaluates (exactly these classes: a subclass
#: may change the law, so it runs step by step).
COMPILED_FORMS = (IntegratedController, BaselineController)

#: A constrained batch run through the kernel is kept only when every bounded quantity
#: lies inside its bounds by at least ``MARGIN (1 + |bound|)``: the kernel and the
#: step-by-step controller add the same terms in different orders, so a quantity at a
#: bound to rounding is left to the step-by-step run, which decides it as it always does.
MARGIN = 1e-9


def compiles(controller: Any, plant: Any) -> bool:
    """Whether the kernel can run this controller against this plant.

    Parameters
    ----------
    controller : BatchController
        The controller.
    plant : Cascade, CascadePlant or BatchPlant
        The true process (one, or a sequence of them for an ensemble).

    Returns
    -------
    bool
        The controller is exactly one of :data:`COMPILED_FORMS` and every plant is a
        :class:`~cascade_ilc.models.Cascade` or a plain
        :class:`~cascade_ilc.simulation.CascadePlant`.
    """
    plants = plant if isinstance(plant, list | tuple) else [plant]
    return type(controller) in COMPILED_FORMS and all(
        isinstance(p, Cascade) or type(p) is CascadePlant for p in plants
    )


@dataclass(frozen=True, eq=False)
class _Spec:
    """A checked request: one controller's law and memory, one or ``E`` plants."""

    design: CascadeDesign | BaselineDesign
    reference: np.ndarray
    source: _Source
    keep: np.ndarray  # batch numbers (1-based) whose signals are kept
    memory: np.ndarray  # (S + 1, T + 1): rows y_0..y_{S-1}, u the first batch learns from
    law: StepLaw  # the controller's: the law's first rows as the kernel reads them
    plants: _Plants
    members: int

    @property
    def T(self) -> int:
        return self.reference.size - 1

    @property
    def learning_filter(self) -> LearningFilter | None:
        """The design's filter, which the kernel runs on the memory (recursive form, else Q)."""
        return getattr(self.design, "learning_filter", None)


def kept_batches(keep: Any, K: int) -> np.ndarray:
    """Batch numbers (1-based) whose signals are kept.

    Parameters
    ----------
    keep : {"all", "sae"} or int
        Every batch, the last only, or every ``n``-th batch and the last.
    K : int
        Number of batches.

    Returns
    -------
    numpy.ndarray
        Increasing batch numbers in ``1..K``.
    """
    if isinstance(keep, str) and keep in ("all", "sae"):
        return np.arange(1, K + 1) if keep == "all" else np.array([K])
    if isinstance(keep, bool) or not isinstance(keep, int | np.integer) or keep < 1:
        raise SimulationError(
            f"keep must be 'all', 'sae' or an integer n >= 1 (every n-th batch and the "
            f"last), got {keep!r}"
        )
    return np.union1d(np.arange(int(keep), K + 1, int(keep)), [K])


def slots_of(kept: np.ndarray, K: int) -> np.ndarray:
    """Per batch ``k`` (at ``k - 1``), its row in the signals kept, or -1 (``(K,)`` int64)."""
    slots = np.empty(K, dtype=np.int64)  # (np.empty and fill: cheaper than np.full)
    slots.fill(-1)
    slots[kept - 1] = np.arange(kept.size)
    return slots


def cascades_of(plants: Any) -> tuple[Cascade, ...]:
    """The cascades of a plant or a sequence of them (each a Cascade or CascadePlant)."""
    items = list(plants) if isinstance(plants, list | tuple) else [plants]
    out = tuple(p if isinstance(p, Cascade) else p.cascade for p in items)
    S = {len(c.stages) for c in out}
    if len(S) != 1:
        raise SimulationError(f"every plant must have the same number of stages, got {sorted(S)}")
    return out


def spec_of(controller: Any, cascades: tuple[Cascade, ...], source: _Source, kept: Any) -> _Spec:
    """The request of a controller (its design, reference, memory) on ``cascades``."""
    E = max(len(cascades), source.members)
    return _Spec(
        design=controller.design,
        reference=controller.reference,
        source=source,
        keep=kept,
        memory=controller._memory_rows(),
        law=controller.step_law,
        plants=_plants_of(cascades),
        members=E,
    )


def drive(spec: _Spec) -> tuple[_Fill, _Compiled]:
    """Every member's batches through the kernel, in blocks; the runner with its memory."""
    E, src, T = spec.members, spec.source, spec.T
    S, K = spec.plants.stages, src.batches
    kept = spec.keep
    slots = slots_of(kept, K)
    sae, ssq = np.empty((E, K)), np.empty((E, K))
    sae.fill(np.inf)
    ssq.fill(np.inf)
    whole = src.whole()
    if whole is None:
        d = np.empty((src.members, S, kept.size, T + 1))
    elif kept[-1] - kept[0] + 1 == kept.size:  # every batch, or the last: the caller's, a view
        d = whole[:, :, kept[0] - 1 : kept[-1]]
    else:
        d = whole[:, :, kept - 1]
    run = _Fill(
        kept=kept,
        slots=slots,
        y=np.empty((E, S + 1, kept.size, T + 1)),  # the kernel writes every kept sample
        d=d,
        sae=sae,
        ssq=ssq,
        status=np.zeros((E, 3), dtype=np.int64),
    )
    runner = _Compiled(spec)
    if whole is None:
        _drawn(spec, runner, run)
    else:  # the caller's array, whole: one block
        runner.open(0, E)
        runner.run(0, whole, run)
    for e in run.status[:, 0].nonzero()[0]:  # batches after a divergence are NaN
        later = slots[run.status[e, 1] + 1 :]
        run.y[e][:, later[later >= 0]] = np.nan
    for arr in (run.y, run.d, run.sae, run.ssq):  # done: read-only, so results keep them
        arr.setflags(write=False)
    return run, runner


def _drawn(spec: _Spec, runner: _Compiled, run: _Fill) -> None:
    """:func:`drive` on drawn disturbances, block by block; the kept batches' copied.

    A block is whole batches of a group of members (:data:`BLOCK_BYTES`,
    :data:`MEMBER_BYTES`), drawn on this thread into one buffer (:class:`_Blocks`) just
    before the kernel runs it; the disturbances of the kept batches go into ``run.d``.
    A run of one member whose kernel draws its disturbances itself
    (:meth:`~._compiled._Compiled.drawer`) hands it no block until the member stops,
    in calls of as many batches as a block of :data:`BLOCK_BYTES` would hold (it
    holds none; once the member stopped, the blocks drawn on for its kept batches are of
    that size, not of :data:`MEMBER_BYTES`).
    A group whose members all stopped draws on only while kept batches remain (a
    result holds the disturbances of every kept batch).
    """
    E, src, T = spec.members, spec.source, spec.T
    K = src.batches
    per_batch = spec.plants.stages * (T + 1) * 8
    chunk = min(K, max(1, min(BLOCK_BYTES, MEMBER_BYTES) // per_batch))
    group = E if src.shared else min(E, max(1, BLOCK_BYTES // (chunk * per_batch)))
    lanes = lanes_for(group)
    group -= group % lanes if lanes and group < E else 0  # whole lane blocks (_kernels)
    kept = (spec.keep - 1).tolist()  # the kept batch rows, increasing: slots 0, 1, ...
    blocks = _Blocks(src)
    for e0 in range(0, E, group):  # (a shared source: one group, every member)
        e1 = min(E, e0 + group)
        runner.open(e0, e1)
        reader = blocks.reader_of(e0, e1)
        drawer = runner.drawer(reader) is not None
        step = min(K, max(1, BLOCK_BYTES // per_batch)) if drawer else chunk  # (no block held)
        for k0 in range(0, K, step):
            k1 = min(K, k0 + step)
            active = not run.status[e0:e1, 0].all()
            if not active and kept[-1] < k0:
                break
            if active and drawer:  # the kernel draws, and keeps the kept batches' d
                runner.run(k0, _empty(src.stages, k1 - k0), run, reader)
                continue
            block = blocks.get((e0, e1, k0, k1))
            if active:
                runner.run(k0, block, run)
            lo, hi = bisect_left(kept, k0), bisect_left(kept, k1)
            if lo < hi:  # slots lo..hi-1
                rows = run.d[0:1] if src.shared else run.d[e0:e1]
                rows[:, :, lo:hi] = block[:, :, np.array(kept[lo:hi]) - k0]


def _empty(S: int, batches: int) -> np.ndarray:
    """The ``d`` of a kernel that draws: read-only, ``(1, S, batches, 0)``."""
    d = np.empty((1, S, batches, 0))
    d.setflags(write=False)
    return d


def raise_overflow(status: np.ndarray) -> None:
    """Refuse a member whose ``u`` overflowed (status code 2)."""
    for e in np.flatnonzero(status[:, 0] == 2):
        member = f" (ensemble member {e})" if status.shape[0] > 1 else ""
        raise SimulationError(
            f"u(t={status[e, 2]}, k={status[e, 1] + 1}) is not finite{member}: the "
            "measurements are too large for the law (overflow)"
        )


def diverged_of(status: np.ndarray, first: int = 1) -> tuple[tuple[int, int] | None, ...]:
    """Per member, ``(k, t)`` of its divergence (``first``: the number of batch row 0)."""
    return tuple((int(k) + first, int(t)) if code else None for code, k, t in status.tolist())


def _hand_back(controller: Any, memory: np.ndarray, pad: int, k: int) -> None:
    """Leave ``controller`` with ``memory`` (rows ``y_0..y_{S-1}, u``, padded) as batch ``k``."""
    controller._take_memory(k, memory[:, pad:])


@dataclass
class Outcome:
    """What a compiled run of one controller gives :func:`~cascade_ilc.simulation.simulate`."""

    y: np.ndarray  # (S, len(kept), T + 1)
    u: np.ndarray  # (len(kept), T + 1)
    d: np.ndarray  # (S, len(kept), T + 1)
    sae: np.ndarray  # (K,)
    rmse: np.ndarray  # (K,)
    diverged_at: tuple[int, int] | None


def run_controller(
    controller: Any, plant: Any, source: _Source, kept: np.ndarray, feedback: bool
) -> Outcome:
    """All batches of one controller through the kernel in blocks (no faults, aborts).

    On a divergence (or an overflow) the batch is run again step by step from the same
    memory, so that the controller stops where the step-by-step run stops (and an
    overflow raises the controller's own error).
    """
    k0 = controller.k
    cascades = cascades_of(plant)
    spec = spec_of(controller, cascades, source, kept)
    run, runner = drive(spec)
    code, row, _ = run.status[0].tolist()
    memory = runner.memory[0]
    if code == 0:
        _hand_back(controller, memory, runner.pad, k0 + source.batches)
    else:
        _hand_back(controller, memory, runner.pad, k0 + row)
        S, T = controller.stages, controller.T
        y, u = np.full((S, T + 1), np.nan), np.full(T + 1, np.nan)
        again = _Run(controller, CascadePlant(cascades[0]), feedback, False)
        again.batch(batch_of(source, row), y, u, None)  # raises on an overflow, as step()
    S = spec.plants.stages
    rmse = np.sqrt(run.ssq[0] / spec.T)
    rmse.setflags(write=False)  # made here: the result keeps it (and run's) uncopied
    return Outcome(
        y=run.y[0, :S],
        u=run.y[0, S],
        d=run.d[0],
        sae=run.sae[0],
        rmse=rmse,
        diverged_at=diverged_of(run.status, k0)[0],
    )


class _Count(NamedTuple):
    """The size of a run (a stand-in for its disturbance source)."""

    members: int
    batches: int


class BatchByBatch:
    """One batch at a time through the kernel; step by step where the controller acts.

    :meth:`batch` has the signature of :meth:`cascade_ilc.simulation._Run.batch`. A
    batch is run through the kernel from the controller's memory; if the fault policy
    would have screened one of its measurements (not finite or out of its range), if the
    closed-form move breaks a bound somewhere in it (or comes within :data:`MARGIN` of
    one: :meth:`~cascade_ilc.constraints.ConstrainedMove.acting`), if it diverged, or if
    it is to be aborted, it is run again step by step from the same memory (the
    controller is not touched before): up to the first sample where the controller
    acts, the step-by-step run is the kernel's, so the result is the step-by-step one.
    Otherwise the controller takes the kernel's memory and ``k + 1`` (every sample's
    constraint status ``FREE``).

    Attributes
    ----------
    reruns : int
        How many batches were run again step by step so far.
    """

    def __init__(self, controller: Any, plant: Any, batches: int, feedback: bool, learn: bool):
        self.ctrl = controller
        cascades = cascades_of(plant)
        count = _Count(members=1, batches=batches)  # what the kernel's choice reads
        one = np.array([1])  # the batch run, kept in row 0
        self.runner = _Compiled(spec_of(controller, cascades, count, one))
        self.runner.open(0, 1)
        self.step = _Run(controller, CascadePlant(cascades[0]), feedback, learn)
        S, T = controller.stages, controller.T
        self.fill = _Fill(
            kept=one,
            slots=slots_of(one, 1),
            y=np.empty((1, S + 1, 1, T + 1)),
            d=np.empty(0),
            sae=np.zeros((1, 1)),
            ssq=np.zeros((1, 1)),
            status=np.zeros((1, 3), dtype=np.int64),
        )
        self.screen = self._screen(controller.faults)
        cons = controller.constraints
        self.move = None
        if cons is not None:
            self.move = ConstrainedMove(cons, controller.design, T, controller.observed, S)
        self.stepped = False
        self.reruns = 0

    @staticmethod
    def _screen(policy: Any) -> Callable[[np.ndarray], bool]:
        """Whether the policy leaves every measurement of a batch ``(S, T+1)`` alone."""
        if policy is None:
            return lambda y: True
        ranges = [(i, lo, hi) for i, lo, hi in policy.ranges]

        def plausible(y: np.ndarray) -> bool:
            ok = bool(np.all(np.isfinite(y)))
            return ok and all(np.all((y[i] >= lo) & (y[i] <= hi)) for i, lo, hi in ranges)

        return plausible

    def batch(
        self, d: np.ndarray, y: np.ndarray, u: np.ndarray, stop: int | None
    ) -> tuple[tuple[int, int] | None, bool]:
        """One batch, as :meth:`cascade_ilc.simulation._Run.batch`."""
        if stop is None:
            ctrl, runner, fill = self.ctrl, self.runner, self.fill
            S, pad = ctrl.stages, runner.pad
            memory = runner.memory[0]
            mem = ctrl._memory_rows()
            memory[:, pad:] = mem
            memory[:, :pad] = 0.0
            fill.status[:] = 0
            block = np.ascontiguousarray(d[None, :, None, :])
            block.setflags(write=False)
            runner.run(0, block, fill)
            rows = fill.y[0, :, 0]
            if fill.status[0, 0] == 0 and self.screen(rows[:S]) and self._free(rows, mem):
                y[:], u[:] = rows[:S], rows[S]
                _hand_back(ctrl, memory, pad, ctrl.k + 1)
                self.stepped = False
                return None, False
        self.stepped = True
        self.reruns += 1
        return self.step.batch(d, y, u, stop)

    def _free(self, rows: np.ndarray, memory: np.ndarray) -> bool:
        """Whether the closed-form moves of a kernel batch meet every bound by the margin.

        ``memory``: the rows ``y_0..y_{S-1}, u`` the batch learned from.
        """
        if self.move is None:
            return True
        return not self.move.acting(rows, memory, self.ctrl.reference, MARGIN).any()

    def flags(self) -> tuple[np.ndarray, np.ndarray]:
        """The replaced samples and constraint status of the last batch (none if compiled)."""
        if self.stepped:
            return self.step.flags()
        S, T = self.ctrl.stages, self.ctrl.T
        return np.zeros((S, T + 1), dtype=bool), np.zeros(T + 1, dtype=np.int8)


def resolve(engine: Any, applies: bool) -> bool:
    """Whether to run compiled: ``engine`` checked against what the request allows."""
    if engine not in _ENGINES:
        raise SimulationError(
            f"engine must be one of {', '.join(map(repr, _ENGINES))}, got {engine!r}"
        )
    if applies:
        return _use_compiled(engine)
    if engine == "compiled":
        raise SimulationError(
            "engine='compiled' runs an IntegratedController or BaselineController against "
            "a Cascade or CascadePlant; this request runs step by step (engine='auto')"
        )
    return False


def batch_runner(
    controller: Any, plant: Any, feedback: bool, learn: bool, *, batches: int, engine: str
) -> Any:
    """One batch at a time: :class:`BatchByBatch` where the kernel applies, else step by step.

    Parameters
    ----------
    controller : BatchController
        The controller, advanced in place by every batch.
    plant : Cascade or BatchPlant
        The true process.
    feedback, learn : bool
        ``feedback_applied`` and ``learn_aborted`` of :func:`~cascade_ilc.simulation.simulate`.
    batches : int
        How many batches will be run (chooses the kernel).
    engine : {"auto", "compiled", "python"}
        As in :func:`~cascade_ilc.simulation.simulate`.

    Returns
    -------
    BatchByBatch or cascade_ilc.simulation._Run
        Its ``batch(d, y, u, stop)`` runs one batch.
    """
    if resolve(engine, compiles(controller, plant)):
        return BatchByBatch(controller, plant, batches, feedback, learn)
    plant = CascadePlant(plant) if isinstance(plant, Cascade) else plant
    return _Run(controller, plant, feedback, learn)
