"""The call order of one batch: ``start_batch``, ``step`` / ``observe_inner``, ``end_batch``."""

from __future__ import annotations

from ..exceptions import CallOrderError


class CallOrder:
    """The call order of one batch, which raises :class:`CallOrderError` when broken.

    ``start_batch``, then ``step`` / ``observe_inner`` per sample, then ``end_batch``
    (docs/conventions.md, "Signals and time").
    """

    __slots__ = ("needs_inner", "phase", "t")

    def __init__(self, needs_inner: bool):
        self.needs_inner = needs_inner
        self.phase, self.t = "idle", -1  # phase: "idle", "y0" (next: step) or "y1"

    def begin(self, k: int) -> None:
        if self.phase != "idle":
            raise CallOrderError(f"batch {k} is in progress: call end_batch() first")
        self.phase, self.t = "y0", -1

    def next_sample(self, T: int, k: int) -> int:
        """The sample a ``step()`` call is for (raises when it is not its turn)."""
        if self.phase == "y0" and self.t < T:
            return self.t + 1
        if self.phase == "idle":
            raise CallOrderError("call start_batch() before step()")
        if self.phase == "y1" and self.needs_inner:
            raise CallOrderError(
                f"observe_inner() for t={self.t} must be called before the next step()"
            )
        if self.t >= T:
            raise CallOrderError(f"batch {k} has T + 1 = {T + 1} samples: call end_batch()")
        return self.t + 1

    def samples(self) -> int:
        """Number of complete samples so far."""
        return self.t + (0 if self.phase == "y1" and self.needs_inner else 1)

    def idle(self, k: int, what: str) -> None:
        """Refuse ``what`` while a batch is in progress."""
        if self.phase != "idle":
            raise CallOrderError(f"batch {k} is in progress: {what} between batches")

    def inner(self) -> int:
        """The sample an ``observe_inner()`` call is for (raises when it is not its turn)."""
        if self.phase != "y1":
            raise CallOrderError("observe_inner() must follow step() within a sample")
        return self.t

    def applied(self) -> int:
        """The sample a ``report_applied()`` call is for (raises outside a sample)."""
        if self.phase == "idle" or self.t < 0:
            raise CallOrderError("report_applied() must follow step() within a sample")
        return self.t

    def close(self, T: int, k: int) -> None:
        """End batch ``k`` of ``T + 1`` samples (raises unless every sample was given)."""
        if self.phase == "idle":
            raise CallOrderError(
                f"end_batch() closes a batch in progress; batch {k} has not been started "
                "(call start_batch() first; end_batch() once per batch)"
            )
        if self.t != T or self.samples() != T + 1:
            raise CallOrderError(f"batch {k} is incomplete: {self.t + 1} of {T + 1} samples given")
        self.phase = "idle"

    def abort(self) -> int:
        """End the batch in progress early; the number of its complete samples."""
        if self.phase == "idle":
            raise CallOrderError("abort_batch() needs a batch in progress: call start_batch()")
        samples = self.samples()
        self.phase = "idle"
        return samples
