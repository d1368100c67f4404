"""The signals a step-by-step controller remembers: the current batch and the previous one.

Rows ``0..S-1`` are the outputs ``y_0..y_{S-1}`` (outermost first), row ``S`` is ``u``.
Columns are samples, after ``pad`` zero columns for ``t < 0`` (every batch starts from
rest, docs/conventions.md). Each batch is kept twice: as numpy arrays (``cur``, ``prev``, for
windows read by the matrix forms) and as lists of floats (``cl``, ``pl`` and the batch
increments ``dk = cur - prev``, for the collapsed law's few float terms per sample).
:meth:`SignalMemory.set` writes the lists, and the arrays too when ``eager``;
otherwise the current batch's array is brought up to date when it is read.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SignalMemory"]


class SignalMemory:
    """Two batches of ``rows`` signals over ``t = 0..T``, zero before ``t = 0``.

    Parameters
    ----------
    rows : int
        Number of signal rows (``S + 1``: the outputs, then ``u``).
    T : int
        Last sample index.
    pad : int
        Number of zero columns before ``t = 0`` (the longest window read, plus one).
    eager : bool, optional
        Write every value to the arrays at once (for a law that reads them at every
        sample); by default :attr:`cur` is written from the lists when it is read.
    """

    def __init__(self, rows: int, T: int, pad: int, eager: bool = True):
        self.pad, self.T, self.eager = pad, T, eager
        size = pad + T + 1
        self._cur = np.zeros((rows, size))
        self._stale = False
        self.prev = np.zeros((rows, size))
        # what reload() and clear() make of these zeros, written out (much cheaper)
        self.pl = [[0.0] * size for _ in range(rows)]
        self.cl = [[0.0] * size for _ in range(rows)]
        self.dk = [[-0.0] * size for _ in range(rows)]

    @property
    def cur(self) -> np.ndarray:
        """The current batch as an array (brought up to date from the lists)."""
        if self._stale:
            self._cur[:] = self.cl
            self._stale = False
        return self._cur

    def clear(self) -> None:
        """Start a new batch: every current signal is zero (so ``Δk = -prev``)."""
        self._cur[:] = 0.0
        self._stale = False
        size = self.cur.shape[1]
        self.cl = [[0.0] * size for _ in self.pl]
        self.dk = [[-x for x in row] for row in self.pl]

    def reload(self) -> None:
        """Take ``prev`` afresh (after it was written as an array: a filter, a restore)."""
        self.pl = self.prev.tolist()

    def set(self, row: int, t: int, x: float) -> None:
        """Store ``x`` as signal ``row`` at sample ``t`` of the current batch.

        Parameters
        ----------
        row : int
            Signal row.
        t : int
            Sample index.
        x : float
            The value.
        """
        p = self.pad + t
        self.cl[row][p] = x
        self.dk[row][p] = x - self.pl[row][p]
        if self.eager:
            self._cur[row, p] = x
        else:
            self._stale = True

    def unset(self, row: int, t: int) -> None:
        """Forget signal ``row`` at sample ``t`` of the current batch (as after :meth:`clear`).

        Parameters
        ----------
        row : int
            Signal row.
        t : int
            Sample index.
        """
        self.set(row, t, 0.0)
        self.dk[row][self.pad + t] = -self.pl[row][self.pad + t]  # -prev, as after clear()

    def swap(self) -> None:
        """Make the current batch the previous one (at the end of a batch)."""
        self.prev, self._cur = self.cur, self.prev
        self.pl = self.cl

    def splice(self, samples: int) -> None:
        """Make samples ``0..samples-1`` of the current batch part of the previous one.

        Parameters
        ----------
        samples : int
            How many leading samples to take over.
        """
        stop = self.pad + samples
        self.prev[:, :stop] = self.cur[:, :stop]
        self.reload()

    def held(self, row: int, extra: int) -> np.ndarray:
        """``prev[row](0..T)`` followed by ``extra`` copies of its value at ``T``.

        Parameters
        ----------
        row : int
            Signal row.
        extra : int
            Number of samples beyond ``T`` (the horizon ``N``).

        Returns
        -------
        numpy.ndarray
            Length ``T + 1 + extra``.
        """
        sig = self.prev[row, self.pad :]
        return np.concatenate([sig, np.full(extra, sig[-1])])

    def win(self, sig: np.ndarray, last: int, count: int) -> np.ndarray:
        """``sig(last-count+1 .. last)`` of one padded row, oldest first.

        Parameters
        ----------
        sig : numpy.ndarray
            A padded row of ``cur`` or ``prev``.
        last : int
            Newest sample.
        count : int
            Window length.

        Returns
        -------
        numpy.ndarray
            A view, length ``count``.
        """
        stop = self.pad + last + 1
        return sig[stop - count : stop]

    def dk_window(self, row: int, last: int, count: int) -> np.ndarray:
        """Batch increment ``Δk f(last-count+1 .. last)`` of signal ``row``.

        Parameters
        ----------
        row : int
            Signal row.
        last : int
            Newest sample.
        count : int
            Window length.

        Returns
        -------
        numpy.ndarray
            Length ``count``.
        """
        return self.win(self.cur[row], last, count) - self.win(self.prev[row], last, count)

    def dkdt(self, row: int, last: int, count: int) -> np.ndarray:
        """``ΔkΔt f(last-count+1 .. last)`` of signal ``row`` (``u`` for the law).

        Parameters
        ----------
        row : int
            Signal row.
        last : int
            Newest sample.
        count : int
            Window length.

        Returns
        -------
        numpy.ndarray
            Length ``count``.
        """
        return np.diff(self.dk_window(row, last, count + 1))
