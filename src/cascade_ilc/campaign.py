"""Campaigns: a scenario's solutions run batch after batch, their learning kept in a store.

:func:`run_campaign` runs the solutions of a :class:`~cascade_ilc.scenarios.Scenario`
through the step-by-step controllers against its true process, batch by batch, and
records every batch in a :class:`~cascade_ilc.store.LearningStore` (one transaction
per batch, every solution's batch ``k`` together). :func:`resume_campaign` continues a
campaign from its store alone, after a crash or a restart, exactly where the last
complete batch left off: the scenario, the seed and the number of batches are kept in
the store.

Reproducible noise
    The disturbances of batch ``k`` depend on ``(seed, k)`` only
    (:func:`batch_disturbances`): stage ``i``'s non-repeatable noise is drawn from
    ``numpy.random.SeedSequence(seed, spawn_key=(k, i))``, the ``(k, i)`` grandchild
    of the seed. A resumed campaign therefore gives bitwise the same numbers as an
    uninterrupted one. (They differ from ``run_scenario``'s numbers for the same seed,
    which draws all batches of a stage from one stream.)

Divergence, aborted batches
    A solution whose signals leave ``[-DIVERGENCE_LIMIT, DIVERGENCE_LIMIT]`` or whose
    law overflows in batch ``k`` is stopped: its entry keeps batch ``k - 1`` as memory
    and records why; the other solutions go on. So is one whose batch ``k`` is aborted
    by the scenario's fault policy without being learned from (``learn_aborted =
    false``): batch ``k`` would run again with the same noise and abort again. With
    ``learn_aborted = true`` the partial batch is learned and recorded as batch ``k``.
    Either way the store records an ``aborted`` event for batch ``k`` in the batch's
    transaction (shown by the dashboard).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import Any

import numpy as np

from ._arrays import integer
from ._progress import Progress
from .engine._driver import batch_runner
from .exceptions import CascadeILCError, ScenarioError, SimulationError, StoreError
from .scenarios import SOLUTIONS, Scenario, make_controller, scenario_from_dict
from .simulation import SignalSpec
from .store import LearningStore, fingerprint

__all__ = ["CampaignStatus", "batch_disturbances", "resume_campaign", "run_campaign"]

#: The store's meta key of the campaign settings.
META_KEY = "campaign"
#: The meta key of the settings' SHA-256 (:func:`~cascade_ilc.store.fingerprint`): the
#: process and the noise are not part of a design's fingerprint, so this guards them.
DIGEST_KEY = "campaign_sha256"


def _stored(st: LearningStore) -> Any:
    """The campaign settings a store holds, refused if they no longer match their digest."""
    settings = st.meta(META_KEY)
    digest = st.meta(DIGEST_KEY)  # absent in stores written before it was kept
    if settings is not None and digest is not None and digest != fingerprint(settings):
        raise StoreError(
            f"{st.path}: the campaign's settings do not match their SHA-256 (the store was "
            "edited or damaged): start the campaign again in a new store"
        )
    return settings


def batch_disturbances(specs: Sequence[SignalSpec], T: int, seed: int, k: int) -> np.ndarray:
    """The equation errors of batch ``k`` of a campaign, from ``(seed, k)`` alone.

    ``d_i(t, k) = offset + sinusoids(t) + values(t, k) + noise * n_i(t, k)``
    (:class:`~cascade_ilc.simulation.SignalSpec`), with ``n_i(., k)`` drawn from
    ``SeedSequence(seed, spawn_key=(k, i))``.

    Parameters
    ----------
    specs : sequence of SignalSpec
        One per stage, outermost first.
    T : int
        Last sample index, ``>= 1``.
    seed : int
        Seed of the campaign, ``>= 0``.
    k : int
        Batch number, ``>= 1``.

    Returns
    -------
    numpy.ndarray
        Shape ``(S, T + 1)``.
    """
    specs = list(specs) if isinstance(specs, Sequence) else []
    if len(specs) < 2 or not all(isinstance(s, SignalSpec) for s in specs):
        raise SimulationError("specs must be a sequence of SignalSpec, one per stage (>= 2)")
    T = integer("T", T, SimulationError, minimum=1)
    seed = integer("seed", seed, SimulationError, minimum=0)
    k = integer("k", k, SimulationError, minimum=1)
    out = np.empty((len(specs), T + 1))
    for i, spec in enumerate(specs):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, i)))
        try:  # batch k alone: the row k - 1 of a per-batch table
            out[i] = spec.realize(1, T, rng, first=k - 1)[0]
        except SimulationError as exc:
            raise SimulationError(f"d{i}: {exc}") from None
    return out


@dataclass(frozen=True)
class CampaignStatus:
    """Where a campaign stands after :func:`run_campaign` or :func:`resume_campaign`.

    Attributes
    ----------
    store : str
        The store file.
    batches : int
        The campaign's number of batches ``K``.
    ran : int
        Batches run by this call.
    completed : dict of str to int
        Complete batches per solution.
    last_sae : dict of str to float
        SAE (50) of each solution's last complete batch (NaN before the first).
    stopped : dict of str to str
        Solutions that were stopped, and why.
    actions : tuple of Event
        The supervisor's actions recorded in the store (warn, freeze, revert, stop), every
        one since the campaign began.
    """

    store: str
    batches: int
    ran: int
    completed: dict[str, int]
    last_sae: dict[str, float]
    stopped: dict[str, str]
    actions: tuple = ()


def run_campaign(
    scenario: Scenario,
    store: str | PathLike,
    batches: int,
    *,
    seed: int | None = None,
    solutions: Sequence[str] | None = None,
    progress: bool = False,
    on_batch: Callable[[int, dict[str, float]], None] | None = None,
    synchronous: str = "FULL",
    engine: str = "auto",
) -> CampaignStatus:
    """Run (or continue) a campaign of ``batches`` batches with its learning in ``store``.

    A new store records the scenario, the seed and the solutions. A store that already
    holds this campaign is continued from its last complete batch up to ``batches``
    (which may extend it); a store made for another design, process, disturbances,
    seed or set of solutions is refused, naming what differs.

    Parameters
    ----------
    scenario : Scenario
        Process, design model, weights, reference and disturbances.
    store : str or os.PathLike
        The store file (created when missing).
    batches : int
        Total number of batches of the campaign, ``>= 1``.
    seed : int, optional
        Seed of the noise (:func:`batch_disturbances`); the scenario's by default.
    solutions : sequence of str, optional
        Keys of :data:`~cascade_ilc.scenarios.SOLUTIONS`; the scenario's by default.
    progress : bool, optional
        Show a progress bar.
    on_batch : callable, optional
        Called as ``on_batch(k, {solution: SAE})`` once batch ``k`` is committed.
    synchronous : {"FULL", "NORMAL"}, optional
        Durability of each commit (:class:`~cascade_ilc.store.LearningStore`).
    engine : {"auto", "compiled", "python"}, optional
        How each batch runs, as in :func:`~cascade_ilc.simulation.simulate`: through the
        compiled engine where it applies (default), or step by step (``"python"``).

    Returns
    -------
    CampaignStatus
        The campaign's state once ``batches`` are complete (or every solution stopped).
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    batches = integer("batches", batches, ScenarioError, minimum=1)
    seed = scenario.seed if seed is None else integer("seed", seed, ScenarioError, minimum=0)
    if solutions is not None:  # the scenario's own rules (e.g. solution2-two-stage: S > 2)
        try:
            scenario = dataclasses.replace(scenario, solutions=_solutions(solutions))
        except ScenarioError as exc:
            raise ScenarioError(f"solutions: {exc}") from None
    keys = scenario.solutions
    settings = {
        "scenario": scenario.to_dict(),
        "seed": seed,
        "solutions": list(keys),
        "batches": batches,
    }
    with LearningStore(store, synchronous=synchronous) as st:
        return _run(st, scenario, settings, progress=progress, on_batch=on_batch, engine=engine)


def resume_campaign(
    store: str | PathLike,
    *,
    batches: int | None = None,
    progress: bool = False,
    on_batch: Callable[[int, dict[str, float]], None] | None = None,
    synchronous: str = "FULL",
    engine: str = "auto",
) -> CampaignStatus:
    """Continue the campaign a store holds, from its last complete batch.

    Parameters
    ----------
    store : str or os.PathLike
        A store written by :func:`run_campaign`.
    batches : int, optional
        New total number of batches; the campaign's own by default.
    progress : bool, optional
        Show a progress bar.
    on_batch : callable, optional
        Called as ``on_batch(k, {solution: SAE})`` once batch ``k`` is committed.
    synchronous : {"FULL", "NORMAL"}, optional
        Durability of each commit (:class:`~cascade_ilc.store.LearningStore`).
    engine : {"auto", "compiled", "python"}, optional
        How each batch runs, as in :func:`~cascade_ilc.simulation.simulate`: through the
        compiled engine where it applies (default), or step by step (``"python"``).

    Returns
    -------
    CampaignStatus
        The campaign's state once its batches are complete.

    Raises
    ------
    StoreError
        If the store fails :meth:`~cascade_ilc.store.LearningStore.check` (damaged, or
        edited: a raised counter, a deleted history row, a foreign trigger), or its
        campaign settings no longer match their SHA-256.
    """
    with LearningStore(store, create=False, synchronous=synchronous) as st:
        st.check()  # a store edited or damaged since is not resumed
        settings = _stored(st)
        if not isinstance(settings, dict):
            raise StoreError(
                f"{st.path} holds no campaign (it was not written by run_campaign, or the "
                "campaign was stopped before its first batch): start it again with "
                "run_campaign (cascade-ilc campaign)"
            )
        try:
            scenario = scenario_from_dict(settings["scenario"])
            _check_settings(settings)
        except (CascadeILCError, KeyError, TypeError):  # its message would quote the store
            raise StoreError(
                f"{st.path}: the campaign's scenario cannot be read: the settings in the store "
                "do not pass the scenario's checks (the store was edited or damaged): start the "
                "campaign again in a new store"
            ) from None
        if batches is not None:
            total = integer("batches", batches, ScenarioError, minimum=1)
            done = max((st.batches(name) for name in st.names), default=0)
            if total < done:
                raise StoreError(
                    f"batches must be the campaign's new total, at least the {done} batches "
                    f"already run; got {total}"
                )
            settings = {**settings, "batches": total}
        return _run(st, scenario, settings, progress=progress, on_batch=on_batch, engine=engine)


def _solutions(value: Any) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence) or not value:
        raise ScenarioError(f"solutions must be a non-empty list of solution keys, got {value!r}")
    for i, key in enumerate(value):
        if key not in SOLUTIONS or key in value[:i]:
            raise ScenarioError(
                f"solutions[{i}] must be a distinct key among "
                f"{', '.join(map(repr, SOLUTIONS))}, got {key!r}"
            )
    return tuple(value)


def _check_settings(settings: Any) -> None:
    """The campaign settings a store holds: seed, solutions and batches of the right kinds."""
    if not isinstance(settings, dict) or not isinstance(settings.get("scenario"), dict):
        raise TypeError
    integer("seed", settings["seed"], ScenarioError, minimum=0)
    integer("batches", settings["batches"], ScenarioError, minimum=1)
    _solutions(settings["solutions"])


def _check_same(path: Any, stored: dict[str, Any], settings: dict[str, Any]) -> None:
    """Refuse to continue a campaign with another process, noise, seed or solution set."""
    try:
        _check_settings(stored)
    except (CascadeILCError, KeyError, TypeError):
        raise StoreError(
            f"{path}: the campaign's settings in the store are damaged or were edited"
        ) from None
    old, new = stored["scenario"], settings["scenario"]
    checks = [
        ("solutions", stored["solutions"], settings["solutions"]),
        ("seed", stored["seed"], settings["seed"]),
        ("plant", old.get("plant"), new.get("plant")),
        ("disturbance", old.get("disturbance"), new.get("disturbance")),
    ]
    for what, a, b in checks:
        if what in ("solutions", "seed") and a != b:
            raise StoreError(
                f"{path} holds a campaign with other {what}: {a!r} in the store, {b!r} here "
                "(use another store for another campaign)"
            )
        where = _first_difference(_without_names(a), _without_names(b), what)
        if where is not None:
            raise StoreError(
                f"{path} holds a campaign with another {what}: {where} differs from the "
                "store's (use another store for another campaign)"
            )


def _without_names(value: Any) -> Any:
    """Settings without the stages' display names (labels, not part of a process)."""
    if isinstance(value, dict):
        return {k: _without_names(v) for k, v in value.items() if k != "name"}
    if isinstance(value, list):
        return [_without_names(v) for v in value]
    return value


def _first_difference(a: Any, b: Any, key: str) -> str | None:
    """The dotted key of the first difference between two settings trees, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                return f"{key}.{k}"
            found = _first_difference(a[k], b[k], f"{key}.{k}")
            if found:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = _first_difference(x, y, f"{key}[{i}]")
            if found:
                return found
        return None
    return None if a == b else key


def _run(
    st: LearningStore,
    scenario: Scenario,
    settings: dict[str, Any],
    *,
    progress: bool,
    on_batch: Callable[[int, dict[str, float]], None] | None,
    engine: str,
) -> CampaignStatus:
    keys, seed, target = settings["solutions"], settings["seed"], settings["batches"]
    _solutions(keys)
    if on_batch is not None and not callable(on_batch):
        raise ScenarioError(f"on_batch must be callable, got {type(on_batch).__name__}")
    for i, spec in enumerate(scenario.disturbances):
        if spec.values is not None and spec.values.ndim == 2 and spec.values.shape[0] < target:
            raise ScenarioError(
                f"disturbance.d{i}: the explicit values have {spec.values.shape[0]} rows (one "
                f"per batch), fewer than the {target} batches of the campaign"
            )
    stored = _stored(st)
    if stored is not None:
        _check_same(st.path, stored, settings)
        st.check()  # a store edited or damaged since is not continued
    ctrls = {key: make_controller(scenario, key) for key in keys}
    if stored == settings:  # nothing to record (a read-only store can still say so)
        done = {key: st.attach(key, ctrl) for key, ctrl in ctrls.items()}
    else:
        with st.transaction():  # a new campaign's entries and settings appear together
            done = {key: st.attach(key, ctrl) for key, ctrl in ctrls.items()}
            st.set_meta({META_KEY: settings, DIGEST_KEY: fingerprint(settings)})
    active = {key: c for key, c in ctrls.items() if st.stopped(key) is None}
    sups = _supervisors(st, scenario, active)
    if len({done[key] for key in active}) > 1:
        raise StoreError(f"{st.path}: the solutions' batch counters differ: {done}")
    start = max(done.values(), default=0) if not active else done[next(iter(active))]
    runners = {  # through the compiled engine where it applies, batch by batch
        key: batch_runner(c, scenario.plant, True, False, batches=target - start, engine=engine)
        for key, c in active.items()
    }
    S, T = scenario.stages, scenario.T
    y, u = np.empty((S, T + 1)), np.empty(T + 1)
    ran = 0
    bar = Progress(target - start, "campaign", enabled=progress)
    with bar:
        for k in range(start + 1, target + 1):
            if not active:
                break
            d = batch_disturbances(scenario.disturbances, T, seed, k)
            stops, aborts = _one_batch(runners, active, d, y, u, k)
            saved = [key for key in active if key not in stops]
            _record(st, sups, active, k, saved, stops, aborts)
            for key in stops:
                del active[key]
            ran += 1
            sae = {key: st.last_sae(key) for key in saved}
            bar.update(sae=min(sae.values(), default=None))
            if on_batch is not None:
                on_batch(k, sae)
    return _result(st, target, ran)


def _one_batch(
    runners: dict[str, Any],
    active: dict[str, Any],
    d: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    k: int,
) -> tuple[dict[str, str], dict[str, str]]:
    """Run batch ``k`` of every active solution: why each one stops, and each abort."""
    stops, aborts = {}, {}
    for key, ctrl in active.items():
        try:
            diverged, aborted = runners[key].batch(d, y, u, None)
        except SimulationError as exc:
            stops[key] = f"batch {k}: {exc}"
            continue
        if diverged is not None:
            stops[key] = (
                f"diverged at batch {diverged[0]}, t = {diverged[1]} "
                "(a signal beyond the divergence limit)"
            )
        elif aborted:
            learned = ctrl.k != k
            aborts[key] = "aborted by the fault policy and " + (
                "learned from" if learned else "not learned from"
            )
            if not learned:  # it would repeat as is
                stops[key] = f"batch {k} {aborts[key]}"
    return stops, aborts


def _record(
    st: LearningStore,
    sups: dict[str, Any],
    active: dict[str, Any],
    k: int,
    saved: list[str],
    stops: dict[str, str],
    aborts: dict[str, str],
) -> None:
    """Store batch ``k``, its aborted events and the supervisors' actions (adds to ``stops``)."""
    with st.transaction():  # the batch, its aborted events and the supervisor's action
        st.save(saved, stopped=stops)
        for key, reason in aborts.items():
            st.record_event(key, k, "aborted", {"reason": reason})
        for key in saved:
            if key in sups:
                act = sups[key].after_batch(active[key], k, st.last_sae(key))
                if act is not None and act.kind == "stop":
                    stops[key] = f"batch {k}: the supervisor stopped it: {act.reason}"
                    st.save([], stopped={key: stops[key]})


def _supervisors(st: LearningStore, scenario: Scenario, active: dict) -> dict[str, Any]:
    """One supervisor per active solution (the scenario's ``[supervisor]``), resumed."""
    if scenario.supervisor is None:
        return {}
    from .supervisor import Supervisor

    return {
        key: Supervisor.attached(scenario.supervisor, st, key, ctrl) for key, ctrl in active.items()
    }


def _result(st: LearningStore, target: int, ran: int) -> CampaignStatus:
    names = st.names
    stopped = {n: s["reason"] for n in names if (s := st.stopped(n)) is not None}
    return CampaignStatus(
        store=str(st.path),
        batches=target,
        ran=ran,
        completed={n: st.batches(n) for n in names},
        last_sae={n: st.last_sae(n) for n in names},
        stopped=stopped,
        actions=st.events(kinds=("warn", "freeze", "revert", "stop")),
    )
