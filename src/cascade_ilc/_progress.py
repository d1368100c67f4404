"""Progress of long runs, on stderr: a bar on a terminal, a plain line every few seconds otherwise.

A campaign logged to a file (or run by a service) has no terminal: a bar would print
nothing useful there, so :class:`Progress` writes a line such as ::

    campaign: batch 1200/20000 (6%), SAE 412.7, 18.3 batch/s, about 17 min left

every :data:`INTERVAL` seconds instead. On a terminal it shows a tqdm bar.
"""

from __future__ import annotations

import math
import sys
import time
from typing import IO, Any

__all__ = ["INTERVAL", "Progress"]

#: Seconds between two plain progress lines (when stderr is not a terminal).
INTERVAL = 5.0


def _tqdm(**kwargs: Any) -> Any:
    """A tqdm bar, imported only when one is shown (tqdm.auto loads asyncio)."""
    from tqdm.auto import tqdm

    return tqdm(**kwargs)


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class Progress:
    """Count the steps of a long run and show how far it is.

    Parameters
    ----------
    total : int
        Number of steps (batches, runs, analyses).
    desc : str
        What runs, first word of every line (``"campaign"``, ``"analyze"``).
    unit : str, optional
        What a step is (``"batch"``).
    enabled : bool, optional
        Show anything at all (default ``True``).
    stream : file-like, optional
        Where to write; ``sys.stderr`` by default.
    interval : float, optional
        Seconds between plain lines, :data:`INTERVAL` by default.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        unit: str = "batch",
        enabled: bool = True,
        stream: IO[str] | None = None,
        interval: float | None = None,
    ):
        self.total, self.desc, self.unit = max(int(total), 0), desc, unit
        self.done = 0
        self._stream = sys.stderr if stream is None else stream
        self._interval = INTERVAL if interval is None else float(interval)
        self._start = self._last = time.monotonic()
        self._sae: float | None = None
        self._enabled = bool(enabled) and self.total > 0
        tty = self._enabled and getattr(self._stream, "isatty", lambda: False)()
        self._bar = None
        if tty:
            self._bar = _tqdm(total=self.total, desc=desc, unit=unit, file=self._stream)

    def update(self, n: int = 1, *, sae: float | None = None) -> None:
        """Count ``n`` more steps done; ``sae``: the SAE (50) of the last batch, if any.

        Parameters
        ----------
        n : int, optional
            Steps just done.
        sae : float, optional
            Shown beside the count.
        """
        self.done += n
        if sae is not None:
            self._sae = float(sae)
        if self._bar is not None:
            if sae is not None:
                self._bar.set_postfix_str(f"SAE {sae:.4g}", refresh=False)
            self._bar.update(n)
            return
        now = time.monotonic()
        if self._enabled and now - self._last >= self._interval:
            self._last = now
            self._line(now)

    def line(self) -> str:
        """The plain progress line, as written when stderr is not a terminal.

        Returns
        -------
        str
            Steps done of the total, the last SAE, the rate and the time left.
        """
        return self._text(time.monotonic())

    def _text(self, now: float) -> str:
        elapsed = max(now - self._start, 1e-9)
        rate = self.done / elapsed
        parts = [f"{self.desc}: {self.unit} {self.done}/{self.total} "
                 f"({100 * self.done / max(self.total, 1):.0f}%)"]  # fmt: skip
        if self._sae is not None:
            parts.append(f"SAE {self._sae:.4g}" if math.isfinite(self._sae) else "SAE diverged")
        parts.append(f"{rate:.3g} {self.unit}/s")
        if 0 < self.done < self.total and rate > 0:
            parts.append(f"about {_duration((self.total - self.done) / rate)} left")
        return ", ".join(parts)

    def _line(self, now: float) -> None:
        try:
            print(self._text(now), file=self._stream, flush=True)
        except (OSError, ValueError):  # a closed stderr stops the lines, not the run
            self._enabled = False

    def close(self) -> None:
        """End the bar, or write a last line if lines were written."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self._enabled and self._last > self._start:
            self._line(time.monotonic())
        self._enabled = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
