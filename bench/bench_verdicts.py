"""Verdicts over 10^5 - 10^6 batches (issue 13): the long run of the batch map against the engine.

For each case the analysis (:mod:`cascade_ilc.long_run`, from the batch map alone) gives a
verdict, a growth rate with its bounds, the best batch and the batch where the SAE leaves
twice its best (diverging) or settles within 1 % of its limit (converging). The compiled
engine then runs the same noise-free loop for ``K`` batches, and the bench prints both side
by side, with the growth per batch the simulation shows over its last half.

Quick mode (``make bench``): at most ``QUICK`` = 2 x 10^5 batches (the two cases of 10^6
are cut, past their horizons); ``--full`` the sizes of ``LONG``. Run standalone with
``python bench/bench_verdicts.py [--full]`` or through ``make bench``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_long_run import CASES, PAPER, paper_exact, simulated

import cascade_ilc.analysis._batch as _batch
from cascade_ilc.analysis import analyze
from cascade_ilc.design import design_cascade

#: The tests' cases, run longer, and the long ones kept out of the tests.
LONG = {
    **{name: (*case[:3], max(case[3], 100_000)) for name, case in CASES.items()},
    "rate 1-5e-5": (*paper_exact(40, 3, 3, 52.8446), 1_000_000),
    "rate 1+1.5e-5": (*paper_exact(40, 3, 3, 3000.0), 1_000_000),
    "paper T=200 (issue)": (design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0), PAPER.plant,
                            PAPER.reference, 20_000),
    "exact N=10 T=200 (issue)": (*paper_exact(200, 10, 2, 100.0), 100_000),
}  # fmt: skip
#: Batches at most in quick mode.
QUICK = 200_000


def _measured(s: np.ndarray, v) -> dict:
    K = s.size
    fin = np.isfinite(s)
    last = int(np.flatnonzero(fin)[-1]) if fin.any() else 0
    best = int(np.argmin(np.where(fin, s, np.inf)))
    out = {"best_sae": float(s[best]), "best_batch": best + 1, "last_sae": float(s[last])}
    if v.kind == "diverges across batches":
        over = np.flatnonzero(fin & (s > 2 * s[best]) & (np.arange(K) > best))
        out["horizon_batch"] = int(over[0]) + 1 if over.size else None
        a, b = last // 2, last
        out["growth"] = math.exp(math.log(s[b] / s[a]) / (b - a)) if b > a else math.nan
    elif v.sae_limit is not None:
        tol = max(0.01 * v.sae_limit, 1e-4 * s[0])
        outside = np.flatnonzero(np.abs(s - v.sae_limit) > tol)
        out["horizon_batch"] = int(outside[-1]) + 2 if outside.size else 1
    return out


def _timed_analyze(design, plant, ref) -> tuple:
    """:func:`analyze` (50 batches) and the seconds of its long-run squaring chain."""
    inner, spent = _batch.long_run, []

    def timed(*args, **kwargs):
        t = time.perf_counter()
        out = inner(*args, **kwargs)
        spent.append(time.perf_counter() - t)
        return out

    _batch.long_run = timed
    try:
        return analyze(design, plant, ref, batches=50).verdict, sum(spent)
    finally:
        _batch.long_run = inner


def run(full: bool = False) -> dict:
    """Every case: the verdict and its figures beside the simulation's.

    Parameters
    ----------
    full : bool, optional
        The batches of ``LONG``; otherwise at most ``QUICK``.
    """
    figures = {"mode": "full" if full else "quick"}
    print(
        f"mode: {figures['mode']} (after 'sim growth': batches, analysis s, simulation s, "
        "and the long run's squaring chain s, inside the analysis)"
    )
    head = ["case", "verdict", "rate", "±", "horizon", "sim", "best", "sim best", "sim growth"]
    widths = [-26, -12, 14, 9, 9, 9, 11, 11, 13]
    print(
        "".join(f"{h:<{-w}}" if w < 0 else f"{h:>{w}}" for h, w in zip(head, widths, strict=True))
    )
    for name, (design, plant, ref, K) in LONG.items():
        K = K if full else min(K, QUICK)
        t0 = time.perf_counter()
        v, chain_s = _timed_analyze(design, plant, ref)
        t1 = time.perf_counter()
        s = simulated(design, plant, ref, K)
        t2 = time.perf_counter()
        m = _measured(s, v)
        figures[name] = {
            "verdict": v.kind,
            "growth_rate": v.growth_rate,
            "growth_rate_low": v.growth_rate_low,
            "growth_rate_high": v.growth_rate_high,
            "precision": v.precision,
            "horizon_batch": v.horizon_batch,
            "best_sae": v.best_sae,
            "worst_transient": v.worst_transient,
            "worst_transient_batch": v.worst_transient_batch,
            "simulated": m,
            "batches": K,
            "analysis_s": t1 - t0,
            "long_run_s": chain_s,
            "simulation_s": t2 - t1,
        }
        kind = "diverges" if v.kind.startswith("diverges") else v.kind
        bound = 0.5 * (v.growth_rate_high - v.growth_rate_low)
        print(
            f"{name:<26}{kind:<12}{v.growth_rate:>14.9f}{bound:>9.1e}"
            f"{v.horizon_batch or '-':>9}{m.get('horizon_batch') or '-':>9}"
            f"{v.best_sae:>11.4g}{m['best_sae']:>11.4g}{m.get('growth', math.nan):>13.9f}"
            f"{K:>9}{t1 - t0:>7.1f}{t2 - t1:>7.1f}{chain_s:>7.2f} {v.precision}",
            flush=True,
        )
    return figures


if __name__ == "__main__":
    run(full="--full" in sys.argv)
