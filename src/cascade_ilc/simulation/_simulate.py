"""The simulate driver: a controller against a plant, batch after batch (and an ensemble)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .._arrays import real_number, to_float_array
from .._progress import Progress
from ..controllers import BatchController
from ..exceptions import SimulationError
from ..faults import BatchAborted
from ..metrics import sae
from ..models import Cascade
from ._plants import (
    DIVERGENCE_LIMIT,
    BatchPlant,
    CascadePlant,
    _plant_stages,
)
from ._results import (
    EnsembleResult,
    SimulationResult,
    batch_indices,
)
from ._signals import Disturbances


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
    from ..engine import _driver as _engine  # the engine imports this module

    if not isinstance(controller, BatchController):
        raise SimulationError(
            f"controller must be a BatchController, got {type(controller).__name__}"
        )
    _label_progress(label, progress)
    # the library's own plants first: a Protocol's isinstance is slow
    if not isinstance(plant, Cascade | CascadePlant) and not isinstance(plant, BatchPlant):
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
    from ..engine import _disturbances as drawn  # (a submodule's names: a slower import)

    if not isinstance(disturbances, Disturbances | drawn.DisturbanceDraw):
        raise SimulationError(
            "disturbances must be Disturbances or a DisturbanceDraw, got "
            f"{type(disturbances).__name__}"
        )
    source = drawn.disturbance_source(disturbances, T)
    if source.members != 1:
        raise SimulationError(
            f"disturbances must describe one run, got {source.members} members "
            "(use simulate_ensemble)"
        )
    return source


class _Record:
    """The batches of one run, one at a time: kept signals, indices of every batch."""

    def __init__(self, controller: BatchController, source: Any, kept: np.ndarray):
        from ..engine._driver import slots_of  # the engine imports this module

        self.ctrl, self.source, self.kept = controller, source, kept
        S, T, K = controller.stages, controller.T, source.batches
        n = kept.size
        self.slots = slots_of(kept, K)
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
    from ..engine._ensemble import ensemble

    if not isinstance(controller, BatchController):
        raise SimulationError(
            f"controller must be a BatchController, got {type(controller).__name__}"
        )
    _label_progress(label, progress)
    return ensemble(controller, plants, disturbances, keep, label, progress, engine, executor)
