"""Cost of a constrained step against the unconstrained one (issue 5, item 1).

Runs the step-by-step API (``step`` + ``observe_inner``) on the paper's scenario
(S = 2) and on a three-stage chain, with and without constraints, and times every
sample. Constrained samples are grouped by how their move was obtained
(:class:`~cascade_ilc.constraints.ConstraintStatus`): ``FREE`` (bounds inactive, the
solver skipped) and ``SOLVED`` (a QP solved). Run standalone with
``python bench/bench_constraints.py`` or through ``make bench``.
"""

from __future__ import annotations

import time

import numpy as np

from cascade_ilc.constraints import Bounds, Constraints, ConstraintStatus
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances

BATCHES = 10


def _timed_campaign(ctrl, plant, dist):
    """Seconds per sample and the sample's constraint status, over every batch."""
    times, status = [], []
    for j in range(dist.batches):
        ctrl.start_batch()
        plant.start_batch()
        for t in range(ctrl.T + 1):
            d = dist.d[:, j, t]
            y = plant.measure(d)
            start = time.perf_counter()
            u = ctrl.step(y)
            times.append(time.perf_counter() - start)
            ctrl.observe_inner(plant.apply(u, d))
        status.append(ctrl.constraint_status)
        ctrl.end_batch()
    return np.array(times), np.concatenate(status)


def _cases():
    sc = paper_scenario()
    w = sc.design
    paper = design_cascade(sc.model, w.N, w.M, w.alpha, w.beta, w.gamma)
    chain = Cascade(
        (
            SubProcess([1, -0.9], [0, 0.5, 0.1]),
            SubProcess([1, -0.7], [0, 0.8]),
            SubProcess([1, -0.5, 0.06], [1, 0.2]),
        )
    )
    chain_design = design_cascade(chain, 6, 2, alpha=1.0, beta=[[2.0], [1.0]], gamma=20.0)
    T = sc.T
    chain_ref = np.where(np.arange(T + 1) < 100, 1.0, 2.5)
    return [
        (
            "paper S=2 (N=5, M=2)",
            paper,
            sc.reference,
            sc.plant,
            Disturbances.draw(sc.disturbances, BATCHES, T, seed=0),
            Constraints(
                u=Bounds(-1e6, 1e6), rate=Bounds(-1e6, 1e6), outputs={1: Bounds(upper=1e6)}
            ),
            Constraints(
                u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), outputs={1: Bounds(upper=35.0)}
            ),
        ),
        (
            "chain S=3 (N=6, M=2)",
            chain_design,
            chain_ref,
            chain,
            Disturbances.zeros(BATCHES, T, stages=3),
            Constraints(u=Bounds(-1e6, 1e6), outputs={1: Bounds(upper=1e6), 2: Bounds(upper=1e6)}),
            Constraints(
                u=Bounds(-0.005, 0.12),
                rate=Bounds(-0.03, 0.03),
                outputs={1: Bounds(upper=0.7), 2: Bounds(0.0, 0.3)},
            ),
        ),
    ]


def run() -> dict:
    """Time the three kinds of step; print a table; return the numbers (microseconds).

    Returns
    -------
    dict
        Per case: median microseconds per step of the unconstrained controller, of
        constrained samples whose bounds were inactive (``FREE``) and of samples that
        solved a QP (``SOLVED``), the share of such samples, and the ratios.
    """
    out = {}
    print(
        f"{'case':24s} {'unconstr. us':>13s} {'inactive us':>12s} {'active us':>10s} "
        f"{'active share':>13s} {'inactive x':>11s} {'active x':>9s}"
    )
    for name, design, ref, plant_model, dist, loose, tight in _cases():
        plant = CascadePlant(plant_model)
        free_t, _ = _timed_campaign(IntegratedController(design, ref), plant, dist)
        loose_t, loose_s = _timed_campaign(
            IntegratedController(design, ref, constraints=loose), plant, dist
        )
        tight_t, tight_s = _timed_campaign(
            IntegratedController(design, ref, constraints=tight), plant, dist
        )
        base = float(np.median(free_t)) * 1e6
        inactive = (
            float(np.median(np.concatenate([loose_t, tight_t[tight_s == ConstraintStatus.FREE]])))
            * 1e6
        )
        solved = tight_s == ConstraintStatus.SOLVED
        active = float(np.median(tight_t[solved])) * 1e6 if solved.any() else float("nan")
        row = {
            "unconstrained_us": base,
            "inactive_us": inactive,
            "active_us": active,
            "active_share": float(solved.mean()),
            "dropped_share": float((tight_s >= ConstraintStatus.OUTPUTS_DROPPED).mean()),
            "inactive_ratio": inactive / base,
            "active_ratio": active / base,
            "samples": int(free_t.size),
        }
        assert np.all(loose_s == ConstraintStatus.FREE)
        out[name] = row
        print(
            f"{name:24s} {base:13.1f} {inactive:12.1f} {active:10.1f} "
            f"{row['active_share']:13.2f} {row['inactive_ratio']:11.2f} "
            f"{row['active_ratio']:9.2f}"
        )
    for name, row in out.items():  # issue 10, item 4: each figure beside its target
        active, ratio = row["active_us"], row["inactive_ratio"]
        print(
            f"  {name}: active bounds {active:.1f} us per step (target <= 30: "
            f"{'met' if active <= 30 else 'NOT met'}), inactive {ratio:.2f}x the "
            f"unconstrained step (target <= 1.5: {'met' if ratio <= 1.5 else 'NOT met'})"
        )
    return out


if __name__ == "__main__":
    run()
