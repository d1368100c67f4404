"""Follow a learning store as it grows, read-only, reading only what is new.

A :class:`StoreWatcher` opens the store with ``LearningStore(path, readonly=True)``
(SQLite ``mode=ro``: nothing is created, upgraded, written or locked) and, on each
:meth:`StoreWatcher.poll`, first asks SQLite whether anything was committed since
(``PRAGMA data_version``, one pragma); only then does it read the history rows after
the last batch it has, the events after the last id it has, and the last batch of the
entries whose counter moved. Every statement is its own read transaction, so no read
lock is held between polls and the writer's checkpoints are never held back.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np

from ..exceptions import StoreError
from ..store import Event, LearningStore
from .data import MARKS

__all__ = ["EntryView", "StoreWatcher"]


@dataclass(eq=False)
class EntryView:
    """What the watcher has read of one entry (updated in place by each poll).

    Attributes
    ----------
    name : str
        The entry.
    design : dict of str to Any
        Its design description.
    k, sae : numpy.ndarray
        Its whole SAE (50) history.
    batches : int
        Its batch counter.
    stopped : dict or None
        ``{"k", "reason"}`` once stopped.
    last : tuple or None
        ``(k, y, u)`` of the last complete batch seen (``None`` before the first).
    seen : collections.deque
        ``(k, y_r - y_0)`` of the batches seen while watching, the latest ``buffer``.
    """

    name: str
    design: dict[str, Any]
    k: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sae: np.ndarray = field(default_factory=lambda: np.zeros(0))
    batches: int = 0
    stopped: dict[str, Any] | None = None
    last: tuple[int, np.ndarray, np.ndarray] | None = None
    seen: deque = field(default_factory=deque)


class StoreWatcher:
    """Incremental read-only view of a learning store.

    Parameters
    ----------
    path : str or os.PathLike
        The store. It may not exist yet, or not be a store yet: :meth:`poll` keeps
        trying and says why in :attr:`error`.
    buffer : int, optional
        Batches whose signals are kept per entry for the heat map (the store keeps
        only the last batch's signals).
    max_events : int, optional
        Events kept per category (marks, timing per entry, the event list).

    Attributes
    ----------
    entries : dict of str to EntryView
        The entries, in creation order.
    marks : list of Event
        Events that mark a batch (:data:`~cascade_ilc.dashboard.data.MARKS`).
    timing : dict of str to collections.deque
        ``timing`` events per entry.
    recent : collections.deque
        The latest events of any kind.
    campaign : dict or None
        The campaign settings the store's meta holds (scenario, seed, batches).
    analysis : object or None
        The store's ``meta`` value ``"analysis"``, if a writer keeps a verdict there.
    error : str or None
        Why the store could not be read at the last poll.
    polls, reads : int
        Polls made, and polls that found something new and read it.
    """

    def __init__(self, path: str | PathLike, *, buffer: int = 200, max_events: int = 2000):
        for name, value in (("buffer", buffer), ("max_events", max_events)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise StoreError(f"{name} must be an integer >= 1, got {value!r}")
        self.path = path
        self.buffer = buffer
        self.entries: dict[str, EntryView] = {}
        self.marks: deque[Event] = deque(maxlen=max_events)
        self.timing: dict[str, deque[Event]] = {}
        self.recent: deque[Event] = deque(maxlen=max_events)
        self.campaign: dict[str, Any] | None = None
        self.analysis: Any = None
        self.error: str | None = None
        self.polls = self.reads = 0
        self._max_events = max_events
        self._store: LearningStore | None = None
        self._version: int | None = None
        self._event_id = 0

    def poll(self) -> bool:
        """Read what was committed since the last poll.

        Returns
        -------
        bool
            Whether anything new was read (or the error changed).
        """
        self.polls += 1
        before = self.error
        try:
            if self._store is None:
                self._store = LearningStore(self.path, readonly=True, timeout=1.0)
            version = self._store.data_version
            if version == self._version:
                return False
            self._read(self._store)
            self._version = version
            self.error = None
            self.reads += 1
            return True
        except StoreError as exc:  # not a store yet, or being created: try again later
            self.close()
            self.error = str(exc)
            return self.error != before

    def _read(self, st: LearningStore) -> None:
        campaign = st.meta("campaign")
        self.campaign = campaign if isinstance(campaign, dict) else None
        self.analysis = st.meta("analysis")
        for name in st.names:
            view = self.entries.get(name)
            if view is None:
                view = self.entries[name] = EntryView(name, st.design(name))
                view.seen = deque(maxlen=self.buffer)
                self.timing[name] = deque(maxlen=self._max_events)
            last = int(view.k[-1]) if view.k.size else 0
            new = st.history(name, after=last)
            if len(new):
                view.k = np.concatenate([view.k, new.k])
                view.sae = np.concatenate([view.sae, new.sae])
            view.stopped = st.stopped(name)
            batches = st.batches(name)
            if batches != view.batches or view.last is None:
                state = st.state(name)
                k = state.k - 1  # the memory is the last complete batch
                if k >= 1 and (view.last is None or view.last[0] != k):
                    y, u = state.memory.y, state.memory.u
                    view.last = (k, y, u)
                    ref = np.asarray(view.design["reference"], dtype=float)
                    if not view.seen or view.seen[-1][0] < k:
                        view.seen.append((k, ref - y[0]))
                view.batches = k
        for ev in st.events(after=self._event_id):
            self._event_id = ev.id
            if ev.kind == "timing":
                if ev.name in self.timing:
                    self.timing[ev.name].append(ev)
                continue
            if ev.kind in MARKS:
                self.marks.append(ev)
            self.recent.append(ev)

    def close(self) -> None:
        """Close the store (the next :meth:`poll` opens it again)."""
        if self._store is not None:
            self._store.close()
            self._store = None
            self._version = None
