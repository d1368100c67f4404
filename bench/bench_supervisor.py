"""The supervisor on long noisy runs (issue 13 targets).

1. The paper's unfiltered Solution 2 (diverging: growth rate ~1.004 per batch) over 20,000
   noisy batches (the paper's noise, seed 1) through ``simulate`` (compiled, one batch at
   a time for the supervisor) with the default ``[supervisor]`` (freeze at 1.5x the best trend): the
   batch it is frozen at, the largest trend before (target: below 2x the best) and after
   (target: within 1.5x of the best).
2. False alarms: the same design with a learning filter at 1.47 rad/sample (converging)
   over 10^4 noisy batches for 20 seeds (the compiled engine), judged by the same
   thresholds: actions per run (target: none).

Quick mode (``make bench``): 2,000 noisy batches step by step and 4 seeds of 10^4 batches;
``--full`` runs the sizes above. Run standalone with ``python bench/bench_supervisor.py``
(quick) or ``python bench/bench_supervisor.py --full``, or through ``make bench``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from cascade_ilc.controllers import IntegratedController
from cascade_ilc.engine import DisturbanceDraw
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.scenarios import make_design, paper_scenario
from cascade_ilc.simulation import Disturbances, simulate, simulate_ensemble
from cascade_ilc.supervisor import Supervisor, SupervisorSettings

PAPER = paper_scenario()
BATCHES = 20_000
QUICK_BATCHES = 2_000
FALSE_ALARM_BATCHES = 10_000
SEEDS = tuple(range(100, 120))
QUICK_SEEDS = SEEDS[:4]


def _trend(sae: np.ndarray, w: int) -> np.ndarray:
    return np.array([np.median(sae[max(0, j - w + 1) : j + 1]) for j in range(sae.size)])


def frozen_run(batches: int = BATCHES) -> dict:
    """Target 1: the unfiltered design frozen near its best."""
    settings = SupervisorSettings()
    sup = Supervisor(settings)
    dist = Disturbances.draw(PAPER.disturbances, batches, PAPER.T, 1)
    start = time.perf_counter()
    res = simulate(
        IntegratedController(make_design(PAPER, "solution2"), PAPER.reference),
        PAPER.plant,
        dist,
        supervisor=sup,
    )
    took = time.perf_counter() - start
    sae = np.asarray(res.sae)
    trend = _trend(sae, settings.window)
    acts = [(a.k, a.kind) for a in res.supervisor_actions]
    freeze = next((a for a in res.supervisor_actions if a.kind == "freeze"), None)
    out = {"batches": batches, "actions": acts, "seconds": took}
    if freeze is not None:
        best, b, k = freeze.detail["best"], freeze.detail["best_batch"], freeze.k
        after = trend[k + settings.window :]
        out.update(
            best_trend=best,
            best_batch=b,
            frozen_at=k,
            max_trend_before_over_best=float(np.max(trend[b - 1 : k]) / best),
            max_trend_after_over_best=float(np.max(after) / best),
            max_batch_after_over_best=float(np.max(sae[k:]) / best),
            mean_after=float(np.mean(sae[k:])),
        )
    print(f"paper unfiltered, {batches} noisy batches, step by step ({took:.0f} s): {out}")
    if freeze is None:
        print("  frozen: NOT frozen (target: frozen near the best)")
    else:
        before, after = out["max_trend_before_over_best"], out["max_trend_after_over_best"]
        print(
            f"  largest trend before the freeze {before:.3f}x the best (target < 2: "
            f"{'met' if before < 2 else 'NOT met'}), after {after:.3f}x (target <= 1.5: "
            f"{'met' if after <= 1.5 else 'NOT met'})"
        )
    return out


def false_alarms(seeds: tuple[int, ...] = SEEDS) -> dict:
    """Target 2: no action on a converging design."""
    design = replace(make_design(PAPER, "solution2"), learning_filter=LearningFilter(1.47, 2))
    draw = DisturbanceDraw(PAPER.disturbances, FALSE_ALARM_BATCHES, seeds=seeds)
    res = simulate_ensemble(
        IntegratedController(design, PAPER.reference), PAPER.plant, draw, keep="sae"
    )

    class Still:  # the SAE alone decides (drift not watched)
        class memory:
            u = np.zeros(1)

        def state(self):
            return None

    counts, worst = [], []
    for sae in np.asarray(res.sae):
        sup = Supervisor(SupervisorSettings())
        n = 0
        for k, value in enumerate(sae, start=1):
            n += sup.after_batch(Still(), k, value) is not None
        counts.append(n)
        tr = _trend(sae, 25)[25:]
        worst.append(float(np.max(tr) / np.min(tr)))
    out = {
        "runs": len(seeds),
        "batches": FALSE_ALARM_BATCHES,
        "actions": counts,
        "runs_with_action": int(np.sum(np.array(counts) > 0)),
        "largest_trend_over_best": max(worst),
    }
    print(f"false alarms, converging design, {len(seeds)} seeds x {FALSE_ALARM_BATCHES}: {out}")
    bad = out["runs_with_action"]
    print(f"  runs with an action: {bad} (target 0: {'met' if bad == 0 else 'NOT met'})")
    return out


def run(full: bool = False) -> dict:
    """Both targets, at the issue's sizes when ``full`` (else the quick sizes)."""
    return {
        "mode": "full" if full else "quick",
        "false_alarms": false_alarms(SEEDS if full else QUICK_SEEDS),
        "frozen": frozen_run(BATCHES if full else QUICK_BATCHES),
    }


if __name__ == "__main__":
    import sys

    run(full="--full" in sys.argv)
