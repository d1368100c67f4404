"""Cost of a constrained step against the unconstrained one (issue 10, item 4).

Runs the step-by-step API (``step`` + ``observe_inner``) on the paper's scenario
(S = 2) and on a three-stage chain, with and without constraints, and times every
``step`` call. Constrained samples are grouped by how their move was obtained
(:class:`~cascade_ilc.constraints.ConstraintStatus`): ``FREE`` (bounds inactive, the
solver skipped) and ``SOLVED`` (a QP solved). The kinds of run are interleaved
(A, B, C, A, B, C, ...) over ``ROUNDS`` rounds; each figure is the minimum over the
rounds of the round's median (this machine is shared: the minimum is the least
disturbed). ``engine.FastController``, while it exists, is timed beside the ordinary
controller.

:func:`whole_run` times a 1000-batch constrained run through ``simulate``, its bounds
rarely active, compiled (the kernel batch by batch, step by step where a bound acts)
against step by step (``engine="python"``). Run standalone with ``python
bench/bench_constraints.py`` or through ``make bench``.
"""

from __future__ import annotations

import time

import numpy as np

from cascade_ilc.constraints import Bounds, Constraints, ConstraintStatus
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate

BATCHES = 10
ROUNDS = 5
#: Batches of :func:`whole_run`.
WHOLE_BATCHES = 1000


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


def _kinds(design, ref, loose, tight):
    """Controllers to time, by name (FastController while the engine still has it)."""
    from cascade_ilc import engine

    kinds = {
        "unconstrained": lambda: IntegratedController(design, ref),
        "loose": lambda: IntegratedController(design, ref, constraints=loose),
        "tight": lambda: IntegratedController(design, ref, constraints=tight),
    }
    if hasattr(engine, "FastController"):
        kinds["fast"] = lambda: engine.FastController(design, ref)
    return kinds


def _round(kinds, plant_model, dist):
    """One round: every kind once; per kind the step times and statuses.

    ``"qp"`` holds the time of every QP of the tight run (``ConstrainedMove._solve``:
    the bounds on the moves, the test of the closed form, the solver and the test of its
    moves): the part of an active step that the constraints add beyond the check.
    """
    out, qp = {}, []

    def timed(solve):
        def wrapper(*args):
            start = time.perf_counter()
            v = solve(*args)
            qp.append(time.perf_counter() - start)
            return v

        return wrapper

    for name, make in kinds.items():
        ctrl = make()
        if name == "tight":
            move = ctrl._bounded.move
            move._solve = timed(move._solve)
        out[name] = _timed_campaign(ctrl, CascadePlant(plant_model), dist)
    out["qp"] = (np.array(qp), None)
    return out


def run() -> dict:
    """Time the kinds of step; print a table; return the numbers (microseconds).

    Returns
    -------
    dict
        Per case: microseconds per step (minimum over rounds of the median) of the
        unconstrained controller, of constrained samples whose bounds were inactive
        (``FREE``) and of samples that solved a QP (``SOLVED``), the share of such
        samples, the ratios, and FastController's step where it exists.
    """
    out = {}
    print(
        f"{'case':24s} {'unconstr. us':>13s} {'inactive us':>12s} {'active us':>10s} "
        f"{'active share':>13s} {'inactive x':>11s} {'active x':>9s} {'QP us':>6s} {'Fast us':>8s}"
    )
    for name, design, ref, plant_model, dist, loose, tight in _cases():
        kinds = _kinds(design, ref, loose, tight)
        best: dict[str, float] = {}
        for _ in range(ROUNDS):
            runs = _round(kinds, plant_model, dist)
            (loose_t, loose_s), (tight_t, tight_s) = runs["loose"], runs["tight"]
            assert np.all(loose_s == ConstraintStatus.FREE)
            solved = tight_s == ConstraintStatus.SOLVED
            figures = {
                "unconstrained_us": np.median(runs["unconstrained"][0]),
                "inactive_us": np.median(
                    np.concatenate([loose_t, tight_t[tight_s == ConstraintStatus.FREE]])
                ),
                "active_us": np.median(tight_t[solved]) if solved.any() else np.nan,
            }
            if runs["qp"][0].size:
                figures["qp_us"] = np.median(runs["qp"][0])
            if "fast" in runs:
                figures["fast_us"] = np.median(runs["fast"][0])
            for key, value in figures.items():
                best[key] = min(best.get(key, np.inf), float(value) * 1e6)
        base, inactive, active = best["unconstrained_us"], best["inactive_us"], best["active_us"]
        row = {
            **best,
            "active_share": float(solved.mean()),
            "dropped_share": float((tight_s >= ConstraintStatus.OUTPUTS_DROPPED).mean()),
            "inactive_ratio": inactive / base,
            "active_ratio": active / base,
            "samples": int(loose_t.size),
        }
        out[name] = row
        print(
            f"{name:24s} {base:13.1f} {inactive:12.1f} {active:10.1f} "
            f"{row['active_share']:13.2f} {row['inactive_ratio']:11.2f} "
            f"{row['active_ratio']:9.2f} {best.get('qp_us', float('nan')):6.1f} "
            f"{best.get('fast_us', float('nan')):8.1f}"
        )
    for name, row in out.items():  # issue 10, item 4: each figure beside its target
        active, ratio = row["active_us"], row["inactive_ratio"]
        print(
            f"  {name}: active bounds {active:.1f} us per step, of which the QP "
            f"{row.get('qp_us', float('nan')):.1f} us (target <= 30: "
            f"{'met' if active <= 30 else 'NOT met'}), inactive {ratio:.2f}x the "
            f"unconstrained step (target <= 1.5: {'met' if ratio <= 1.5 else 'NOT met'})"
        )
    out["whole run"] = whole_run()
    return out


def whole_run() -> dict:
    """A constrained run of the paper scenario, compiled against step by step.

    The design has a learning filter (cutoff 1.0, order 2), which keeps the loop
    stationary over the 1000 batches; ``u`` is bounded above by the 99.7th percentile
    of the unconstrained run's largest input per batch (hit in a few batches), the rate
    and ``y1`` loosely (every kind of bound is checked). Timed compiled, step by step,
    compiled (the minimum of the compiled runs).

    Returns
    -------
    dict
        Seconds of each path, their ratio, the batches in which a bound acted and the
        largest difference of the inputs.
    """
    sc = paper_scenario()
    w = sc.design
    design = design_cascade(
        sc.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=LearningFilter(1.0, 2)
    )
    dist = Disturbances.draw(sc.disturbances, WHOLE_BATCHES, sc.T, seed=0)
    free = simulate(IntegratedController(design, sc.reference), sc.plant, dist)
    upper = float(np.quantile(free.u.max(axis=1), 0.997))
    cons = Constraints(
        u=Bounds(-1e3, upper), rate=Bounds(-1e3, 1e3), outputs={1: Bounds(upper=1e3)}
    )
    seconds: dict[str, list[float]] = {"compiled": [], "python": []}
    runs = {}
    for engine in ("compiled", "python", "compiled"):
        ctrl = IntegratedController(design, sc.reference, constraints=cons)
        start = time.perf_counter()
        runs[engine] = simulate(ctrl, sc.plant, dist, engine=engine)
        seconds[engine].append(time.perf_counter() - start)
    fast, slow = runs["compiled"], runs["python"]
    assert np.array_equal(fast.constraint_status, slow.constraint_status)
    row = {
        "batches": WHOLE_BATCHES,
        "acted_batches": int(np.any(slow.constraint_status != 0, axis=1).sum()),
        "compiled_s": min(seconds["compiled"]),
        "python_s": seconds["python"][0],
        "max_abs_du": float(np.max(np.abs(fast.u - slow.u))),
    }
    row["speedup"] = row["python_s"] / row["compiled_s"]
    print(
        f"  {WHOLE_BATCHES}-batch constrained run, a bound acting in {row['acted_batches']} "
        f"batches: compiled {row['compiled_s']:.2f} s, step by step {row['python_s']:.2f} s "
        f"({row['speedup']:.1f}x); max |u difference| {row['max_abs_du']:.1e}, statuses equal"
    )
    return row


if __name__ == "__main__":
    run()
