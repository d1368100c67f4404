"""Follow a learning store as it grows, read-only, reading only what is new.

A :class:`StoreWatcher` opens the store with ``LearningStore(path, readonly=True)``
(SQLite ``mode=ro``: nothing is created, upgraded, written or locked) and, on each
:meth:`StoreWatcher.poll`, first asks SQLite whether anything was committed since
(``PRAGMA data_version``, one pragma); only then does it read the history rows after
the last batch it has, the error profiles (``history.error``) after the last one it has,
the events after the last id it has, and the last batch of the entries whose counter
moved. The error profiles of a long campaign are thinned as they come (:class:`EntryView`),
so that what is kept stays bounded however many batches the store holds. Every statement
is its own read transaction, so no read lock is held between polls and the writer's
checkpoints are never held back.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np

from .._arrays import integer
from ..exceptions import StoreError
from ..store import Event, LearningStore
from .data import MARKS

__all__ = ["EntryView", "StoreWatcher"]

#: Error profiles read per query (a first read of a long campaign takes several).
_PAGE = 4096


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
    profile_k : numpy.ndarray
        Batches whose error profile (:meth:`~cascade_ilc.store.LearningStore.errors`) is
        kept: every ``stride``-th from the first batch with a profile, and the latest.
    profiles : numpy.ndarray
        ``(len(profile_k), B)`` float32: their profiles.
    edges : numpy.ndarray or None
        The profiles' ``B + 1`` bin edges in samples (``None`` before the first).
    stride : int
        Batches between kept profiles: doubled whenever more than the watcher's
        ``profiles`` would be kept, so the whole campaign stays covered.
    seen : collections.deque
        ``(k, y_r - y_0)`` of the batches seen while watching, the latest ``buffer``
        (the heat map of a store without profiles, schema version 2 or older).
    """

    name: str
    design: dict[str, Any]
    k: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sae: np.ndarray = field(default_factory=lambda: np.zeros(0))
    batches: int = 0
    stopped: dict[str, Any] | None = None
    last: tuple[int, np.ndarray, np.ndarray] | None = None
    profile_k: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    profiles: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))
    edges: np.ndarray | None = None
    stride: int = 1
    seen: deque = field(default_factory=deque)

    def keep_profiles(self, k: np.ndarray, profiles: np.ndarray, edges: np.ndarray, most: int):
        """Add the profiles of later batches, then thin to at most ``most`` (``>= 2``).

        Kept are the batches ``k0 + i * stride`` (``k0`` the first batch with a profile)
        and the latest one; ``stride`` doubles until at most ``most`` remain.

        Parameters
        ----------
        k : numpy.ndarray
            Batches, increasing, after the last one kept.
        profiles : numpy.ndarray
            ``(len(k), B)``: their profiles.
        edges : numpy.ndarray
            Their bin edges.
        most : int
            Bound on the profiles kept.
        """
        if not k.size:
            return
        if self.edges is None:
            self.profiles = np.zeros((0, profiles.shape[1]), dtype=np.float32)
        self.edges = edges
        ks = np.concatenate([self.profile_k, k])
        ps = np.concatenate([self.profiles, profiles])
        while True:
            on = (ks - ks[0]) % self.stride == 0
            on[-1] = True  # the latest batch is always shown
            ks, ps = ks[on], ps[on]
            if ks.size <= most:
                break
            self.stride *= 2
        self.profile_k, self.profiles = ks, ps


class StoreWatcher:
    """Incremental read-only view of a learning store.

    Parameters
    ----------
    path : str or os.PathLike
        The store. It may not exist yet, or not be a store yet: :meth:`poll` keeps
        trying and says why in :attr:`error`.
    buffer : int, optional
        Batches whose signals are kept per entry for the heat map of a store without
        error profiles (schema version 2 or older keeps only the last batch's signals).
    profiles : int, optional
        Bound on the error profiles kept per entry (``>= 2``; thinned evenly over the
        whole campaign, :meth:`EntryView.keep_profiles`).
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
    error : str or None
        Why the store could not be read at the last poll.
    polls, reads : int
        Polls made, and polls that found something new and read it.
    """

    def __init__(
        self,
        path: str | PathLike,
        *,
        buffer: int = 200,
        max_events: int = 2000,
        profiles: int = 400,
    ):
        for name, value, least in (
            ("buffer", buffer, 1),
            ("max_events", max_events, 1),
            ("profiles", profiles, 2),
        ):
            integer(name, value, StoreError, minimum=least)
        self.path = path
        self.buffer = buffer
        self.profiles = profiles
        self.entries: dict[str, EntryView] = {}
        self.marks: deque[Event] = deque(maxlen=max_events)
        self.timing: dict[str, deque[Event]] = {}
        self.recent: deque[Event] = deque(maxlen=max_events)
        self.campaign: dict[str, Any] | None = None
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
            while True:  # in pages, so that a long campaign's first read stays bounded
                after = int(view.profile_k[-1]) if view.profile_k.size else 0
                page = st.errors(name, after=after, limit=_PAGE)
                view.keep_profiles(page.k, page.profiles, page.edges, self.profiles)
                if len(page) < _PAGE:
                    break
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
