"""The verdict: converges, diverges in time or across batches, or marginal."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exceptions import NumericalError
from ..long_run import LongRun
from ._batch import BatchDirection
from ._frequency import LearningGain
from ._time import TIME_TOL, TimeDirection

__all__ = ["BATCH_TOL", "VERDICTS", "Verdict"]


#: The four verdicts, in the order they are decided.
VERDICTS = ("diverges in time", "marginal", "diverges across batches", "converges")


#: Spectral radius within this distance of 1 (beyond its error estimate) is marginal.
BATCH_TOL = 1e-6


#: Exceptions of a numerical method (not of the input): they mark one grid point or plant.
_NUMERICAL = (NumericalError, np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError)


@dataclass(frozen=True)
class Verdict:
    """Will it converge: the answer and the figures behind it.

    Attributes
    ----------
    kind : str
        One of :data:`VERDICTS`.
    reason : str
        One sentence with the deciding numbers.
    time_radius : float
        Largest within-batch pole modulus.
    spectral_radius : float
        Of ``Φ`` on its learning part.
    spectral_radius_error : float
        Estimate of its rounding error.
    norm : float
        ``||Φ||_2`` on the learning part (< 1: monotonic convergence).
    transient_growth : float
        ``max_k ||Φ^k||_2`` over the first ``batches`` batches.
    batches : int
        ``K`` of ``transient_growth``.
    norm_growth : float
        Growth of ``||Φ^k||`` per batch over the last quarter of the ``K`` batches.
    learning_gain_peak : float
        Largest long-batch learning gain ``max_ω |G(ω)|``.
    sae_limit : float or None
        Converged SAE (50), when it converges.
    invisible_modes : int
        Modes left out of the spectral radius: invisible inputs plus unlearned samples.
    input_drift : float
        Drift per batch of the invisible inputs at the limit.
    growth_rate : float
        Growth rate of the error per batch in the long run (repeated squaring of the
        batch map, :mod:`cascade_ilc.long_run`), NaN when the batch is not finite.
    growth_rate_low, growth_rate_high : float
        Bounds on it: proven (rounding included), or estimated where the reason says so
        (:attr:`cascade_ilc.long_run.LongRun.proven`); "marginal" only when 1 lies between.
    precision : str
        Arithmetic of those bounds (``"double"``, ``"double-double"``, ``""`` if none).
    worst_transient : float
        ``max_k ||Φ^k||_2`` over all batches (NaN without the norms).
    worst_transient_batch : int
        Where it is reached.
    horizon_batch : int or None
        Converging: the batch from which the noise-free SAE stays within 1 % of its
        limit. Diverging: the first batch after the best one where it exceeds twice the
        best. ``None`` otherwise.
    best_sae : float
        Smallest noise-free SAE over all batches.
    """

    kind: str
    reason: str
    time_radius: float
    spectral_radius: float
    spectral_radius_error: float
    norm: float
    transient_growth: float
    batches: int
    norm_growth: float
    learning_gain_peak: float
    sae_limit: float | None
    invisible_modes: int
    input_drift: float
    growth_rate: float = math.nan
    growth_rate_low: float = math.nan
    growth_rate_high: float = math.nan
    precision: str = ""
    worst_transient: float = math.nan
    worst_transient_batch: int = 0
    horizon_batch: int | None = None
    best_sae: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """The verdict as JSON-ready data (non-finite numbers as ``None``).

        Returns
        -------
        dict of str to Any
            Every field.
        """
        return {k: _json(v) for k, v in self.__dict__.items()}


def _json(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _rate_text(lr: LongRun) -> str:
    return (
        f"growth rate {lr.rate:.10g} per batch, in [{lr.rate_low:.10g}, {lr.rate_high:.10g}] "
        f"({lr.precision}{'' if lr.proven else ', estimated'}, powers to batch 2^{lr.doublings})"
    )


def _decide(time: TimeDirection, batch: BatchDirection, freq: LearningGain, K: int) -> Verdict:
    """The verdict: within-batch poles first, then the long run of the batch map."""
    rho, err, lr = batch.spectral_radius, batch.spectral_radius_error, batch.long_run
    horizon = None
    if time.radius > 1.0 + TIME_TOL:
        kind = "diverges in time"
        reason = (
            f"a within-batch pole has modulus {time.radius:.6g} > 1: every batch grows like "
            f"{time.radius:.4g}^t (x{time.growth:.3g} over the batch)"
        )
    elif time.radius >= 1.0 - TIME_TOL:
        kind = "marginal"
        reason = f"a within-batch pole sits on the unit circle (|p| = {time.radius:.12g})"
    elif not np.isfinite(rho) or lr is None:
        kind = "diverges in time"
        reason = "the batch map is not finite: the within-batch loop overflows"
    elif lr.decided == "diverges":
        kind = "diverges across batches"
        horizon = lr.horizon_batch
        reason = f"{_rate_text(lr)} > 1: the error grows without bound"
        if horizon is not None:
            reason += (
                f"; its SAE exceeds twice its best ({lr.best_sae:.4g}, batch {lr.best_batch}) "
                f"at batch {horizon}"
            )
    elif lr.decided == "converges" and batch.error_limit is not None:
        kind = "converges"
        horizon = lr.horizon_batch
        reason = f"{_rate_text(lr)} < 1; SAE limit {batch.sae_limit:.6g}"
        if horizon is not None:
            reason += f", within 1 % of it from batch {horizon}"
        if math.isfinite(lr.worst_transient):
            reason += (
                f"; max ||Φ^k|| over all batches {lr.worst_transient:.4g} "
                f"(batch {lr.worst_transient_batch})"
            )
        if batch.input_drift > 0:
            reason += f"; invisible inputs drift by {batch.input_drift:.3g} per batch"
    elif lr.decided == "converges":
        kind = "marginal"
        reason = (
            f"{_rate_text(lr)} < 1 on the learned part, but the unlearned directions of the "
            "error are driven at the limit: they ramp by the same amount every batch"
        )
    else:
        kind = "marginal"
        reason = f"{_rate_text(lr)}: 1 lies within these bounds"
    nan = math.nan
    return Verdict(
        kind=kind,
        reason=reason,
        time_radius=time.radius,
        spectral_radius=rho,
        spectral_radius_error=err,
        norm=batch.norm,
        transient_growth=batch.transient_growth,
        batches=K,
        norm_growth=batch.norm_growth,
        learning_gain_peak=freq.peak,
        sae_limit=batch.sae_limit if kind == "converges" else None,
        invisible_modes=len(batch.invisible_inputs) + len(batch.unlearned),
        input_drift=batch.input_drift,
        growth_rate=lr.rate if lr is not None else nan,
        growth_rate_low=lr.rate_low if lr is not None else nan,
        growth_rate_high=lr.rate_high if lr is not None else nan,
        precision=lr.precision if lr is not None else "",
        worst_transient=lr.worst_transient if lr is not None else nan,
        worst_transient_batch=lr.worst_transient_batch if lr is not None else 0,
        horizon_batch=horizon,
        best_sae=lr.best_sae if lr is not None else nan,
    )


def _failed(exc: BaseException) -> Verdict:
    """The verdict of a plant or grid point whose analysis failed numerically."""
    nan = math.nan
    return Verdict(
        kind="failed",
        reason=f"the analysis failed numerically: {type(exc).__name__}: {exc}",
        time_radius=nan,
        spectral_radius=nan,
        spectral_radius_error=nan,
        norm=nan,
        transient_growth=nan,
        batches=0,
        norm_growth=nan,
        learning_gain_peak=nan,
        sae_limit=None,
        invisible_modes=0,
        input_drift=nan,
    )
