"""A supervisor for learning left running: watch every batch, act before it goes wrong.

A learning law that the analysis calls divergent (docs/analysis.md) does not blow up at
once: its SAE (50) first falls to a best batch, then creeps up for thousands of batches.
:class:`Supervisor` watches each batch's SAE against the best so far, and the drift of the
inputs the error cannot see (the last samples of ``u``, beyond the plant's delay), and
applies a policy (:data:`POLICIES`):

- ``warn``: say so, change nothing;
- ``freeze``: stop learning. The controller's memory is set back, before every following
  batch, to the record of the best batch: the controller goes on as feedback plus a fixed
  feed-forward (the law (33) with a fixed previous batch), and its SAE stays near the best;
- ``revert``: restore the best batch's memory once and go on learning with a stronger
  learning filter (``Q`` with cut-off ``revert_cutoff`` applied to the memory after every
  batch, on top of the design's own); a second alarm freezes;
- ``stop``: end the run.

Trend and thresholds
    The trend of batch ``k`` is the median of the SAE of batches ``k - window + 1 .. k``
    (robust to the non-repeatable noise); the best trend is its smallest value so far. An
    alarm is raised when ``trend > act * best`` (``warn * best`` for a warning; ``stop *
    best`` while frozen or reverted stops). With the paper's noise the trend of a converged
    run scatters by about 3 % (docs/analysis.md, "Supervisor"): ``act = 1.5`` is more than
    ten standard deviations away, and no alarm was raised in 20 runs of 10^4 noisy batches
    of a converging design (bench/bench_supervisor.py; tests/test_supervisor.py checks 4).
Invisible drift
    ``invisible`` samples at the end of ``u`` never reach the error (the plant's delay):
    without a filter they integrate from batch to batch. Their mean change per batch,
    averaged over ``window`` batches, beyond ``drift`` (input units per batch) raises the
    same alarm.

Live control
    The supervisor is a plain object, independent of how batches are run. After each
    complete batch (the controller between batches: after ``end_batch()``), call::

        action = supervisor.after_batch(controller, k, sae)

    with the batch number ``k`` just completed (``controller.k == k + 1``) and its SAE
    (:func:`~cascade_ilc.metrics.sae` of ``y_r - y0``). It returns ``None`` or an
    :class:`Action` (``kind`` in ``warn``/``freeze``/``revert``/``stop``), already applied
    to the controller's memory (``controller.restore``) and, when the supervisor has a
    store, recorded with ``store.record_event(name, k, kind, detail)`` (it joins the
    caller's open transaction). On ``stop`` the caller ends the run. Nothing else is
    needed between batches; the call costs one median over ``window`` numbers (plus one
    filter of the memory when reverted).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._arrays import integer
from .controllers import BatchController, BatchRecord, LearningState
from .exceptions import ScenarioError
from .learning_filter import LearningFilter

__all__ = ["POLICIES", "Action", "Supervisor", "SupervisorSettings"]

#: What the supervisor does on an alarm.
POLICIES = ("warn", "freeze", "revert", "stop")


@dataclass(frozen=True)
class SupervisorSettings:
    """The ``[supervisor]`` table of a scenario.

    Parameters
    ----------
    policy : str, optional
        One of :data:`POLICIES`: what an alarm does (default ``"freeze"``).
    window : int, optional
        Batches in the trend (their median), ``>= 1``.
    warn : float, optional
        Warn once the trend exceeds ``warn`` times the best trend (``> 1``).
    act : float, optional
        Apply the policy beyond ``act`` times the best (``>= warn``).
    stop : float, optional
        Stop beyond ``stop`` times the best after the policy acted (``>= act``).
    drift : float or None, optional
        Largest mean change per batch of the invisible inputs (input units); ``None``:
        not watched.
    invisible : int, optional
        Number of last samples of ``u`` the error cannot see (the plant's delay).
    revert_cutoff : float, optional
        Cut-off (rad/sample) of the learning filter after ``revert``, in ``(0, π)``.
    """

    policy: str = "freeze"
    window: int = 25
    warn: float = 1.3
    act: float = 1.5
    stop: float = 3.0
    drift: float | None = None
    invisible: int = 0
    revert_cutoff: float = 0.5

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ScenarioError(
                f"supervisor.policy must be one of {', '.join(map(repr, POLICIES))}, "
                f"got {self.policy!r}"
            )
        for name, low in (("window", 1), ("invisible", 0)):
            integer(f"supervisor.{name}", getattr(self, name), ScenarioError, minimum=low)
        ok = all(
            isinstance(getattr(self, n), int | float) and not isinstance(getattr(self, n), bool)
            for n in ("warn", "act", "stop", "revert_cutoff")
        )
        if not ok or not 1.0 < self.warn <= self.act <= self.stop < math.inf:
            raise ScenarioError(
                "supervisor thresholds must be numbers with 1 < warn <= act <= stop, got "
                f"warn = {self.warn!r}, act = {self.act!r}, stop = {self.stop!r}"
            )
        if not 0.0 < self.revert_cutoff < math.pi:
            raise ScenarioError(
                f"supervisor.revert_cutoff must be in (0, π) rad/sample, got {self.revert_cutoff!r}"
            )
        d = self.drift
        if d is not None and (isinstance(d, bool) or not isinstance(d, int | float) or not d > 0):
            raise ScenarioError(f"supervisor.drift must be a positive number, got {d!r}")

    def to_dict(self) -> dict[str, Any]:
        """The table as written in a scenario file.

        Returns
        -------
        dict of str to Any
            Every setting (``drift`` only when set).
        """
        out = {k: v for k, v in self.__dict__.items() if v is not None}
        return out


@dataclass(frozen=True)
class Action:
    """What the supervisor did after a batch.

    Attributes
    ----------
    kind : str
        ``"warn"``, ``"freeze"``, ``"revert"`` or ``"stop"``.
    k : int
        The batch after which it acted.
    reason : str
        One sentence with the numbers.
    detail : dict
        The figures (trend, best, ratio, best batch, drift), as recorded in the store.
    """

    kind: str
    k: int
    reason: str
    detail: dict[str, Any]


class Supervisor:
    """Watches one controller's batches and applies :class:`SupervisorSettings`.

    Parameters
    ----------
    settings : SupervisorSettings
        Thresholds and policy.
    name : str, optional
        The store entry (and the label of printed actions).
    store : LearningStore, optional
        Where actions are recorded (``record_event``); none by default.
    """

    def __init__(self, settings: SupervisorSettings, *, name: str = "", store: Any = None):
        if not isinstance(settings, SupervisorSettings):
            raise ScenarioError(
                f"settings must be a SupervisorSettings, got {type(settings).__name__}"
            )
        self.settings, self.name, self.store = settings, name, store
        self.mode = "learning"  # learning, reverted, frozen, stopped
        self._sae: deque[float] = deque(maxlen=settings.window)
        self._drift: deque[float] = deque(maxlen=settings.window)
        self._last_u: np.ndarray | None = None
        self.best = math.inf
        self.best_batch = 0
        self._best_state: LearningState | None = None
        self._warned = False
        self._told = False  # the "warn" policy acted once: it does not repeat itself
        self._filter: LearningFilter | None = None
        self.actions: list[Action] = []

    @classmethod
    def attached(
        cls, settings: SupervisorSettings, store: Any, name: str, controller: BatchController
    ) -> Supervisor:
        """The supervisor of a store entry, taken up where the store's run left off.

        What a campaign, a resumed campaign and live control call once per entry, after
        ``store.attach(name, controller)``.

        Parameters
        ----------
        settings : SupervisorSettings
            Thresholds and policy (the scenario's ``[supervisor]``).
        store : LearningStore
            The store the controller is attached to (actions are recorded there).
        name : str
            The entry.
        controller : BatchController
            The attached controller, between batches.

        Returns
        -------
        Supervisor
            Resumed from the entry's events and history when it holds batches.
        """
        sup = cls(settings, name=name, store=store)
        if store.batches(name):
            sup.resume(store.events(name), store.history(name), controller)
        return sup

    @property
    def trend(self) -> float:
        """Median SAE of the last ``window`` batches (NaN before ``window`` batches)."""
        if len(self._sae) < self.settings.window:
            return math.nan
        return float(np.median(self._sae))

    def after_batch(self, controller: BatchController, k: int, sae: float) -> Action | None:
        """Judge batch ``k`` and act on the controller (see the module docstring).

        Parameters
        ----------
        controller : BatchController
            Between batches, batch ``k`` complete.
        k : int
            The batch just completed.
        sae : float
            Its SAE (50).

        Returns
        -------
        Action or None
            What was done (already applied and recorded).
        """
        s = self.settings
        value = float(sae) if math.isfinite(float(sae)) else math.inf
        self._sae.append(value)
        u = np.asarray(controller.memory.u, dtype=float)
        if s.invisible and self._last_u is not None:
            self._drift.append(float(np.mean(u[-s.invisible :] - self._last_u[-s.invisible :])))
        self._last_u = u.copy()
        if self.mode == "stopped":
            return None
        trend = self.trend
        if self.mode != "frozen" and math.isfinite(trend) and trend < self.best:
            self.best, self.best_batch = trend, k
            self._best_state = controller.state()
        action = self._judge(k, trend, value)
        if action is not None:
            self._apply(controller, action)
        elif self.mode == "frozen":
            self._hold(controller)
        elif self.mode == "reverted":
            self._filtered(controller)
        return action

    def _judge(self, k: int, trend: float, value: float) -> Action | None:
        s = self.settings
        if not math.isfinite(value):
            return self._action("stop", k, "the batch's SAE is not finite", trend)
        if not (math.isfinite(trend) and math.isfinite(self.best) and self.best > 0):
            return None
        ratio = trend / self.best
        drift = abs(float(np.mean(self._drift))) if len(self._drift) == s.window else 0.0
        drifting = s.drift is not None and drift > s.drift
        if self.mode in ("frozen", "reverted") and ratio > s.stop:
            return self._action("stop", k, f"trend {ratio:.3g}x the best after {self.mode}", trend)
        if self.mode == "learning" and (ratio > s.act or drifting) and not self._told:
            why = (
                f"invisible inputs drift by {drift:.3g} per batch (limit {s.drift:g})"
                if drifting and not ratio > s.act
                else f"SAE trend {trend:.4g} is {ratio:.3g}x the best {self.best:.4g}"
            )
            self._told = s.policy == "warn"
            return self._action(s.policy, k, why, trend, drift)
        if self.mode == "reverted" and ratio > s.act:
            return self._action(
                "freeze", k, f"after the revert, trend {ratio:.3g}x the best", trend
            )
        if ratio > s.warn and not self._warned and self.mode == "learning":
            self._warned = True
            return self._action("warn", k, f"SAE trend {ratio:.3g}x the best", trend, drift)
        if ratio <= s.warn:
            self._warned = False
        return None

    def _action(self, kind: str, k: int, why: str, trend: float, drift: float = 0.0) -> Action:
        detail = {
            "reason": why,
            "trend": _num(trend),
            "best": _num(self.best),
            "best_batch": self.best_batch,
            "drift": _num(drift),
            "mode": self.mode,
        }
        if kind in ("freeze", "revert") and self._best_state is not None:
            mem = self._best_state.memory
            detail["memory"] = {"y": mem.y.tolist(), "u": mem.u.tolist()}
        if kind == "revert":
            detail["cutoff"] = self.settings.revert_cutoff
        return Action(kind=kind, k=int(k), reason=why, detail=detail)

    def _apply(self, controller: BatchController, action: Action) -> None:
        self.actions.append(action)
        if self.store is not None:
            self.store.record_event(self.name, action.k, action.kind, action.detail)
        if action.kind == "stop":
            self.mode = "stopped"
        elif action.kind == "freeze":
            self.mode = "frozen"
            self._hold(controller)
        elif action.kind == "revert":
            self.mode = "reverted"
            self._filter = LearningFilter(self.settings.revert_cutoff, 2)
            self._hold(controller)
            self._sae.clear()  # a new learning episode: judge it on its own batches
            self.best, self._warned = math.inf, False

    def _hold(self, controller: BatchController) -> None:
        """The best batch's memory as the previous batch of the next one."""
        if self._best_state is None:
            return
        b = self._best_state
        controller.restore(
            LearningState(
                controller.k,
                b.memory,
                outer_ilc_reference=b.outer_ilc_reference,
                feedforward=b.feedforward,
            )
        )

    def _filtered(self, controller: BatchController) -> None:
        """The memory through the revert's stronger filter."""
        st = controller.state()
        m = st.memory
        mem = BatchRecord(self._filter.apply(m.y), self._filter.apply(m.u))
        controller.restore(
            LearningState(
                st.k, mem, outer_ilc_reference=st.outer_ilc_reference, feedforward=st.feedforward
            )
        )

    def resume(self, events: Any, history: Any, controller: BatchController) -> None:
        """Take up a supervised run from a store: its actions and its SAE history.

        Parameters
        ----------
        events : sequence of Event
            The entry's events (``store.events(name)``); the last freeze, revert or stop
            sets the mode (a freeze's recorded memory is held again).
        history : StoreHistory
            The entry's SAE per batch (the trend and the best are rebuilt from it).
        controller : BatchController
            The controller, restored from the store (between batches).
        """
        for v in history.sae[-self.settings.window :]:
            self._sae.append(float(v))
        sae = np.asarray(history.sae, dtype=float)
        w = self.settings.window
        if sae.size >= w:
            trends = [float(np.median(sae[i - w : i])) for i in range(w, sae.size + 1)]
            i = int(np.argmin(trends))
            self.best, self.best_batch = trends[i], int(history.k[i + w - 1])
        self._last_u = np.asarray(controller.memory.u, dtype=float).copy()
        for ev in events:
            if ev.kind not in ("freeze", "revert", "stop"):
                continue
            self.actions.append(Action(ev.kind, ev.k, str(ev.detail.get("reason", "")), ev.detail))
            self.mode = {"freeze": "frozen", "revert": "reverted", "stop": "stopped"}[ev.kind]
            if "memory" in ev.detail:
                m = ev.detail["memory"]
                mem = BatchRecord(np.array(m["y"]), np.array(m["u"]))
                extra = controller.state()
                self._best_state = LearningState(
                    extra.k,
                    mem,
                    outer_ilc_reference=extra.outer_ilc_reference,
                    feedforward=extra.feedforward,
                )
            if ev.kind == "revert":
                cutoff = float(ev.detail.get("cutoff", self.settings.revert_cutoff))
                self._filter = LearningFilter(cutoff, 2)
        if self.mode == "frozen":  # the store holds the batch as run: hold the best again
            self._hold(controller)
        elif self.mode == "reverted":
            self._filtered(controller)


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def supervisor_from_table(data: Any, path: str = "supervisor") -> SupervisorSettings:
    """Read a ``[supervisor]`` table (a mapping) into settings, naming a bad key.

    Parameters
    ----------
    data : Any
        The table, as parsed from a scenario file.
    path : str
        Where the table sits in the file, for the error messages.

    Returns
    -------
    SupervisorSettings
        The settings the table gives.

    Raises
    ------
    ScenarioError
        If ``data`` is not a mapping or has a key that is not a setting.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"{path} must be a table, got {type(data).__name__}")
    known = set(SupervisorSettings.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    if unknown:
        raise ScenarioError(
            f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    return SupervisorSettings(**data)
