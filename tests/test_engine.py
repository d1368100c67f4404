"""Tests of cascade_ilc.engine: the compiled closed loop against the step-by-step path.

The reference is always :func:`cascade_ilc.simulation.simulate` with
``engine="python"``: the step-by-step controllers of :mod:`cascade_ilc.controllers` and
a :class:`CascadePlant`. Every compiled path (whole runs, batch by batch with fault
policies, aborts and supervisors, ensembles) must give the same signals to 1e-9
relative, with the same divergence rule, and leave the controller in the same state.
"""

import dataclasses
import subprocess
import sys
import threading
import typing
import warnings

import numpy as np
import pytest

import cascade_ilc.engine._compiled as compiled
import cascade_ilc.engine._driver as driver
import cascade_ilc.simulation as simulation
from cascade_ilc.constraints import Bounds, Constraints
from cascade_ilc.controllers import BaselineController, BatchRecord, IntegratedController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.engine import DisturbanceDraw, perturbed_plants, sae_summary
from cascade_ilc.engine._disturbances import _Blocks, _Source
from cascade_ilc.engine._flat import _plants_of
from cascade_ilc.exceptions import SimulationError
from cascade_ilc.faults import FaultPolicy
from cascade_ilc.law import StepLaw
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario, run_scenario
from cascade_ilc.simulation import (
    CascadePlant,
    Disturbances,
    EnsembleResult,
    SignalSpec,
    SimulationResult,
    simulate,
    simulate_ensemble,
)
from cascade_ilc.supervisor import Supervisor, SupervisorSettings

PAPER = paper_scenario()
MODEL3 = Cascade(
    (
        SubProcess([1, -0.9], [0, 0.5, 0.2]),
        SubProcess([1, -1.1, 0.3], [0, 1.0]),
        SubProcess([1, -0.7], [1.0, 0.4]),
    )
)
PLANT3 = Cascade(  # other orders than the model on every stage: plant/model mismatch
    (
        SubProcess([1, -1.5, 0.6], [0, 0.45, 0.25, 0.05]),
        SubProcess([1, -1.0, 0.2, 0.01], [0, 1.1, 0.1]),
        SubProcess([1, -0.75, 0.1], [0.9, 0.5, 0.1]),
    )
)
NOISE2 = (SignalSpec(sinusoids=((5.0, 0.05, 0.0),)), SignalSpec(noise=2.0))  # (44)-(45)
NOISE3 = (
    SignalSpec(offset=1.0, noise=0.5),
    SignalSpec(sinusoids=((2.0, 0.1, 0.3),), noise=1.0, noise_kind="gaussian"),
    SignalSpec(noise=2.0),
)


def step_ref(T):
    return np.where(np.arange(T + 1) < T // 2, 200.0, 300.0)


def paper_cascade():
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma)


def paper_baseline():
    b = PAPER.baseline
    return design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)


def unstable_plant(a):
    # outer stage with a pole at -a outside the unit circle: the loop diverges
    return Cascade.of(SubProcess([1, -a], [0, 1.2, -0.9]), SubProcess([1, -0.85], [1]))


def controller(design, ref, initial_batch=None, observed=None, stages=2, **machine):
    """The step-by-step controller of a design (the form the engine compiles)."""
    if hasattr(design, "C"):
        return IntegratedController(design, ref, initial_batch, observed=observed, **machine)
    return BaselineController(design, ref, initial_batch, stages=stages, **machine)


def both(design, ref, plant, dist, *, initial_batch=None, observed=None, machine=None, **kw):
    """One request through the compiled engine and step by step: ((result, controller), ...)."""
    out = []
    for eng in ("compiled", "python"):
        S = len(plant.stages)
        ctrl = controller(design, ref, initial_batch, observed, S, **(machine or {}))
        out.append((simulate(ctrl, plant, dist, engine=eng, **kw), ctrl))
    return out


def reference_run(design, ref, plant, dist, initial_batch=None, observed=None):
    """The step-by-step path: what the engine must reproduce."""
    ctrl = controller(design, ref, initial_batch, observed, len(plant.stages))
    return simulate(ctrl, CascadePlant(plant), dist, engine="python")


def assert_same_signal(fast, ref, rel=1e-9):
    """Same NaN pattern; elsewhere equal to ``rel`` of the value or of the batch's largest."""
    fast, ref = np.asarray(fast), np.asarray(ref)
    assert fast.shape == ref.shape
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
    for f, r in zip(fast.reshape(-1, fast.shape[-1]), ref.reshape(-1, ref.shape[-1]), strict=True):
        ok = ~np.isnan(r)
        if np.any(ok):
            scale = np.max(np.abs(r[ok]))
            np.testing.assert_allclose(f[ok], r[ok], rtol=rel, atol=rel * scale)


def assert_same_run(fast: SimulationResult, ref: SimulationResult, rel=1e-9):
    assert fast.diverged_at == ref.diverged_at
    np.testing.assert_array_equal(fast.kept, ref.kept)
    assert_same_signal(fast.y, ref.y, rel)
    assert_same_signal(fast.u, ref.u, rel)
    np.testing.assert_array_equal(fast.d, ref.d)
    np.testing.assert_allclose(fast.sae, ref.sae, rtol=rel)
    np.testing.assert_allclose(fast.rmse, ref.rmse, rtol=rel)
    np.testing.assert_array_equal(fast.replaced, ref.replaced)
    np.testing.assert_array_equal(fast.aborted, ref.aborted)
    assert [(a.kind, a.k) for a in fast.supervisor_actions] == [
        (a.kind, a.k) for a in ref.supervisor_actions
    ]


def assert_same_state(a, b, rel=1e-9):
    """Two controllers left in the same state: the next batch, the memory it learns from."""
    assert a.k == b.k and a.aborted == b.aborted
    assert_same_signal(a.memory.y, b.memory.y, rel)
    assert_same_signal(a.memory.u[None], b.memory.u[None], rel)


def assert_both_agree(pairs, rel=1e-9):
    (fast, c_fast), (slow, c_slow) = pairs
    assert_same_run(fast, slow, rel)
    assert_same_state(c_fast, c_slow, rel)
    return fast, slow


CASES = {
    # name: (design factory, true plant, T, K, disturbance specs, seed)
    "paper, Solution 2 (mismatch, noise)": (paper_cascade, PAPER.plant, 60, 6, NOISE2, 0),
    "paper, Solution 1 (explodes)": (paper_baseline, PAPER.plant, 60, 6, NOISE2, 1),
    "three stages, other plant orders": (
        lambda: design_cascade(MODEL3, 6, 3, [1, 1, 2, 2, 3, 3], [[1.0], [0.5]], [10, 5, 1]),
        PLANT3,
        50,
        5,
        NOISE3,
        2,
    ),
    "three stages, Solution 1": (
        lambda: design_baseline(MODEL3, 6, 2, 1.0, 50.0),
        PLANT3,
        50,
        4,
        NOISE3,
        3,
    ),
    "diverges in batch 6": (paper_cascade, unstable_plant(20.0), 60, 8, NOISE2, 1),
    "Solution 1 diverges in batch 6": (paper_baseline, unstable_plant(20.0), 60, 8, NOISE2, 1),
    "diverges in batch 1": (paper_cascade, unstable_plant(60.0), 60, 3, NOISE2, 1),
}


def case(name):
    make, plant, T, K, specs, seed = CASES[name]
    return make(), step_ref(T), plant, Disturbances.draw(specs, K, T, seed)


class TestEngineEqualsStepByStep:
    @pytest.mark.parametrize("name", list(CASES))
    def test_cases(self, name):
        design, ref, plant, dist = case(name)
        fast, _ = assert_both_agree(both(design, ref, plant, dist, label="x"))
        assert isinstance(fast, SimulationResult) and fast.label == "x"

    def test_divergence_cases_diverge(self):
        # the cases above do reach the limit (1e100) where they say they do
        for name, k in (("diverges in batch 6", 6), ("diverges in batch 1", 1)):
            design, ref, plant, dist = case(name)
            ctrl = controller(design, ref)
            res = simulate(ctrl, plant, dist, engine="compiled")
            assert res.diverged_at[0] == k
            assert np.all(np.isnan(res.u[k:])) and np.all(np.isinf(res.sae[k - 1 :]))
            assert np.all(np.isfinite(res.sae[: k - 1]))
            # the controller stopped inside batch k, as the step-by-step run leaves it
            assert ctrl.k == k and ctrl.t >= 0

    def test_recorded_initial_batch(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        rng = np.random.default_rng(5)
        batch0 = BatchRecord(rng.normal(size=(2, ref.size)) * 50, rng.normal(size=ref.size))
        assert_both_agree(both(design, ref, plant, dist, initial_batch=batch0))

    def test_two_stage_design_on_a_three_stage_plant(self):
        # observed=(0, 2): y0 and the innermost output only (Cascade.observed)
        model = MODEL3.observed((0, 2))
        design = design_cascade(model, 6, 2, 1.0, 1.0, 10.0)
        ref, dist = step_ref(40), Disturbances.draw(NOISE3, 4, 40, 7)
        assert_both_agree(both(design, ref, PLANT3, dist, observed=(0, 2)))

    def test_cascade_plant_accepted(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        a = simulate(controller(design, ref), CascadePlant(plant), dist, engine="compiled")
        b = simulate(controller(design, ref), plant, dist, engine="compiled")
        np.testing.assert_array_equal(a.u, b.u)

    def test_resumed_controller(self):
        # a controller that has run batches goes on from its state on either path
        design, ref, plant, _ = case("three stages, other plant orders")
        first, second = (Disturbances.draw(NOISE3, 3, 50, s) for s in (4, 5))
        (_, fast), (_, slow) = both(design, ref, plant, first)
        runs = [
            simulate(c, plant, second, engine=e) for c, e in ((fast, "compiled"), (slow, "python"))
        ]
        assert_same_run(*runs)
        assert_same_state(fast, slow)
        assert fast.k == 7

    def test_resumed_divergence_is_numbered_from_the_controllers_batch(self):
        design, ref, plant, dist = case("diverges in batch 6")
        for eng in ("compiled", "python"):
            ctrl = controller(design, ref)
            simulate(ctrl, plant, Disturbances.draw(NOISE2, 2, 60, 9), engine=eng)
            assert simulate(ctrl, plant, dist, engine=eng).diverged_at[0] >= 3

    def test_overflow_raises_like_the_controller(self):
        # y_r - y0(., 0) = 1e308 - (-1e308) overflows in the law at t = 0 (every signal
        # measured so far is 0): the controller refuses to return u, on either path
        design, _, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        ref = np.full(61, 1e308)
        y = np.zeros((2, 61))
        y[0] = -1e308
        batch0 = BatchRecord(y, np.zeros(61))
        for eng in ("compiled", "python"):
            ctrl = controller(design, ref, batch0)
            with pytest.raises(SimulationError, match=r"u\(t=0, k=1\) is (inf|nan)"):
                simulate(ctrl, plant, dist, engine=eng)

    def test_paper_numbers(self):
        # Regression values, not an independent source: the SAE of Solution 2 on the
        # paper scenario, seed 0, as recorded from this code (step by step and compiled
        # agreeing to 1e-13) at commit f3b76f3; the step path is checked against the
        # independent oracle in tests/test_independent.py.
        dist = Disturbances.draw(PAPER.disturbances, 20, PAPER.T, 0)
        (fast, _), _ = pair = both(paper_cascade(), PAPER.reference, PAPER.plant, dist)
        assert_both_agree(pair)
        np.testing.assert_allclose(fast.sae[[0, 4, 19]], [15255.38, 1054.75, 809.53], atol=0.01)


def random_chain(rng, S):
    """A random CARMA chain of ``S`` stages (outer stages strictly proper), orders 0..3."""
    stages = []
    for i in range(S):
        n, m = int(rng.integers(0, 3)), int(rng.integers(1 if i < S - 1 else 0, 4))
        A = np.concatenate([[1.0], rng.uniform(-0.5, 0.5, n) / max(n, 1)])
        B = rng.uniform(0.2, 1.0, m + 1) * rng.choice([-1.0, 1.0])
        if i < S - 1:
            B[0] = 0.0
        stages.append(SubProcess(A, B))
    return Cascade(tuple(stages))


def random_request(seed):
    """Random S = 2..4, orders, horizons, weights, T, K, learning filter, batch 0, keep."""
    rng = np.random.default_rng(seed)
    S = int(rng.integers(2, 5))
    model, plant = random_chain(rng, S), random_chain(rng, S)
    N = int(rng.integers(S, 8))
    M = int(rng.integers(1, N + 1))
    T, K = int(rng.integers(1, 30)), int(rng.integers(1, 5))
    if seed % 3:
        weights = (rng.uniform(0.5, 2), rng.uniform(0, 5), rng.uniform(0.1, 10))
        filt = LearningFilter(float(rng.uniform(0.3, 2.5)), int(rng.integers(1, 4)))
        design = design_cascade(model, N, M, *weights, learning_filter=filt if seed % 2 else None)
    else:
        design = design_baseline(model, N, M, rng.uniform(0.5, 2), rng.uniform(0.1, 10))
    ref = rng.normal(size=T + 1) * 10
    specs = [SignalSpec(noise=float(rng.uniform(0, 2))) for _ in range(S)]
    dist = Disturbances.draw(specs, K, T, seed)
    batch0 = None
    if seed % 4 == 1:
        batch0 = BatchRecord(rng.normal(size=(S, T + 1)), rng.normal(size=T + 1))
    keep = ("all", "sae", 2)[seed % 3]
    return design, ref, plant, dist, batch0, keep


class TestRandomChains:
    @pytest.mark.parametrize("seed", range(24))
    def test_engine_equals_step_by_step(self, seed):
        design, ref, plant, dist, batch0, keep = random_request(seed)
        assert_both_agree(both(design, ref, plant, dist, initial_batch=batch0, keep=keep))

    @pytest.mark.parametrize("seed", range(0, 24, 5))
    def test_drawn_disturbances_on_both_paths(self, seed):
        design, ref, plant, dist, batch0, keep = random_request(seed)
        specs = [SignalSpec(noise=1.0)] * len(plant.stages)
        draw = DisturbanceDraw(specs, dist.batches, seed)
        pair = both(design, ref, plant, draw, initial_batch=batch0, keep=keep)
        assert_both_agree(pair)
        given = Disturbances.draw(specs, dist.batches, ref.size - 1, seed)
        np.testing.assert_array_equal(pair[0][0].d, given.d[:, pair[0][0].kept - 1])


# -- batch by batch: fault policies, aborts, supervisors ---------------------------------


class TestFaultsAbortsSupervisor:
    """The kernel runs one batch at a time; a batch the controller acts in runs step by step."""

    @pytest.mark.parametrize(
        "policy",
        [
            FaultPolicy("hold", ranges={0: (-1e6, 1e6)}),  # never acts: every batch compiled
            FaultPolicy("hold", ranges={1: (-30.0, 30.0)}),  # acts in the first batches
            FaultPolicy("predict", ranges={0: (-1e3, 260.0)}),
            FaultPolicy("hold", ranges={1: (-30.0, 30.0)}, max_run=3),
            FaultPolicy("abort", ranges={0: (-1e3, 280.0)}),
            FaultPolicy("abort", ranges={0: (-1e3, 280.0)}, learn_aborted=True),
        ],
    )
    def test_fault_policies(self, policy):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        _, slow = assert_both_agree(both(design, ref, plant, dist, machine={"faults": policy}))
        acts = policy.ranges[0][2] < 1e6
        assert acts == bool(np.any(slow.replaced) or np.any(slow.aborted))  # the cases do act

    def test_raise_policy_raises_on_both_paths(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        for eng in ("compiled", "python"):
            ctrl = controller(design, ref, faults=FaultPolicy("raise", ranges={0: (-1e3, 250.0)}))
            with pytest.raises(SimulationError, match=r"y0\(t=\d+, k=\d\) is .* outside"):
                simulate(ctrl, plant, dist, engine=eng)

    @pytest.mark.parametrize("learn", [False, True])
    @pytest.mark.parametrize(
        "name", ["paper, Solution 2 (mismatch, noise)", "three stages, Solution 1"]
    )
    def test_aborts(self, name, learn):
        design, ref, plant, dist = case(name)
        pair = both(design, ref, plant, dist, aborts={1: 10, 3: 0}, learn_aborted=learn, keep=2)
        fast, _ = assert_both_agree(pair)
        assert np.isnan(fast.sae[1]) and np.isnan(fast.sae[3])  # aborted: no index

    @pytest.mark.parametrize("policy", ["warn", "freeze", "revert", "stop"])
    def test_supervisor(self, policy):
        design, ref, plant, _ = case("paper, Solution 2 (mismatch, noise)")
        dist = Disturbances.draw(NOISE2, 12, 60, 4)
        sups = [
            Supervisor(SupervisorSettings(policy=policy, window=1, warn=1.0001, act=1.001))
            for _ in "ab"
        ]
        pairs = []
        for eng, sup in zip(("compiled", "python"), sups, strict=True):
            ctrl = controller(design, ref)
            pairs.append((simulate(ctrl, plant, dist, engine=eng, supervisor=sup), ctrl))
        fast, _ = assert_both_agree(pairs)
        assert fast.supervisor_actions  # the thresholds are low enough to act

    def test_subclassed_controllers_run_step_by_step(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")

        class Mine(IntegratedController):
            pass

        auto = simulate(Mine(design, ref), plant, dist)
        np.testing.assert_array_equal(
            auto.u, simulate(Mine(design, ref), plant, dist, engine="python").u
        )
        with pytest.raises(SimulationError, match="engine='compiled' runs an Integrated"):
            simulate(Mine(design, ref), plant, dist, engine="compiled")


# -- constrained controllers: the kernel, and step by step where a bound acts ------------


def random_bounds(rng, design, free, kind):
    """Bounds on u, Δt u and (Solution 2) y1..y(S-1) from an unconstrained run ``free``.

    ``kind``: "inactive" (10 times beyond what the run reaches), "sometimes" (just inside
    the largest values: hit in a few samples), "always" (a third of them: hit in every
    batch).
    """
    scale = {"inactive": 10.0, "sometimes": 0.97, "always": 0.3}[kind]
    du = np.diff(free.u, axis=-1, prepend=0.0)  # u(-1) = 0

    def around(x):
        lo, hi = np.nanmin(x), np.nanmax(x)
        mid, half = (lo + hi) / 2, (hi - lo) / 2 + 1e-3
        return Bounds(mid - scale * half, mid + scale * half)

    outputs = {}
    if hasattr(design, "C"):  # Solution 2 models the intermediate variables
        i = int(rng.integers(1, free.y.shape[0]))
        outputs[i] = around(free.y[i])
    return Constraints(u=around(free.u), rate=around(du), outputs=outputs)


def counted_reruns(monkeypatch):
    """A list that grows by one per batch run step by step (simulation._Run.batch)."""
    calls = []
    real = simulation._Run.batch
    monkeypatch.setattr(
        simulation._Run, "batch", lambda self, *a: calls.append(1) or real(self, *a)
    )
    return calls


class TestConstrainedCompiled:
    """Constrained controllers through the kernel: step by step only where a bound acts."""

    @pytest.mark.parametrize("kind", ["inactive", "sometimes", "always"])
    @pytest.mark.parametrize("seed", range(12))
    def test_random_structures(self, seed, kind, monkeypatch):
        # S = 2..4, both solutions, learning filters, recorded batch 0 (random_request)
        design, ref, plant, dist, batch0, keep = random_request(seed)
        rng = np.random.default_rng(seed)
        free = simulate(controller(design, ref, batch0, None, len(plant.stages)), plant, dist)
        assert free.diverged_at is None  # every seed's unconstrained run gives bounds to derive
        cons = random_bounds(rng, design, free, kind)
        reruns = counted_reruns(monkeypatch)
        pair = both(
            design, ref, plant, dist, initial_batch=batch0, keep=keep, machine={"constraints": cons}
        )
        fast, slow = assert_both_agree(pair)
        np.testing.assert_array_equal(fast.constraint_status, slow.constraint_status)
        K = dist.batches
        stepped = len(reruns) - K  # the python run steps every batch
        acted = np.any(slow.constraint_status != 0, axis=-1).sum()
        if kind == "inactive":
            assert stepped == 0 and acted == 0  # every batch through the kernel
        else:
            assert stepped >= acted  # a batch where a bound acted was run step by step
        if keep == "all" and kind != "inactive":
            assert acted >= 1  # the bounds do act (sometimes: in some batches)

    def test_mostly_inactive_run_goes_through_the_kernel(self, monkeypatch):
        # the paper's loop, its input growing batch by batch (free.u's maxima increase):
        # bounded between the largest input of batches 1..29 and that of batch 30, the
        # bound acts in the last batch only, and only that batch is run step by step
        design, ref, plant, _ = case("paper, Solution 2 (mismatch, noise)")
        dist = Disturbances.draw(NOISE2, 30, ref.size - 1, 3)
        free = simulate(controller(design, ref), plant, dist, engine="python")
        top = free.u.max(axis=1)
        cons = Constraints(u=Bounds(-1e3, (top[:-1].max() + top[-1]) / 2), rate=Bounds(-1e3, 1e3))
        reruns = counted_reruns(monkeypatch)
        pair = both(design, ref, plant, dist, machine={"constraints": cons})
        fast, slow = assert_both_agree(pair)
        np.testing.assert_array_equal(fast.constraint_status, slow.constraint_status)
        acted = np.flatnonzero(np.any(slow.constraint_status != 0, axis=-1))
        np.testing.assert_array_equal(acted, [29])  # the last batch only
        assert len(reruns) - 30 == 1  # the python run steps all 30; the compiled one 1

    def test_a_bound_met_exactly_is_left_to_the_step_path(self, monkeypatch):
        # u bounded by exactly the largest input of batch 1 (from the same memory on both
        # paths): whether step() sees it as broken is decided by rounding, so the kernel
        # leaves batch 1 to the step-by-step run (MARGIN), which decides it as step() does
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        free = simulate(controller(design, ref), plant, dist, engine="python")
        cons = Constraints(u=Bounds(-1e3, float(free.u[0].max())))
        calls = counted_reruns(monkeypatch)
        ctrl = controller(design, ref, constraints=cons)
        batch = driver.batch_runner(ctrl, plant, True, False, batches=1, engine="compiled")
        y, u = np.empty((2, ref.size)), np.empty(ref.size)
        batch.batch(dist.d[:, 0], y, u, None)
        assert batch.reruns == 1 and len(calls) == 1  # run again step by step
        np.testing.assert_allclose(u, free.u[0], rtol=1e-12)  # the bound is met (at most)
        assert u.max() <= float(cons.u.upper) + 1e-12
        pair = both(design, ref, plant, dist, machine={"constraints": cons})
        fast, slow = assert_both_agree(pair)
        np.testing.assert_array_equal(fast.constraint_status, slow.constraint_status)

    @pytest.mark.parametrize(
        "policy",
        [
            FaultPolicy("hold", ranges={1: (-30.0, 30.0)}),
            FaultPolicy("predict", ranges={0: (-1e3, 260.0)}),
            FaultPolicy("abort", ranges={0: (-1e3, 280.0)}, learn_aborted=True),
        ],
    )
    def test_faults_with_constraints(self, policy):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        cons = Constraints(u=Bounds(-1e3, 40.0), rate=Bounds(-15.0, 15.0))
        machine = {"constraints": cons, "faults": policy}
        fast, slow = assert_both_agree(both(design, ref, plant, dist, machine=machine))
        np.testing.assert_array_equal(fast.constraint_status, slow.constraint_status)
        assert np.any(slow.constraint_status != 0)  # the bounds act

    def test_aborts_with_constraints(self):
        design, ref, plant, dist = case("three stages, Solution 1")
        free = simulate(controller(design, ref, stages=3), plant, dist, engine="python")
        cons = Constraints(u=Bounds(-1e3, 0.9 * float(np.nanmax(free.u))))
        pair = both(design, ref, plant, dist, aborts={1: 5}, machine={"constraints": cons})
        fast, slow = assert_both_agree(pair)
        np.testing.assert_array_equal(fast.constraint_status, slow.constraint_status)

    def test_ensembles(self):
        design, T, K, E = paper_cascade(), 40, 5, 3
        ref = step_ref(T)
        plants = perturbed_plants(PAPER.plant, E, 0.05, seed=1)
        draw = DisturbanceDraw(NOISE2, K, seeds=(10, 11, 12))
        cons = Constraints(u=Bounds(-1e3, 15.0), outputs={1: Bounds(-80.0, 80.0)})
        ctrl = controller(design, ref, constraints=cons)
        fast = simulate_ensemble(ctrl, plants, draw, engine="compiled")
        slow = simulate_ensemble(ctrl, plants, draw, engine="python")
        for e in range(E):
            assert_same_run(fast[e], slow[e])
        assert np.nanmax(slow.u) <= 15.0 + 1e-9  # the bound is met ...
        free = simulate_ensemble(controller(design, ref), plants, draw, engine="python")
        assert np.nanmax(free.u) > 15.0  # ... and the unconstrained law goes beyond it


class TestRunScenario:
    def test_auto_equals_python(self):
        auto = run_scenario(PAPER, batches=3)
        python = run_scenario(PAPER, batches=3, engine="python")
        for key in PAPER.solutions:
            assert auto[key].label == python[key].label
            assert_same_run(auto[key], python[key])

    def test_three_stage_solutions(self):
        scenario = dataclasses.replace(
            PAPER,
            plant=PLANT3,
            model=MODEL3,
            reference=step_ref(40),
            disturbances=NOISE3,
            solutions=("solution1", "solution2", "solution2-loops", "solution2-two-stage"),
        )
        auto = run_scenario(scenario, batches=3)
        python = run_scenario(scenario, batches=3, engine="python")
        for key in scenario.solutions:
            assert_same_run(auto[key], python[key])

    def test_bad_engine(self):
        with pytest.raises(Exception, match="engine must be"):
            run_scenario(PAPER, batches=1, engine="gpu")


class TestEnsembles:
    def test_members_are_single_runs(self):
        design, T, K, E = paper_cascade(), 40, 4, 3
        ref = step_ref(T)
        plants = perturbed_plants(PAPER.plant, E, 0.05, seed=1)
        draw = DisturbanceDraw(NOISE2, K, seeds=(10, 11, 12))
        ctrl = controller(design, ref)
        ens = simulate_ensemble(ctrl, plants, draw, label="mc", engine="compiled")
        assert isinstance(ens, EnsembleResult) and len(ens) == E and ens.label == "mc"
        assert ens.y.shape == (E, 2, K, T + 1) and ens.u.shape == (E, K, T + 1)
        assert ens.sae.shape == ens.rmse.shape == (E, K)
        assert ctrl.k == 1  # not advanced
        slow = simulate_ensemble(ctrl, plants, draw, engine="python")
        for e in range(E):
            dist = Disturbances.draw(NOISE2, K, T, 10 + e)
            member = ens[e]
            assert isinstance(member, SimulationResult)
            np.testing.assert_array_equal(member.d, dist.d)
            single = simulate(controller(design, ref), plants[e], dist, engine="compiled")
            np.testing.assert_array_equal(member.u, single.u)  # the same arithmetic
            assert_same_run(member, reference_run(design, ref, plants[e], dist))
            assert_same_run(member, slow[e])
        assert not np.array_equal(ens.u[0], ens.u[1])

    def test_shared_plant_or_shared_disturbances(self):
        design, T, K = paper_baseline(), 30, 3
        ref = step_ref(T)
        dists = [Disturbances.draw(NOISE2, K, T, s) for s in range(3)]
        plants = perturbed_plants(PAPER.plant, 3, 0.02, seed=4)
        ctrl = controller(design, ref)
        by_noise = simulate_ensemble(ctrl, PAPER.plant, dists)
        by_plant = simulate_ensemble(ctrl, plants, dists[0])
        for e in range(3):
            np.testing.assert_array_equal(
                by_noise.u[e], simulate(controller(design, ref), PAPER.plant, dists[e]).u
            )
            np.testing.assert_array_equal(
                by_plant.u[e], simulate(controller(design, ref), plants[e], dists[0]).u
            )
            np.testing.assert_array_equal(by_plant.d[e], dists[0].d)

    def test_from_a_resumed_controller_with_a_filter_and_keep(self):
        w = PAPER.design
        design = design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma,
                                learning_filter=LearningFilter(0.9, 2))  # fmt: skip
        ref = step_ref(40)
        ctrl = controller(design, ref)
        simulate(ctrl, PAPER.plant, Disturbances.draw(NOISE2, 2, 40, 0))
        plants = perturbed_plants(PAPER.plant, 3, 0.05, seed=2)
        draw = DisturbanceDraw(NOISE2, 5, seeds=(1, 2, 3))
        fast = simulate_ensemble(ctrl, plants, draw, keep=2, engine="compiled")
        slow = simulate_ensemble(ctrl, plants, draw, keep=2, engine="python")
        assert ctrl.k == 3
        for e in range(3):
            assert_same_run(fast[e], slow[e])
        assert fast.diverged_at == slow.diverged_at

    def test_divergent_members(self):
        design, ref = paper_cascade(), step_ref(60)
        plants = (PAPER.plant, unstable_plant(20.0), unstable_plant(60.0))
        dist = Disturbances.draw(NOISE2, 8, 60, 1)
        ens = simulate_ensemble(controller(design, ref), plants, dist)
        assert ens.diverged_at[0] is None
        assert ens.diverged_at[1][0] == 6 and ens.diverged_at[2][0] == 1
        for e in range(3):
            assert_same_run(ens[e], reference_run(design, ref, plants[e], dist))
        s = ens.summary()
        # batch 1: member 2 has diverged; batches 6..8: members 1 and 2
        np.testing.assert_array_equal(s.diverged, [1, 1, 1, 1, 1, 2, 2, 2])
        assert np.all(np.isinf(s.worst))
        np.testing.assert_allclose(s.mean[5:], ens.sae[0, 5:])  # the only finite member

    def test_blocks_give_the_same_numbers(self, monkeypatch):
        # drawing and running in small blocks of batches and members changes nothing
        design, ref = paper_cascade(), step_ref(30)
        draw = DisturbanceDraw(NOISE2, 7, seeds=range(5))
        plants = perturbed_plants(PAPER.plant, 5, 0.03, seed=2)
        whole = simulate_ensemble(controller(design, ref), plants, draw)
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * 31 * 8 * 3)  # 3 batches of one member
        blocks = simulate_ensemble(controller(design, ref), plants, draw)
        np.testing.assert_array_equal(blocks.y, whole.y)
        np.testing.assert_array_equal(blocks.d, whole.d)
        np.testing.assert_array_equal(blocks.sae, whole.sae)

    def test_executor_gives_the_same_numbers(self):
        from concurrent.futures import ThreadPoolExecutor

        design, ref = paper_cascade(), step_ref(30)
        draw = DisturbanceDraw(NOISE2, 4, seeds=range(5))
        plants = perturbed_plants(PAPER.plant, 5, 0.03, seed=2)
        for eng in ("auto", "python"):
            alone = simulate_ensemble(controller(design, ref), plants, draw, keep=2, engine=eng)
            with ThreadPoolExecutor(2) as ex:
                split = simulate_ensemble(
                    controller(design, ref), plants, draw, keep=2, engine=eng, executor=ex
                )
            np.testing.assert_array_equal(split.u, alone.u)
            np.testing.assert_array_equal(split.sae, alone.sae)
            np.testing.assert_array_equal(split.kept, alone.kept)

    def test_member_counts(self):
        ctrl = controller(paper_cascade(), step_ref(20))
        dists = [Disturbances.zeros(2, 20)] * 3
        with pytest.raises(SimulationError, match="plants must have 1 or 3 members, got 2"):
            simulate_ensemble(ctrl, [PAPER.plant] * 2, dists)
        with pytest.raises(SimulationError, match="same shape"):
            simulate_ensemble(
                ctrl, PAPER.plant, [Disturbances.zeros(2, 20), Disturbances.zeros(3, 20)]
            )
        with pytest.raises(SimulationError, match="same number of stages"):
            simulate_ensemble(ctrl, [PAPER.plant, PLANT3], dists[0])
        with pytest.raises(SimulationError, match="member index"):
            simulate_ensemble(ctrl, PAPER.plant, dists)[3]


class TestSummary:
    def test_statistics(self):
        rng = np.random.default_rng(0)
        sae = rng.uniform(10, 20, size=(101, 4))
        s = sae_summary(sae, levels=(0.0, 0.5, 1.0))
        np.testing.assert_allclose(s.mean, sae.mean(axis=0))
        np.testing.assert_allclose(s.std, sae.std(axis=0, ddof=1))
        # nearest rank: level 0.5 of 101 members is the 51st smallest, the median
        np.testing.assert_array_equal(s.quantiles[1], np.median(sae, axis=0))
        np.testing.assert_array_equal(s.quantiles[0], sae.min(axis=0))
        np.testing.assert_array_equal(s.worst, sae.max(axis=0))
        np.testing.assert_array_equal(s.best, sae.min(axis=0))
        assert s.members == 101 and not np.any(s.diverged)

    def test_hand_computed_with_a_diverged_member(self):
        sae = np.array([[1.0, 2.0], [3.0, np.inf], [5.0, 4.0], [7.0, np.inf]])
        s = sae_summary(sae, levels=(0.25, 0.75))
        np.testing.assert_array_equal(s.mean, [4.0, 3.0])  # (1+3+5+7)/4, (2+4)/2
        # sqrt(((1-4)^2 + (3-4)^2 + (5-4)^2 + (7-4)^2) / 3) = sqrt(20/3); sqrt(2)
        np.testing.assert_allclose(s.std, [np.sqrt(20 / 3), np.sqrt(2)])
        # nearest rank ceil(0.25 * 4) = 1st and ceil(0.75 * 4) = 3rd smallest
        np.testing.assert_array_equal(s.quantiles, [[1.0, 2.0], [5.0, np.inf]])
        np.testing.assert_array_equal(s.diverged, [0, 2])
        np.testing.assert_array_equal(s.worst, [7.0, np.inf])

    def test_single_member_and_all_diverged(self):
        s = sae_summary([[3.0, np.inf]])
        assert s.mean[0] == 3.0 and np.isnan(s.std[0]) and np.isnan(s.mean[1])

    @pytest.mark.parametrize(
        ("sae", "levels", "match"),
        [
            ([1.0, 2.0], (0.5,), "non-empty"),
            ([[1.0, np.nan]], (0.5,), "non-empty"),
            ([[1.0, -2.0]], (0.5,), "non-empty"),
            ([[1.0]], (1.5,), "levels must be numbers in"),
        ],
    )
    def test_bad_input(self, sae, levels, match):
        with pytest.raises(SimulationError, match=match):
            sae_summary(sae, levels)


class TestKeep:
    @pytest.mark.parametrize("eng", ["compiled", "python"])
    def test_every_nth_and_sae_only(self, eng):
        design, ref = paper_cascade(), step_ref(40)
        dist = Disturbances.draw(NOISE2, 10, 40, 3)
        full = simulate(controller(design, ref), PAPER.plant, dist, engine=eng)
        for keep, kept in ((3, [3, 6, 9, 10]), ("sae", [10]), (1, list(range(1, 11)))):
            part = simulate(controller(design, ref), PAPER.plant, dist, keep=keep, engine=eng)
            np.testing.assert_array_equal(part.kept, kept)
            rows = np.array(kept) - 1
            np.testing.assert_array_equal(part.y, full.y[:, rows])
            np.testing.assert_array_equal(part.u, full.u[rows])
            np.testing.assert_array_equal(part.d, full.d[:, rows])
            np.testing.assert_allclose(part.sae, full.sae, rtol=1e-12)
            np.testing.assert_allclose(part.rmse, full.rmse, rtol=1e-12)
            assert part.batches == 10 and part.T == 40 and part.stages == 2
            np.testing.assert_array_equal(part.error, ref - part.y0)

    def test_drawn_campaign_in_blocks(self, monkeypatch):
        # a campaign drawn batch by batch equals the one drawn at once, SAE kept only
        design, ref = paper_cascade(), step_ref(30)
        dist = Disturbances.draw(NOISE2, 9, 30, 8)
        full = simulate(controller(design, ref), PAPER.plant, dist)
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * 31 * 8 * 2)  # two batches at a time
        draw = DisturbanceDraw(NOISE2, 9, 8)
        part = simulate(controller(design, ref), PAPER.plant, draw, keep="sae")
        np.testing.assert_array_equal(part.d[:, 0], dist.d[:, -1])
        np.testing.assert_array_equal(part.u[0], full.u[-1])
        np.testing.assert_allclose(part.sae, full.sae, rtol=1e-12)

    def test_divergence_with_thinned_signals(self):
        design, ref = paper_cascade(), step_ref(60)
        dist = Disturbances.draw(NOISE2, 8, 60, 1)
        full = simulate(controller(design, ref), unstable_plant(20.0), dist)
        pair = both(design, ref, unstable_plant(20.0), dist, keep=3)
        part, _ = assert_both_agree(pair)
        assert part.diverged_at == full.diverged_at == (6, 59)
        np.testing.assert_array_equal(part.u, full.u[[2, 5, 7]])  # batch 6 partly NaN, 8 NaN
        np.testing.assert_array_equal(np.isinf(part.sae), np.isinf(full.sae))
        assert np.all(np.isinf(part.rmse[5:]))

    @pytest.mark.parametrize("keep", [0, -1, "some", 2.0, True])
    def test_bad_keep(self, keep):
        ctrl = controller(paper_cascade(), step_ref(20))
        with pytest.raises(SimulationError, match="keep must be"):
            simulate(ctrl, PAPER.plant, Disturbances.zeros(2, 20), keep=keep)


class TestLearningFilter:
    @pytest.mark.parametrize("recorded", [False, True])
    def test_design_with_a_learning_filter(self, recorded):
        # design.learning_filter (the learning filter of docs/analysis.md) is applied by the kernel
        # to the memory: the same runs as the step-by-step controller that filters its
        # memory, recorded batch 0 (filtered like every memory) included.
        w = PAPER.design
        design = design_cascade(
            PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=LearningFilter(0.8, 2)
        )
        T = 60
        ref = step_ref(T)
        rng = np.random.default_rng(3)
        batch0 = (
            BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1)) if recorded else None
        )
        dist = Disturbances.draw([PAPER.d0, PAPER.d1], 6, T, seed=2)
        fast, _ = assert_both_agree(both(design, ref, PAPER.plant, dist, initial_batch=batch0))
        plain = reference_run(paper_cascade(), ref, PAPER.plant, dist, initial_batch=batch0)
        assert not np.allclose(plain.u[1:], fast.u[1:])  # the filter does act


def filtered(design, cutoff, order):
    return dataclasses.replace(design, learning_filter=LearningFilter(cutoff, order))


class TestLearningFilterInTheKernel:
    """The kernels filter the memory through the recursive form: the matrix Q to 1e-12."""

    @staticmethod
    def one_batch(design, ref, plants, dist, kind, initial_batch=None):
        """Batch 1 through one kernel: the rows as run, and the memory it leaves."""
        source = _Source(dist, ref.size - 1)
        ctrl = IntegratedController(design, ref, initial_batch=initial_batch)
        K = dist.d.shape[1]
        spec = driver.spec_of(ctrl, tuple(plants), source, driver.kept_batches("all", K))
        runner = compiled._Compiled(spec)
        assert runner.qmat.size == 0  # the recursion holds: no (T+1) x (T+1) matrix
        order = design.learning_filter.order
        assert runner.qrec.shape[0] == (order + 1) // 2  # the recursive form, not Q
        assert runner.kernel is not compiled._kernel()  # specialized (scalar or lanes)
        if kind == "general":
            runner.kernel = compiled._kernel()
        T, S, E = ref.size - 1, len(plants[0].stages), len(plants)
        run = compiled._Run(
            kept=np.arange(1, 2), slots=np.array([0] + [-1] * (K - 1)),
            y=np.empty((E, S + 1, 1, T + 1)), d=dist.d, sae=np.full((E, K), np.inf),
            ssq=np.full((E, K), np.inf), status=np.zeros((E, 3), dtype=np.int64),
        )  # fmt: skip
        runner.open(0, E)
        d = np.ascontiguousarray(dist.d[None, :, :1])  # one batch, read-only as always
        d.setflags(write=False)
        runner.run(0, d, run)
        assert not run.status.any()
        return run.y[:, :, 0], runner.memory[:, :, runner.pad :]

    @pytest.mark.parametrize("kind", ["general", "specialized", "lanes"])
    @pytest.mark.parametrize(("cutoff", "order"), [(1.0, 2), (0.4, 1), (2.5, 5)])
    def test_memory_is_q_of_the_batch(self, monkeypatch, kind, cutoff, order):
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        design, ref, plant, dist = case("three stages, other plant orders")
        design = filtered(design, cutoff, order)
        E = 5 if kind == "lanes" else 1
        plants = perturbed_plants(plant, E, 0.2, seed=3) if E > 1 else (plant,)
        rows, got = self.one_batch(design, ref, plants, dist, kind)
        # the batch as run; the memory must be Q times it
        expected = LearningFilter(cutoff, order).apply(rows)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.max(np.abs(rows)))
        assert not np.allclose(got, rows)  # the filter does act

    @pytest.mark.parametrize("S", [2, 3, 4])
    def test_blocks_of_four_and_single_steps(self, monkeypatch, S):
        # the scalar kernel runs the rows side by side and each recursion four samples at a
        # time after T mod 4 single steps (_kernels._filter_lines): every T mod 4 and
        # T < 4, orders 1..4 (one and two sections, a real pole), cut-offs near 0, at 1
        # and near π, from a recorded batch 0: Q times the batch (LearningFilter.apply,
        # the banded matrix) to 1e-12 of the batch's size
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        rng = np.random.default_rng(400 + S)
        model, plant = random_chain(rng, S), random_chain(rng, S)
        design = design_cascade(model, S + 2, 2, 1.0, 1.0, 5.0)
        filters = [(0.05, 1), (0.05, 4), (1.0, 1), (1.0, 2), (1.0, 3), (1.0, 4), (3.1, 2)]
        for T in (1, 2, 3, 4, 5, 6, 7, 12, 33):
            ref = rng.normal(size=T + 1) * 10
            dist = Disturbances.draw([SignalSpec(noise=1.0)] * S, 1, T, T)
            batch0 = BatchRecord(rng.normal(size=(S, T + 1)) * 5, rng.normal(size=T + 1))
            for cutoff, order in filters:
                fd = filtered(design, cutoff, order)
                rows, got = self.one_batch(fd, ref, (plant,), dist, "specialized", batch0)
                expected = LearningFilter(cutoff, order).apply(rows)
                scale = np.max(np.abs(rows))
                np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)
        # whole runs from the recorded batch: the step-by-step controller (Q) to 1e-9
        T, K = 29, 4
        ref = rng.normal(size=T + 1) * 10
        dist = Disturbances.draw([SignalSpec(noise=1.0)] * S, K, T, 7)
        batch0 = BatchRecord(rng.normal(size=(S, T + 1)) * 5, rng.normal(size=T + 1))
        for cutoff, order in filters:
            fd = filtered(design, cutoff, order)
            assert_both_agree(both(fd, ref, plant, dist, initial_batch=batch0))

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_random_chains_and_ensembles(self, monkeypatch, seed):
        # S = 2..4, several cut-offs and orders (one that keeps the banded Q), per-member
        # plants in lanes: the step-by-step controllers (which filter with Q) to 1e-9
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        rng = np.random.default_rng(300 + seed)
        S = 2 + seed
        model, plant = random_chain(rng, S), random_chain(rng, S)
        N = int(rng.integers(S, 8))
        design = design_cascade(model, N, int(rng.integers(1, N + 1)), 1.0, 1.0, 5.0)
        T, K = int(rng.integers(10, 40)), 4
        ref = rng.normal(size=T + 1) * 10
        dist = Disturbances.draw([SignalSpec(noise=1.0)] * S, K, T, seed)
        plants = perturbed_plants(plant, 5, 0.1, seed=seed)
        for cutoff, order in ((0.6, 1), (1.2, 2), (2.0, 4), (0.01, 8)):
            fd = filtered(design, cutoff, order)
            single = simulate(IntegratedController(fd, ref), plant, dist, engine="compiled")
            assert_same_run(single, reference_run(fd, ref, plant, dist))
            ens = simulate_ensemble(IntegratedController(fd, ref), plants, dist)
            for e in (0, 4):
                assert_same_run(ens[e], reference_run(fd, ref, plants[e], dist))


class TestFallback:
    @pytest.fixture
    def no_numba(self, monkeypatch):
        monkeypatch.setattr(compiled, "_KERNEL", None)
        monkeypatch.setattr(compiled, "_KERNEL_ERROR", "numba is not installed (test)")
        monkeypatch.setattr(compiled, "_WARNED", False)

    def test_auto_falls_back_with_a_message(self, no_numba):
        design, ref, plant, dist = case("three stages, other plant orders")
        assert not compiled.compiled_available()
        with pytest.warns(RuntimeWarning, match="numba is not installed.*pure-Python"):
            slow = simulate(controller(design, ref), plant, dist)
        np.testing.assert_array_equal(slow.u, reference_run(design, ref, plant, dist).u)
        with pytest.raises(SimulationError, match="compiled engine is not available"):
            simulate(controller(design, ref), plant, dist, engine="compiled")

    def test_scenario_falls_back(self, no_numba):
        with pytest.warns(RuntimeWarning, match="numba is not installed"):
            res = run_scenario(PAPER, batches=2)
        assert_same_run(
            res["solution2"], run_scenario(PAPER, batches=2, engine="python")["solution2"]
        )

    def test_python_engine_needs_no_numba(self, no_numba):
        design, ref, plant, dist = case("paper, Solution 1 (explodes)")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # engine="python" does not even look for numba
            ens = simulate_ensemble(controller(design, ref), plant, [dist, dist], engine="python")
        assert len(ens) == 2
        np.testing.assert_array_equal(ens.u[1], reference_run(design, ref, plant, dist).u)

    def test_compile_failure_falls_back(self, monkeypatch):
        # numba present but unable to compile: the same fall-back, with numba's reason
        monkeypatch.setattr(compiled, "_KERNEL", None)
        monkeypatch.setattr(compiled, "_KERNEL_ERROR", None)
        monkeypatch.setattr(compiled, "_WARNED", False)
        monkeypatch.setattr(compiled, "_smoke_arguments", lambda: ("not", "arrays"))
        design, ref, plant, dist = case("paper, Solution 1 (explodes)")
        with pytest.warns(RuntimeWarning, match="numba could not compile the engine"):
            slow = simulate(controller(design, ref), plant, dist)
        np.testing.assert_array_equal(slow.u, reference_run(design, ref, plant, dist).u)

    def test_bad_engine(self):
        ctrl = controller(paper_cascade(), step_ref(20))
        with pytest.raises(SimulationError, match="engine must be one of"):
            simulate(ctrl, PAPER.plant, Disturbances.zeros(1, 20), engine="c")


class TestCompiledOnce:
    def test_one_signature(self):
        # every call above and below uses the same argument types: compiled once
        design, ref, plant, dist = case("three stages, Solution 1")
        simulate(controller(design, ref, stages=3), plant, dist)
        simulate_ensemble(
            controller(design, ref, stages=3), perturbed_plants(plant, 2, 0.01, 0), dist
        )
        draw = DisturbanceDraw(NOISE3, 2, (1, 2))
        simulate_ensemble(controller(design, ref, stages=3), plant, draw, keep="sae")
        assert compiled.compiled_available()
        assert len(compiled._kernel().signatures) == 1

    def test_second_process_loads_the_cache(self):
        simulate(controller(paper_cascade(), step_ref(20)), PAPER.plant, Disturbances.zeros(1, 20))
        code = (
            "import cascade_ilc.engine._compiled as c;"
            "from cascade_ilc.scenarios import paper_scenario, make_controller;"
            "from cascade_ilc.simulation import Disturbances, simulate;"
            "p = paper_scenario();"
            "simulate(make_controller(p, 'solution2'), p.plant, Disturbances.zeros(1, p.T),"
            " engine='compiled');"
            "s = c._kernel().stats; print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
        )
        hits, misses = map(int, out.stdout.split())
        assert (hits, misses) == (1, 0)


class TestValidation:
    @pytest.mark.parametrize(
        ("change", "match"),
        [
            ({"plant": object()}, "plant must have stages, start_batch"),
            ({"plant": PLANT3}, "the plant has 3 stages, the controller 2"),
            ({"disturbances": 3}, "disturbances must be Disturbances or a DisturbanceDraw"),
            ({"disturbances": Disturbances.zeros(2, 21)}, "cover t = 0..21"),
            ({"disturbances": Disturbances.zeros(2, 20, 3)}, "the disturbances 3"),
            ({"disturbances": DisturbanceDraw(NOISE2, 2, (1, 2))}, "describe one run"),
            ({"aborts": {5: 1}}, "aborts row must be an integer in 0..1"),
            ({"learn_aborted": 1}, "learn_aborted must be True or False"),
        ],
    )
    def test_bad_arguments(self, change, match):
        args = {
            "plant": PAPER.plant,
            "disturbances": Disturbances.zeros(2, 20),
        } | change
        extra = {k: v for k, v in args.items() if k not in ("plant", "disturbances")}
        ctrl = controller(paper_cascade(), step_ref(20))
        with pytest.raises(SimulationError, match=match):
            simulate(ctrl, args["plant"], args["disturbances"], **extra)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"specs": [SignalSpec()]}, "specs must be a sequence of SignalSpec"),
            ({"batches": 0}, "batches must be an integer >= 1"),
            ({"seeds": -1}, "seeds must be an integer >= 0"),
            ({"seeds": []}, "seeds must be"),
        ],
    )
    def test_bad_draw(self, kwargs, match):
        args = {"specs": NOISE2, "batches": 2, "seeds": 0} | kwargs
        with pytest.raises(SimulationError, match=match):
            DisturbanceDraw(**args)

    def test_draw_realize(self):
        draw = DisturbanceDraw(NOISE2, 3, seeds=(4, 5))
        np.testing.assert_array_equal(draw.realize(10, 1).d, Disturbances.draw(NOISE2, 3, 10, 5).d)
        assert draw.stages == 2 and draw.seeds == (4, 5)

    def test_draw_values_table_by_blocks(self, monkeypatch):
        # explicit per-batch values rows follow the blocks (SignalSpec.realize(first=))
        values = np.arange(6 * 21, dtype=float).reshape(6, 21)
        specs = (SignalSpec(values=values), SignalSpec(noise=1.0))
        design, ref = paper_cascade(), step_ref(20)
        full = simulate(controller(design, ref), PAPER.plant, Disturbances.draw(specs, 6, 20, 0))
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * 21 * 8 * 2)
        part = simulate(controller(design, ref), PAPER.plant, DisturbanceDraw(specs, 6, 0), keep=1)
        np.testing.assert_array_equal(part.d, full.d)
        np.testing.assert_array_equal(part.u, full.u)

    def test_result_checks(self):
        y, u = np.zeros((2, 1, 3)), np.zeros((1, 3))
        with pytest.raises(SimulationError, match="kept must be increasing"):
            SimulationResult("", np.ones(3), y, u, y, kept=[3], sae=np.zeros(2), rmse=np.zeros(2))
        with pytest.raises(SimulationError, match="give both sae and rmse"):
            SimulationResult("", np.ones(3), y, u, y, kept=[2], sae=np.zeros(2))
        with pytest.raises(SimulationError, match="must be given when not every batch"):
            SimulationResult("", np.ones(3), y, u, y, kept=[2])
        res = SimulationResult("", np.ones(3), y, u, y, kept=[2], sae=np.zeros(2), rmse=np.ones(2))
        assert not res.y.flags.writeable and res.kept.tolist() == [2] and res.batches == 2


class TestPerturbedPlants:
    def test_the_documented_draw(self):
        # every coefficient times 1 + scale n, n standard normal from default_rng(seed)
        # drawn stage by stage (A then B), member by member; A[0] = 1 and zeros kept
        a = perturbed_plants(PAPER.plant, 4, 0.1, seed=3)
        assert a == perturbed_plants(PAPER.plant, 4, 0.1, seed=3) and len(a) == 4
        rng = np.random.default_rng(3)
        for c in a:
            for st, nominal in zip(c.stages, PAPER.plant.stages, strict=True):
                A = nominal.A * (1.0 + 0.1 * rng.standard_normal(nominal.A.size))
                B = nominal.B * (1.0 + 0.1 * rng.standard_normal(nominal.B.size))
                np.testing.assert_array_equal(st.A[1:], A[1:])
                np.testing.assert_array_equal(st.B, B)
                assert st.A[0] == 1.0 and st.name == nominal.name
                np.testing.assert_array_equal(st.B == 0, nominal.B == 0)  # b_0 = 0 kept
        assert a[0] != a[1]

    def test_zero_scale_is_nominal(self):
        assert perturbed_plants(PAPER.plant, 2, 0.0, seed=0) == (PAPER.plant, PAPER.plant)

    @pytest.mark.parametrize(
        ("args", "match"),
        [
            ((PAPER.plant.outer, 2, 0.1, 0), "cascade must be a Cascade"),
            ((PAPER.plant, 0, 0.1, 0), "count must be an integer >= 1"),
            ((PAPER.plant, 2, -0.1, 0), "scale must be a finite number >= 0"),
            ((PAPER.plant, 2, 0.1, -3), "seed must be an integer >= 0"),
            ((PAPER.plant, 2, "x", 0), "scale must be a number"),  # a make mutate survivor
        ],
    )
    def test_bad_arguments(self, args, match):
        with pytest.raises(SimulationError, match=match):
            perturbed_plants(*args)

    def test_every_coefficient_has_its_own_draw(self):
        # the docstring: "n ... drawn afresh for every coefficient" (a make mutate survivor
        # drew one n per polynomial): the relative changes of b_1, b_2 and of a_1, a_2 differ
        nominal = Cascade.of(SubProcess([1, -1.2, 0.5], [0, 0.4, 0.3]), SubProcess([1, -0.6], [1]))
        (plant,) = perturbed_plants(nominal, 1, 0.1, seed=5)
        outer = plant.stages[0]
        rb = outer.B[1:] / nominal.outer.B[1:]
        ra = outer.A[1:] / nominal.outer.A[1:]
        assert rb[0] != rb[1] and ra[0] != ra[1]


class TestResultsShareNoWritableMemory:
    def test_engine_hands_over_read_only_arrays(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        res = simulate(controller(design, ref), plant, dist)
        assert not res.y.flags.writeable and not res.u.flags.writeable
        assert np.shares_memory(res.d, dist.d)  # the frozen disturbances, not a copy
        part = simulate(controller(design, ref), plant, dist, keep="sae")
        assert not part.sae.flags.writeable and not part.y.flags.writeable

    def test_writable_input_is_copied(self):
        # SimulationResult keeps only arrays nothing can write; a read-only view of a
        # writable array is copied, so the result cannot change under it.
        y, u, d = np.zeros((2, 1, 3)), np.zeros((1, 3)), np.zeros((2, 1, 3))
        view = y.view()
        view.setflags(write=False)
        res = SimulationResult("", np.ones(3), view, u, d)
        y[0, 0, 0] = 5.0
        assert res.y[0, 0, 0] == 0.0 and not np.shares_memory(res.u, u)
        frozen_y = np.zeros((2, 1, 3))
        frozen_y.setflags(write=False)
        assert SimulationResult("", np.ones(3), frozen_y, u, d).y is frozen_y


class TestWhatIsKeptBetweenRuns:
    """A plant's arrays (kept on the cascade) and a law's layout (on the law) serve many
    runs: each design and plant still gets its own numbers, and no controller's state."""

    def test_two_designs_on_two_plants_interleaved(self):
        ref, dist = step_ref(60), Disturbances.draw(NOISE2, 4, 60, 3)
        designs = (paper_cascade(), paper_baseline())
        plants = (PAPER.plant, Cascade.of(SubProcess([1, -0.5], [0, 0.8]), SubProcess([1], [1])))
        first = {}
        for i, design in enumerate(designs):
            for j, plant in enumerate(plants):
                first[i, j] = simulate(controller(design, ref), plant, dist, engine="compiled")
                assert_same_run(first[i, j], reference_run(design, ref, plant, dist))
        advanced = controller(designs[0], ref)  # a controller advanced in between ...
        simulate(advanced, plants[0], dist, engine="compiled")
        for (i, j), res in first.items():  # ... and every run again, in the other order
            again = simulate(controller(designs[i], ref), plants[j], dist, engine="compiled")
            np.testing.assert_array_equal(again.u, res.u)  # bit for bit: nothing leaked
            np.testing.assert_array_equal(again.sae, res.sae)
        # the four runs do differ (a cache shared between them would show)
        us = [res.u for res in first.values()]
        assert all(not np.allclose(a, b) for k, a in enumerate(us) for b in us[k + 1 :])

    def test_plant_arrays_are_kept_on_each_cascade(self):
        pa, pb = _plants_of((PAPER.plant,)), _plants_of((PLANT3,))
        assert _plants_of((PAPER.plant,)) is pa  # found again, not rebuilt
        for plants, cascade in ((pa, PAPER.plant), (pb, PLANT3)):  # each its own, zero-padded
            for i, st in enumerate(cascade.stages):
                np.testing.assert_array_equal(plants.A[0, i, : st.A.size], st.A)
                np.testing.assert_array_equal(plants.B[0, i, : st.B.size], st.B)
                assert not plants.A[0, i, st.A.size :].any()
                assert not plants.B[0, i, st.B.size :].any()

    def test_handed_back_controller_steps_on_as_step_by_step(self):
        # the compiled run hands its memory back unchecked, and the controller computes
        # what that memory fixes only when its next batch starts: batches run step by step
        # before and after a compiled run are those of a controller that ran every batch
        # step by step (here after a batch started, and aborted, from the older memory)
        design, ref, plant, _ = case("three stages, other plant orders")
        before, during, after = (Disturbances.draw(NOISE3, 2, 50, s) for s in (4, 5, 6))
        mixed, slow = controller(design, ref), controller(design, ref)
        for c, middle in ((mixed, "compiled"), (slow, "python")):
            simulate(c, plant, before, engine="python")
            c.start_batch()
            c.step([1.0, 2.0])
            c.abort_batch()  # not learned from: the memory is still the last batch of before
            simulate(c, plant, during, engine=middle)
        assert_same_state(mixed, slow)
        assert_same_run(*(simulate(c, plant, after, engine="python") for c in (mixed, slow)))


class TestSpecializedKernels:
    """Kernels generated for one structure (cascade_ilc._kernels) give the same numbers."""

    @pytest.fixture(autouse=True)
    def always(self, monkeypatch):
        from cascade_ilc import _kernels

        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)  # every run specializes
        # no kernel loaded yet in this process: a kernel the test finds loaded, it loaded
        # (the files and numba's disk cache stay, so nothing recompiles)
        monkeypatch.setattr(_kernels, "_LOADED", {})
        monkeypatch.setattr(_kernels, "_FAILED", set())

    def specialized(self, design, plant, observed=None):
        from cascade_ilc import _kernels

        rows = (0,) if not hasattr(design, "C") else (observed or tuple(range(design.stages)))
        plants = _plants_of((plant,))
        law = StepLaw.of(design.law, rows, plants.stages)
        key = _kernels.structure(plants.stages, plants.n.tolist(), plants.m.tolist(), *law.shape)
        return (*key, 0) in _kernels._LOADED

    @pytest.mark.parametrize(
        "name",
        [
            "paper, Solution 2 (mismatch, noise)",
            "paper, Solution 1 (explodes)",
            "three stages, other plant orders",
            "diverges in batch 1",
        ],
    )
    def test_cases(self, name):
        # the paper's two laws, three stages, and a divergence (every code path)
        design, ref, plant, dist = case(name)
        assert_both_agree(both(design, ref, plant, dist))
        assert self.specialized(design, plant)

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_random_chains_with_filter_and_recorded_batch(self, seed):
        # random S = 2..4, orders, horizons; a learning filter; a recorded batch 0
        rng = np.random.default_rng(100 + seed)
        S = 2 + seed % 3
        model, plant = random_chain(rng, S), random_chain(rng, S)
        N = int(rng.integers(S, 8))
        M = int(rng.integers(1, N + 1))
        T, K = int(rng.integers(5, 30)), 3
        filt = LearningFilter(1.2, 2)
        design = design_cascade(
            model, N, M, 1.0, rng.uniform(0, 5), rng.uniform(1, 10), learning_filter=filt
        )
        ref = rng.normal(size=T + 1) * 10
        dist = Disturbances.draw([SignalSpec(noise=1.0)] * S, K, T, seed)
        batch0 = BatchRecord(rng.normal(size=(S, T + 1)), rng.normal(size=T + 1))
        assert_both_agree(both(design, ref, plant, dist, initial_batch=batch0))
        unfiltered = dataclasses.replace(design, learning_filter=None)
        assert self.specialized(unfiltered, plant)

    @pytest.mark.parametrize("name", ["diverges in batch 6", "three stages, other plant orders"])
    def test_ensemble_in_lanes_with_divergent_members(self, name):
        # 6 members: one full block of 4 lanes and a partial one; per-lane plants
        from cascade_ilc import _kernels

        design, ref, plant, dist = case(name)
        plants = perturbed_plants(plant, 6, 0.3, seed=1)
        S = len(plant.stages)
        res = simulate_ensemble(controller(design, ref, stages=S), plants, dist)
        assert any(k[-1] == _kernels.LANES for k in _kernels._LOADED)
        for e, p in enumerate(plants):
            assert_same_run(res[e], reference_run(design, ref, p, dist))
        if name.startswith("diverges"):
            assert any(d is not None for d in res.diverged_at)  # some members do diverge
            assert any(d is None for d in res.diverged_at)  # and some do not

    def test_source_is_plain_python_in_the_general_kernels_order(self):
        from cascade_ilc import _kernels

        key = _kernels.structure(2, (1, 1), (1, 0), (0, 1), (0, -1), (2, 1), 1)
        text = _kernels.source(key)
        compile(text, "<kernel>", "exec")  # valid Python
        # y0(t) = d0 - a0_1 y0(t-1) + b0_1 y1(t-1) (b0_0 y1(t) left out: not measured yet)
        stage0 = ["x0_0 = d[de, 0, kk, t]", "x0_0 -= a0_1 * x0_1", "x0_0 += b0_1 * x1_1"]
        assert "b0_0 *" not in text
        # the law's windows y0(t-1..t), y1(t-1) and the move, in registers, in the order of
        # _kernels.rank: what was ready long before, then y1(t-1), then y0(t) (last)
        law = ["u = ff[t] + x2_1", "u += w0_0 * x0_1", "u += g0 * (x2_1 - x2_2)"]
        law += ["u += w1_0 * x1_1", "u += w0_1 * x0_0"]
        lines = [line.strip() for line in text.splitlines()]
        for block in (stage0, law):
            at = lines.index(block[0])
            assert lines[at : at + len(block)] == block


class TestMutationKillers:
    """Tests that fail on the engine's surviving mutants (docs/mutation.md, "The engine")."""

    @pytest.fixture
    def fresh_kernels(self, monkeypatch):
        # no kernel loaded or failed yet in this process: what a test asserts was loaded
        # was loaded by it (the files and numba's disk cache stay, so nothing recompiles)
        from cascade_ilc import _kernels

        monkeypatch.setattr(_kernels, "_LOADED", {})
        monkeypatch.setattr(_kernels, "_FAILED", set())
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)  # every run specializes
        return _kernels

    def key_of(self, spec, lanes):
        from cascade_ilc import _kernels

        law, plants = spec.law, spec.plants
        shape = law.shape
        key = _kernels.structure(plants.stages, plants.n.tolist(), plants.m.tolist(), *shape)
        return (*key, lanes)

    def test_drawn_blocks_are_the_documented_draw(self):
        # DisturbanceDraw's docstring: member e gets Disturbances.draw(specs, K, T, seeds[e]);
        # uniform and gaussian noise are drawn straight into the block (_Reader.draw_into)
        specs = (
            SignalSpec(offset=1.0, noise=0.5),
            SignalSpec(sinusoids=((2.0, 0.1, 0.3),), noise=1.5, noise_kind="gaussian"),
            SignalSpec(offset=-2.0),
        )
        T, K = 12, 3
        reader = _Source(DisturbanceDraw(specs, K, seeds=(7, 8)), T).open(1, 2)
        first, rest = reader.block(0, 1), reader.block(1, K)  # two blocks, one stream
        expected = Disturbances.draw(specs, K, T, 8).d  # member 1: seed 8
        np.testing.assert_array_equal(first[0], expected[:, :1])
        np.testing.assert_array_equal(rest[0], expected[:, 1:])
        assert np.all(expected[2] == -2.0)  # the noiseless stage is its offset alone

    def test_band_of_an_all_zero_row(self):
        # by hand: row 0 and row 3 are all zero, so their band is empty (lo = hi = 0);
        # row 1 has nonzeros in columns 1..2 (hi = 3), row 2 in column 0 (hi = 1)
        q = np.array([[0.0, 0, 0], [0, 2, 3], [1, 0, 0], [0, 0, 0]])
        lo, hi = compiled._band(q)
        assert lo.dtype == hi.dtype == np.int64
        np.testing.assert_array_equal(lo, [0, 1, 0, 0])
        np.testing.assert_array_equal(hi, [0, 3, 1, 0])

    def test_scalar_kernel_with_three_past_moves(self, fresh_kernels):
        # Solution 1 on the three-stage model has q = 3 past moves (law.shape[-1]): the
        # generated moves' terms u(c-q+j) - u(c-q+j-1) differ from a wrong index only
        # for q >= 2; the step-by-step controller is the reference
        design, ref, plant, dist = case("three stages, Solution 1")
        source = _Source(dist, ref.size - 1)
        ctrl = controller(design, ref, stages=3)
        spec = driver.spec_of(ctrl, (plant,), source, driver.kept_batches("all", dist.batches))
        assert spec.law.shape[-1] == 3
        key = self.key_of(spec, 0)
        assert compiled._Compiled(spec).kernel is fresh_kernels._LOADED[key]  # this one runs
        assert_both_agree(both(design, ref, plant, dist))
        assert key not in fresh_kernels._FAILED

    def test_lane_kernel_is_loaded_and_runs(self, fresh_kernels):
        # 5 members: lanes (LANES = 4) for a block and a partial one. The kernel that runs
        # must be the lane kernel (a source that does not compile would leave the general
        # kernel running, with the same numbers); three stages whose middle stage reads
        # y_2(t-1), y_2(t-2) (PLANT3: m_1 = 2), a row the sample has not computed yet
        design, ref, plant, dist = case("three stages, other plant orders")
        plants = perturbed_plants(plant, 5, 0.2, seed=1)
        source = _Source(dist, ref.size - 1)
        ctrl = controller(design, ref)
        spec = driver.spec_of(ctrl, plants, source, driver.kept_batches("all", dist.batches))
        key = self.key_of(spec, fresh_kernels.LANES)
        assert compiled._Compiled(spec).kernel is fresh_kernels._LOADED[key]
        assert key not in fresh_kernels._FAILED
        ens = simulate_ensemble(ctrl, plants, dist, engine="compiled")
        for e in (0, 4):  # a full lane block and the partial one
            assert_same_run(ens[e], reference_run(design, ref, plants[e], dist))

    def test_a_stale_kernel_file_is_rewritten(self, fresh_kernels, monkeypatch, tmp_path):
        # load() writes source(key) whenever the cached file differs from it (a stale
        # file from an older version or an edit); the signature call stops before numba
        # compiles, so the test checks the file alone, fast
        monkeypatch.setenv("CASCADE_ILC_KERNELS", str(tmp_path))
        shape = fresh_kernels.structure(2, (1, 1), (1, 0), (0, 1), (0, -1), (2, 1), 1)
        key = (*shape, 0)
        path = fresh_kernels._path(key)
        assert path.parent == tmp_path
        path.write_text("kernel = None  # stale\n", encoding="utf-8")

        def signature():
            raise RuntimeError("stop before compiling")

        try:
            assert fresh_kernels.load(key, signature) is None  # it failed, as asked
        finally:
            sys.modules.pop(path.stem, None)
        assert path.read_text(encoding="utf-8") == fresh_kernels.source(shape)
        assert key in fresh_kernels._FAILED and not fresh_kernels.cached(key)

    def test_executor_runs_chunks_and_joins_them_in_order(self):
        from concurrent.futures import ThreadPoolExecutor

        class Recording(ThreadPoolExecutor):
            def __init__(self, workers):
                super().__init__(workers)
                self.parts = []

            def submit(self, fn, *args, **kwargs):
                self.parts.append(args[0])
                return super().submit(fn, *args, **kwargs)

        # 9 members, three times test_divergent_members' plants: 1, 2 of every 3 diverge
        design, ref = paper_cascade(), step_ref(60)
        plants = (PAPER.plant, unstable_plant(20.0), unstable_plant(60.0)) * 3
        dist = Disturbances.draw(NOISE2, 8, 60, 1)
        alone = simulate_ensemble(controller(design, ref), plants, dist, label="mc", keep=3)
        with Recording(2) as ex:
            split = simulate_ensemble(
                controller(design, ref), plants, dist, label="mc", keep=3, executor=ex
            )
        # _ensemble_on: chunks of ceil(E / (4 per worker x 2)) = ceil(9 / 8) = 2 members,
        # consecutive, the last one shorter
        assert ex.parts == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 9)]
        assert split.label == "mc" and len(split) == 9
        assert split.diverged_at == alone.diverged_at
        assert [d is None for d in split.diverged_at] == [True, False, False] * 3
        np.testing.assert_array_equal(split.kept, alone.kept)
        np.testing.assert_array_equal(split.reference, ref)
        for name in ("y", "u", "d", "sae", "rmse"):
            np.testing.assert_array_equal(getattr(split, name), getattr(alone, name))

    def test_shared_draw_in_blocks(self, monkeypatch):
        # one DisturbanceDraw seed shared by 3 members, run in blocks of 3 batches of one
        # member: every member reads the one stream (_Reader's shared selection)
        design, ref = paper_cascade(), step_ref(30)
        draw = DisturbanceDraw(NOISE2, 7, seeds=(3,))
        plants = perturbed_plants(PAPER.plant, 3, 0.03, seed=2)
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * 31 * 8 * 3)  # 3 batches of one member
        blocks = simulate_ensemble(controller(design, ref), plants, draw)
        expected = Disturbances.draw(NOISE2, 7, 30, 3)  # DisturbanceDraw's docstring
        for e in range(3):
            np.testing.assert_array_equal(blocks.d[e], expected.d)
            single = simulate(controller(design, ref), plants[e], expected)
            np.testing.assert_array_equal(blocks.u[e], single.u)

    def test_a_long_run_specializes_before_any_kernel_is_on_disk(self, monkeypatch, tmp_path):
        # _specialized: a run of >= SPECIALIZE_SAMPLES samples asks _kernels.load for its
        # kernel even when none was written before (an empty cache directory); a shorter
        # one does not. load is replaced by a recorder: nothing compiles
        from cascade_ilc import _kernels

        monkeypatch.setenv("CASCADE_ILC_KERNELS", str(tmp_path))
        monkeypatch.setattr(_kernels, "_LOADED", {})
        asked = []
        monkeypatch.setattr(_kernels, "load", lambda key, signature: asked.append(key) or "k")
        design, ref, plant, dist = case("three stages, Solution 1")
        source = _Source(dist, ref.size - 1)
        ctrl = controller(design, ref, stages=3)
        spec = driver.spec_of(ctrl, (plant,), source, driver.kept_batches("all", dist.batches))
        samples = dist.batches * ref.size  # one member: 4 batches of T + 1 = 51 samples
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", samples)
        assert compiled._specialized(spec) == "k" and asked == [self.key_of(spec, 0)]
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", samples + 1)
        assert compiled._specialized(spec) is None and len(asked) == 1


class TestMoreMutationKillers:
    """Tests that fail on the engine's last real survivors (docs/mutation.md, "The engine")."""

    @pytest.mark.parametrize("per_block", [128, 2])
    def test_batch_of_a_draw_is_its_row_of_the_draw(self, monkeypatch, per_block):
        # batch_of's docstring: batch j of a drawn source is drawn again from the start,
        # so it is row j of Disturbances.draw(specs, K, T, seed) (DisturbanceDraw's
        # docstring); per_block = 2 draws the batches before j in several blocks
        from cascade_ilc.engine import _disturbances

        monkeypatch.setattr(_disturbances, "DRAW_BATCHES", per_block)
        T, K = 10, 5
        source = _Source(DisturbanceDraw(NOISE3, K, seeds=(5,)), T)
        expected = Disturbances.draw(NOISE3, K, T, 5).d
        assert not np.allclose(expected[:, 0], expected[:, 1])  # the streams matter
        for j in range(K):
            np.testing.assert_array_equal(_disturbances.batch_of(source, j), expected[:, j])

    def test_a_list_with_a_non_disturbances_item_is_refused(self):
        # disturbance_source: a sequence must hold Disturbances only, else the library's
        # error naming the argument (not an AttributeError from _Source)
        from cascade_ilc.engine._disturbances import disturbance_source

        dist = Disturbances.draw(NOISE2, 2, 10, 0)
        for bad in ([dist, "noise"], [dist, dist.d], ["noise"]):
            with pytest.raises(SimulationError, match="disturbances must be Disturbances"):
                disturbance_source(bad, 10)

    def test_overflow_path_draws_from_the_stream(self):
        # _Reader.draw_into: when max|base| + 40 noise is not finite (gaussian noise 1e307:
        # 4e308 > float max) the block comes from spec.realize with the stage's stream;
        # 1e307 n itself stays finite, so the numbers are Disturbances.draw's, block by block
        specs = (SignalSpec(noise=1.0), SignalSpec(noise=1e307, noise_kind="gaussian"))
        T, K = 8, 3
        reader = _Source(DisturbanceDraw(specs, K, seeds=(4,)), T).open(0, 1)
        first, rest = reader.block(0, 1), reader.block(1, K)
        expected = Disturbances.draw(specs, K, T, 4).d  # DisturbanceDraw's docstring
        assert np.all(np.isfinite(expected)) and np.max(np.abs(expected[1])) > 1e306
        np.testing.assert_array_equal(first[0], expected[:, :1])
        np.testing.assert_array_equal(rest[0], expected[:, 1:])
        # a sum that does overflow (offset 1e308 + noise 1e308): the error of realize, d1's
        huge = (SignalSpec(noise=1.0), SignalSpec(offset=1e308, noise=1e308))
        with pytest.raises(SimulationError, match="overflows"):
            Disturbances.draw(huge, K, T, 4)
        reader = _Source(DisturbanceDraw(huge, K, seeds=(4,)), T).open(0, 1)
        # (no numpy warning from draw_into's own bound 1e308 + 1e308: warnings are errors)
        with pytest.raises(SimulationError, match=r"^d1: the disturbance overflows"):
            reader.block(0, K)

    def test_nine_banded_filters_one_after_another(self, monkeypatch):
        # _Compiled keeps the bands of at most 8 filter matrices (_BANDS) and evicts the
        # oldest for a ninth: nine filters whose recursion does not hold (_recursion is
        # None: very low cut-off, high order, found by evaluating it) must each give the
        # step-by-step numbers to 1e-9
        from cascade_ilc.learning_filter import _recursion

        monkeypatch.setattr(compiled, "_BANDS", {})
        filters = [(0.005, order) for order in range(3, 9)] + [(0.008, o) for o in (5, 6, 7)]
        assert all(_recursion(c, o) is None for c, o in filters)
        ref = step_ref(30)
        dist = Disturbances.draw(NOISE2, 3, 30, 6)
        for cutoff, order in filters:
            design = filtered(paper_cascade(), cutoff, order)
            assert_both_agree(both(design, ref, PAPER.plant, dist))
            assert len(compiled._BANDS) <= 8  # the cache's size
        assert len(compiled._BANDS) == 8


# Disturbances.draw(_RECORDED_SPECS, 2, 2, 11), printed by main at 90e7e26 (float.hex)
# before drawing went into buffers and into the kernels: every later path must give them
_RECORDED_SPECS = (
    SignalSpec(offset=0.5, noise=2.0),
    SignalSpec(sinusoids=((1.0, 0.3, 0.2),), noise=0.7, noise_kind="gaussian"),
)
_RECORDED = [
    "0x1.07eb1175711bdp+1", "0x1.dc053ceae2592p+0", "0x1.2acf97f243e3cp+0",
    "-0x1.29b8f842c1cd0p-1", "0x1.4d7bc24a53848p+0", "-0x1.29856a09ed828p-2",
    "0x1.3124b385309bap-1", "-0x1.87f4e8453bb98p-4", "0x1.211279b2ead48p+0",
    "-0x1.1300ecf27d1b0p-2", "0x1.0a2460e536988p-1", "-0x1.e593285186132p-2",
]  # fmt: skip


def _recorded_draw() -> np.ndarray:
    """``_RECORDED`` as the ``(stages, batches, T + 1)`` array of the draw."""
    return np.array([float.fromhex(x) for x in _RECORDED]).reshape(2, 2, 3)


class TestDrawnBlocks:
    """DisturbanceDraw through the kernel: the numbers of Disturbances.draw, block by block.

    Drawn blocks are written into one buffer (engine._disturbances._Blocks) on the calling
    thread, just before the kernel runs them.
    """

    T = 20
    # one of each kind of stage (SignalSpec's docstring), beside a noisy d1
    KINDS: typing.ClassVar = {
        "uniform with offset": SignalSpec(offset=0.5, noise=2.0),
        "gaussian with sinusoid": SignalSpec(
            sinusoids=((1.0, 0.3, 0.2),), noise=0.7, noise_kind="gaussian"
        ),
        "no noise: sinusoid alone": SignalSpec(sinusoids=((5.0, 0.05, 0.0),)),
        "no noise at all": SignalSpec(),
        "values repeated + noise": SignalSpec(values=np.linspace(-1.0, 1.0, 21), noise=0.3),
        "values per batch": SignalSpec(values=np.arange(9 * 21.0).reshape(9, 21) / 50),
        "large gaussian (realize's path)": SignalSpec(noise=1e307, noise_kind="gaussian"),
        "large uniform (realize's path: 2 noise overflows)": SignalSpec(noise=1e308),
        "uniform with an awkward amplitude": SignalSpec(offset=-1e-7, noise=1.0 / 3.0),
    }

    def test_the_numbers_recorded_before_the_change(self):
        # Disturbances.draw(specs, 2, 2, 11) printed by main at 90e7e26 (float.hex), before
        # drawing went into buffers: a run drawn batch by batch gives the same numbers
        specs, expected = _RECORDED_SPECS, _recorded_draw()
        np.testing.assert_array_equal(Disturbances.draw(specs, 2, 2, 11).d, expected)
        reader = _Source(DisturbanceDraw(specs, 2, 11), 2).open(0, 1)
        drawn = np.concatenate([reader.block(0, 1)[0], reader.block(1, 2)[0]], axis=1)
        np.testing.assert_array_equal(drawn, expected)

    @pytest.mark.parametrize("kind", list(KINDS))
    @pytest.mark.parametrize("K, per_block", [(1, 1), (7, 3), (9, 2), (9, 9)])
    def test_drawn_equals_given(self, monkeypatch, kind, K, per_block):
        # simulate with DisturbanceDraw(specs, K, seed) is simulate with
        # Disturbances.draw(specs, K, T, seed) (DisturbanceDraw's docstring), to the bit:
        # the kernel reads the same d; K = 7 in blocks of 3 leaves a shorter last block
        specs = (self.KINDS[kind], SignalSpec(noise=1.5))
        T, ref = self.T, step_ref(self.T)
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * (T + 1) * 8 * per_block)
        given = simulate(
            controller(paper_cascade(), ref), PAPER.plant, Disturbances.draw(specs, K, T, 5)
        )
        drawn = simulate(
            controller(paper_cascade(), ref), PAPER.plant, DisturbanceDraw(specs, K, 5)
        )
        for name in ("d", "y", "u", "sae"):
            np.testing.assert_array_equal(getattr(drawn, name), getattr(given, name))

    @pytest.mark.parametrize("groups", [((0, 2), (2, 3)), ((0, 1), (1, 2), (2, 3))])
    def test_blocks_of_a_plan_are_the_draw(self, groups):
        # _Blocks hands out the plan's blocks in order, from one buffer reused: copies of
        # them are Disturbances.draw's, every kind of stage, several members (seeds);
        # groups of one member each reuse the repeatable rows the one before wrote
        specs = (*tuple(self.KINDS.values())[:4], self.KINDS["values per batch"])
        T, K, seeds = self.T, 9, (3, 4, 5)
        source = _Source(DisturbanceDraw(specs, K, seeds), T)
        plan = [(e0, e1, k0, min(K, k0 + 4)) for e0, e1 in groups for k0 in (0, 4, 8)]
        got = np.empty((3, len(specs), K, T + 1))
        blocks = _Blocks(source)
        for e0, e1, k0, k1 in plan:
            block = blocks.get((e0, e1, k0, k1))
            assert not block.flags.writeable
            got[e0:e1, :, k0:k1] = block
        for e, seed in enumerate(seeds):
            np.testing.assert_array_equal(got[e], Disturbances.draw(specs, K, T, seed).d)

    @pytest.mark.parametrize("noise, added", [(2.0, False), (5e-324, True)])
    def test_a_zero_base_is_added_only_where_it_may_change_a_sign(self, noise, added):
        # _Reader.fixed: a zero base under uniform noise is not added (x + 0 is x), unless
        # the noise is so small that (2 noise)(r - 0.5) underflows to -0.0 (noise = the
        # least subnormal: |r - 0.5| < 1/4 does), which + 0.0 turns into +0.0 as realize
        # does: the draws equal Disturbances.draw's, sign bits too
        T, K = self.T, 3
        specs = (SignalSpec(noise=noise), SignalSpec(noise=noise))
        reader = _Source(DisturbanceDraw(specs, K, 3), T).open(0, 1)
        got = reader.block(0, K)[0]
        assert (reader.fixed(0, specs[0])[0] is not None) == added
        expected = Disturbances.draw(specs, K, T, 3).d
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(np.signbit(got), np.signbit(expected))
        assert (got == 0).any() == added  # the zeros whose sign is at stake

    def test_a_group_stopped_early_leaves_the_next_its_own_streams(self):
        # the driver skips the rest of a group whose members all diverged: the next group
        # (its own streams) draws from its first batch, whatever the last one drew
        T, K = self.T, 4
        blocks = _Blocks(_Source(DisturbanceDraw(NOISE2, K, (6, 8)), T))
        blocks.get((0, 1, 0, 2))
        block = blocks.get((1, 2, 0, 2))
        np.testing.assert_array_equal(block[0], Disturbances.draw(NOISE2, K, T, 8).d[:, :2])

    def test_a_stage_without_noise_is_not_drawn(self, monkeypatch):
        # a zero-amplitude stage takes nothing from its stream (its generator's state is
        # the fresh one after the run), its rows are written once into the buffer (and
        # once more for the shorter last block), and a run with two such stages is the
        # run with Disturbances.zeros, to the bit
        from cascade_ilc.engine import _disturbances

        T, K = self.T, 7
        specs = (SignalSpec(offset=2.0), SignalSpec(noise=1.0))
        source = _Source(DisturbanceDraw(specs, K, 0), T)
        writes = []
        real = _disturbances._Reader.draw_into
        monkeypatch.setattr(
            _disturbances._Reader,
            "draw_into",
            lambda self, out, i, spec, rng: writes.append(i) or real(self, out, i, spec, rng),
        )
        plan = [(0, 1, k0, min(K, k0 + 2)) for k0 in range(0, K, 2)]  # 2, 2, 2, 1 batches
        blocks = _Blocks(source)
        for item in plan:
            blocks.get(item)
        # the noisy stage is drawn by engine._pcg.fill (not draw_into), its stream left
        # after K (T + 1) draws; the quiet one's stream is the fresh one
        from cascade_ilc.engine import _pcg

        states = blocks.reader[1].pcg[1][0]
        fresh = np.random.default_rng(np.random.SeedSequence(0).spawn(2)[0])
        np.testing.assert_array_equal(states[0], _pcg.state_of(fresh))
        assert writes.count(0) == 2 and writes.count(1) == 0 and blocks.reader[1].drawn == {1}
        noisy = np.random.default_rng(np.random.SeedSequence(0).spawn(2)[1])
        noisy.random(K * (T + 1))
        np.testing.assert_array_equal(states[1], _pcg.state_of(noisy))
        monkeypatch.undo()
        ref = step_ref(T)
        zeros = simulate(controller(paper_cascade(), ref), PAPER.plant, Disturbances.zeros(K, T))
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * (T + 1) * 8 * 3)
        draw = DisturbanceDraw((SignalSpec(), SignalSpec()), K, 0)
        quiet = simulate(controller(paper_cascade(), ref), PAPER.plant, draw)
        for name in ("d", "y", "u", "sae"):
            np.testing.assert_array_equal(getattr(quiet, name), getattr(zeros, name))

    @pytest.mark.parametrize("per_block", [3, 14])
    def test_ensembles(self, monkeypatch, per_block):
        # simulate_ensemble with a DisturbanceDraw in blocks of 3 batches of one member,
        # or of all 7 batches of 2 members (_drawn's plan from BLOCK_BYTES): member e is
        # the single run with Disturbances.draw(specs, K, T, seeds[e])
        T, K, ref = self.T, 7, step_ref(self.T)
        specs = (SignalSpec(offset=1.0), SignalSpec(noise=2.0, noise_kind="gaussian"))
        seeds = (9, 1, 4, 7, 2)
        plants = perturbed_plants(PAPER.plant, len(seeds), 0.03, seed=2)
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * (T + 1) * 8 * per_block)
        ens = simulate_ensemble(
            controller(paper_cascade(), ref), plants, DisturbanceDraw(specs, K, seeds)
        )
        for e, seed in enumerate(seeds):
            given = Disturbances.draw(specs, K, T, seed)
            single = simulate(controller(paper_cascade(), ref), plants[e], given)
            np.testing.assert_array_equal(ens.d[e], given.d)
            np.testing.assert_array_equal(ens.u[e], single.u)
            np.testing.assert_array_equal(ens.sae[e], single.sae)

    def test_no_thread_is_left_running(self, monkeypatch):
        # a run stopped by an error, in the drawing (a per-batch values row that overflows
        # in the third block) or in the kernel, or cut short by an abort, leaves no
        # thread behind (blocks are drawn on the calling thread), and the abort's run is
        # the given one
        T, K, ref = self.T, 6, step_ref(self.T)
        values = np.zeros((K, T + 1))
        values[5, 3] = 1e308
        late = (SignalSpec(offset=1e308, values=values), SignalSpec(noise=1.0))
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * (T + 1) * 8 * 2)  # 3 blocks of 2
        before = threading.active_count()
        with pytest.raises(SimulationError, match=r"^d0: the disturbance overflows"):
            simulate(controller(paper_cascade(), ref), PAPER.plant, DisturbanceDraw(late, K, 0))
        assert threading.active_count() == before
        calls = []

        def failing(self, k0, d, run, reader=None):  # (reader: a kernel that draws)
            calls.append(k0)
            if len(calls) == 2:
                raise RuntimeError("stopped")
            return real(self, k0, d, run, reader)

        real = compiled._Compiled.run
        monkeypatch.setattr(compiled._Compiled, "run", failing)
        with pytest.raises(RuntimeError, match="stopped"):
            simulate(controller(paper_cascade(), ref), PAPER.plant, DisturbanceDraw(NOISE2, K, 0))
        assert calls == [0, 2] and threading.active_count() == before
        monkeypatch.setattr(compiled._Compiled, "run", real)
        cut = simulate(
            controller(paper_cascade(), ref),
            PAPER.plant,
            DisturbanceDraw(NOISE2, K, 0),
            aborts={2: 7},
        )
        given = simulate(
            controller(paper_cascade(), ref),
            PAPER.plant,
            Disturbances.draw(NOISE2, K, T, 0),
            aborts={2: 7},
        )
        assert threading.active_count() == before
        np.testing.assert_array_equal(cut.u, given.u)
        np.testing.assert_array_equal(cut.d, given.d)


class TestLaneKernel:
    """The ensemble kernel with members in SIMD lanes (``_kernels.lane_source``)."""

    @pytest.fixture
    def lanes_always(self, monkeypatch):
        # every ensemble runs the lane kernel, even one of fewer members than a block
        from cascade_ilc import _kernels

        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        monkeypatch.setattr(compiled, "lanes_for", lambda members: _kernels.LANES)
        return _kernels

    def loaded_lane_kernel(self, kernels):
        return any(key[-1] == kernels.LANES for key in kernels._LOADED)

    @pytest.mark.parametrize(("E", "cutoff"), [(1, None), (3, None), (6, None), (9, 1.0)])
    def test_any_member_count(self, lanes_always, E, cutoff):
        # E = 1 (three lanes idle), E < a block, E not a multiple of it, two blocks and a
        # member (with a learning filter): per-member plants and disturbances; each member
        # is its own step-by-step run, to 1e-9
        design, ref, plant, _ = case("paper, Solution 2 (mismatch, noise)")
        design = design if cutoff is None else filtered(design, cutoff, 2)
        # with a filter, plants closer to the nominal one: the recursive form and Q differ
        # by rounding, which a member whose signals grow batch by batch amplifies
        plants = perturbed_plants(plant, E, 0.2 if cutoff is None else 0.03, seed=E)
        dists = [Disturbances.draw(NOISE2, 4, ref.size - 1, seed=10 + e) for e in range(E)]
        ens = simulate_ensemble(controller(design, ref), list(plants), dists)
        assert self.loaded_lane_kernel(lanes_always)
        for e in range(E):
            assert_same_run(ens[e], reference_run(design, ref, plants[e], dists[e]))

    def test_a_lane_gone_to_inf_and_nan_leaves_the_others_alone(self, lanes_always):
        # member 1's outer pole at -1e60: y0 passes the divergence limit (1e100) at t = 2
        # of batch 1, and its lane, which runs on to the block's end, reaches inf and
        # then NaN (inf - inf); member 2 diverges in a later batch (pole at -20, the
        # "diverges in batch 6" case). Members 0 and 3 (a full block of 4) and 4 (the
        # next block) are their own step-by-step runs, to 1e-9, as are the stopped ones
        design, ref, _, dist = case("diverges in batch 6")
        ok = perturbed_plants(PAPER.plant, 5, 0.1, seed=4)
        plants = [ok[0], unstable_plant(1e60), unstable_plant(20.0), ok[3], ok[4]]
        ens = simulate_ensemble(controller(design, ref), plants, dist)
        assert self.loaded_lane_kernel(lanes_always)
        for e, p in enumerate(plants):
            assert_same_run(ens[e], reference_run(design, ref, p, dist))
        assert ens.diverged_at[1][0] == 1 and ens.diverged_at[2][0] > 1
        for e in (0, 3, 4):
            assert ens.diverged_at[e] is None
            assert np.all(np.isfinite(ens.y[e])) and np.all(np.isfinite(ens.sae[e]))

    def test_every_member_stops_in_one_block(self, lanes_always):
        # all four lanes of the block diverge in batch 1: no memory is handed on, every
        # member's later batches are NaN, as in four step-by-step runs
        design, ref, _, dist = case("diverges in batch 1")
        plants = [unstable_plant(a) for a in (60.0, 80.0, 1e60, 1e200)]
        ens = simulate_ensemble(controller(design, ref), plants, dist)
        for e, p in enumerate(plants):
            assert_same_run(ens[e], reference_run(design, ref, p, dist))
        assert all(d is not None and d[0] == 1 for d in ens.diverged_at)

    def test_sums_skip_t_0_even_where_its_square_overflows(self, lanes_always):
        # (50) and the RMSE sum t = 1..T: y_r(0) = 1e200 (never read by the law, whose
        # windows start at t + 1) squares to inf, which must not reach the sums (0 * inf
        # would be NaN); both paths skip it
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        ref = ref.copy()
        ref[0] = 1e200
        plants = perturbed_plants(plant, 5, 0.1, seed=2)
        ens = simulate_ensemble(controller(design, ref), plants, dist)
        for e in (0, 4):
            assert np.all(np.isfinite(ens.rmse[e]))
            assert_same_run(ens[e], reference_run(design, ref, plants[e], dist))

    @pytest.mark.parametrize("cutoff", [None, 1.0])
    def test_bit_equal_to_the_scalar_kernel(self, monkeypatch, cutoff):
        # the same operations in the same order (_kernels.lane_source's docstring): every
        # member of a lane block (E = 6 >= LANES) gives the numbers of the scalar
        # specialized kernel (E = 1) exactly, with a learning filter too (both kernels run
        # _kernels._filter_lines, each element of a vector on its own)
        from cascade_ilc import _kernels

        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        monkeypatch.setattr(_kernels, "_LOADED", {})
        design, ref, plant, _ = case("paper, Solution 2 (mismatch, noise)")
        design = design if cutoff is None else filtered(design, cutoff, 2)
        plants = perturbed_plants(plant, 6, 0.05, seed=3)
        dists = [Disturbances.draw(NOISE2, 5, ref.size - 1, seed=10 + e) for e in range(6)]
        ens = simulate_ensemble(controller(design, ref), list(plants), dists)
        for e in range(6):
            one = simulate(controller(design, ref), plants[e], dists[e], engine="compiled")
            for name in ("y", "u", "sae", "rmse"):
                np.testing.assert_array_equal(getattr(ens, name)[e], getattr(one, name))
        assert sorted(key[-1] for key in _kernels._LOADED) == [0, _kernels.LANES]

    @pytest.mark.parametrize("S", [2, 3, 4])
    def test_filter_of_every_order_on_short_batches(self, monkeypatch, S):
        # the learning filter in the lane kernel (_kernels._filter_lines, row by row on the
        # lanes): orders 1..8 (one to four sections, a real pole for odd orders), cut-offs
        # from 0.05 to 3.0, T = 1..10 (T mod 4 single steps only, then blocks of four),
        # three filters per T (every order on three or four T), E = 5 (a block of LANES = 4
        # and one member), from a recorded batch 0 on every other T. The first and last
        # member of each block equal the scalar kernel (E = 1) exactly (each element of a
        # vector is filtered on its own), and the step-by-step controller, which filters
        # with the matrix Q, to 1e-9
        from cascade_ilc import _kernels

        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        monkeypatch.setattr(_kernels, "_LOADED", {})
        rng = np.random.default_rng(700 + S)
        model, plant = random_chain(rng, S), random_chain(rng, S)
        design = design_cascade(model, S + 2, 2, 1.0, 1.0, 5.0)
        plants = perturbed_plants(plant, 5, 0.05, seed=S)
        filters = [(0.05, 1), (0.3, 2), (1.0, 3), (0.7, 4), (2.0, 5), (2.5, 6), (3.0, 7), (1.5, 8)]
        for T in range(1, 11):
            ref = rng.normal(size=T + 1) * 10
            dists = [Disturbances.draw([SignalSpec(noise=1.0)] * S, 3, T, e) for e in range(5)]
            batch0 = None
            if T % 2:
                batch0 = BatchRecord(rng.normal(size=(S, T + 1)) * 5, rng.normal(size=T + 1))
            for cutoff, order in (filters[(T + i) % 8] for i in range(3)):
                fd = filtered(design, cutoff, order)
                ens = simulate_ensemble(controller(fd, ref, batch0), list(plants), dists)
                for e in (0, 3, 4):
                    one = simulate(
                        controller(fd, ref, batch0), plants[e], dists[e], engine="compiled"
                    )
                    for name in ("y", "u", "sae", "rmse"):
                        np.testing.assert_array_equal(getattr(ens, name)[e], getattr(one, name))
                    expected = reference_run(fd, ref, plants[e], dists[e], initial_batch=batch0)
                    assert_same_run(ens[e], expected)
        assert sorted(key[-1] for key in _kernels._LOADED) == [0, _kernels.LANES]


class TestCompiledDraws:
    """Drawn disturbances by compiled code (engine._pcg): NumPy's numbers, to the bit.

    ``_pcg.fill`` draws the blocks of ``_Blocks``; a run of one member whose kernel is
    specialized draws inside the kernel (``_kernels._Draws``), one batch ahead.
    """

    # one of each kind of stage for the kernel: uniform on an offset, gaussian on a
    # sinusoid, no noise at all, a sinusoid alone (SignalSpec's docstring)
    KINDS = (
        SignalSpec(offset=0.5, noise=2.0),
        SignalSpec(sinusoids=((1.0, 0.3, 0.2),), noise=0.7, noise_kind="gaussian"),
        SignalSpec(),
        SignalSpec(sinusoids=((5.0, 0.05, 0.0),)),
    )

    @pytest.fixture
    def kernel_calls(self, monkeypatch):
        # every run specializes; records, per kernel call, whether the kernel drew
        monkeypatch.setattr(compiled, "SPECIALIZE_SAMPLES", 0)
        calls = []
        real = compiled._Compiled.run

        def run(self, k0, d, fill, reader=None):
            calls.append(reader is not None)
            return real(self, k0, d, fill, reader)

        monkeypatch.setattr(compiled._Compiled, "run", run)
        return calls

    @staticmethod
    def generator(seed, i):
        # stream i of a seed: SeedSequence(seed).spawn(S)[i] (Disturbances.draw)
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(i,))))

    @pytest.mark.parametrize("seed", [0, 1, 12345, 2**40 + 3])
    @pytest.mark.parametrize("kind", ["uniform", "gaussian"])
    def test_fill_is_numpys_generator(self, seed, kind):
        # _pcg.fill on rows of 7, then 3 x 201 samples: NumPy's random() (or
        # standard_normal()) with _Reader.draw_into's arithmetic, and the generator's state
        # after them is NumPy's (put back, it goes on with the same numbers)
        from cascade_ilc.engine import _pcg

        mine, numpy_rng = self.generator(seed, 1), self.generator(seed, 1)
        states = _pcg.state_of(mine)[None, None].copy()
        code = _pcg.UNIFORM if kind == "uniform" else _pcg.NORMAL
        for shape in ((1, 7), (3, 201)):
            base = np.linspace(-1.0, 1.0, shape[1])
            out = np.empty((1, 1, *shape))
            _pcg.fill(out, states, np.array([code]), np.array([3.0]), base[None])
            expected = np.empty(shape)
            if kind == "uniform":
                numpy_rng.random(out=expected)
                expected -= 0.5
            else:
                numpy_rng.standard_normal(out=expected)
            expected *= 3.0
            expected += base
            np.testing.assert_array_equal(out[0, 0], expected)
        _pcg.put_state(mine, states[0, 0])
        assert mine.bit_generator.state == numpy_rng.bit_generator.state
        assert mine.random() == numpy_rng.random()

    def test_seeded_states_are_seedsequences(self):
        # _pcg.seeded: the PCG64 state and increment of SeedSequence(seed, spawn_key=(i,))
        # (DisturbanceDraw._streams), seeds of 1 to 4 words of entropy; none at 2**128
        from cascade_ilc.engine import _pcg

        seeds = [0, 1, 7, 2**32 - 1, 2**32, 2**40 + 3, 2**64 + 7, 2**128 - 1, *range(50, 60)]
        got = _pcg.seeded(seeds, 3)
        for e, seed in enumerate(seeds):
            for i in range(3):
                np.testing.assert_array_equal(got[e, i], _pcg.state_of(self.generator(seed, i)))
        assert _pcg.seeded([2**128], 2) is None

    def test_the_ziggurats_rare_paths(self):
        # 2e5 normal draws: NumPy's ziggurat leaves its fast path in about 1 draw of 80
        # (the wedges) and beyond r = 3.654 (the tail, here some 50 draws): all equal
        from numba.np.random._constants import ziggurat_nor_r

        from cascade_ilc.engine import _pcg

        states = _pcg.state_of(self.generator(3, 0))[None, None].copy()
        out = np.empty((1, 1, 1000, 200))
        _pcg.fill(out, states, np.array([_pcg.NORMAL]), np.ones(1), np.zeros((1, 200)))
        expected = self.generator(3, 0).standard_normal((1000, 200))
        assert np.sum(np.abs(expected) > ziggurat_nor_r) > 10  # the tail was drawn
        np.testing.assert_array_equal(out[0, 0], expected)

    def test_the_numbers_recorded_before_the_change(self, kernel_calls):
        # TestDrawnBlocks' recorded Disturbances.draw(specs, 2, 2, 11): the same through
        # _Blocks (compiled fill) and through a kernel that draws them (one batch a call)
        specs, expected = _RECORDED_SPECS, _recorded_draw()
        blocks = _Blocks(_Source(DisturbanceDraw(specs, 2, 11), 2))
        first = blocks.get((0, 1, 0, 1))[0].copy()  # (valid until the next get)
        drawn = np.concatenate([first, blocks.get((0, 1, 1, 2))[0]], axis=1)
        np.testing.assert_array_equal(drawn, expected)
        assert blocks.reader[1].drawn == {0, 1}  # both stages by _pcg.fill
        run = simulate(controller(paper_cascade(), step_ref(2)), PAPER.plant,
                       DisturbanceDraw(specs, 2, 11))  # fmt: skip
        np.testing.assert_array_equal(run.d, expected)
        assert kernel_calls == [True]

    @pytest.mark.parametrize("seed", [0, 4, 9, 11, 14])  # S = 4, 4, 3, 2, 2
    @pytest.mark.parametrize("per_call", [1, 2])
    def test_a_drawn_run_is_the_given_run(self, monkeypatch, kernel_calls, seed, per_call):
        # random S = 2..4 (TestRandomChains), every kind of stage, one or two batches per
        # kernel call: the kernel's draws are Disturbances.draw's to the bit (d, and y,
        # u, SAE equal to the given run's), the step-by-step run's to 1e-9
        design, ref, plant, dist, batch0, keep = random_request(seed)
        S, T, K = len(plant.stages), ref.size - 1, dist.batches + 2
        specs = [self.KINDS[(seed + i) % 4] for i in range(S)]
        specs[seed % S] = SignalSpec(noise=1.0, noise_kind="gaussian")  # one noisy at least
        monkeypatch.setattr(driver, "BLOCK_BYTES", per_call * S * (T + 1) * 8)
        drawn = simulate(controller(design, ref, batch0, stages=S), plant,
                         DisturbanceDraw(specs, K, seed), keep=keep)  # fmt: skip
        assert kernel_calls == [True] * -(-K // per_call)  # every batch drawn in the kernel
        given_d = Disturbances.draw(specs, K, T, seed)
        given = simulate(controller(design, ref, batch0, stages=S), plant, given_d, keep=keep)
        for name in ("d", "y", "u", "sae"):
            np.testing.assert_array_equal(getattr(drawn, name), getattr(given, name))
        slow = simulate(controller(design, ref, batch0, stages=S), CascadePlant(plant),
                        given_d, keep=keep, engine="python")  # fmt: skip
        assert_same_run(drawn, slow)

    @pytest.mark.parametrize(
        "name", ["diverges in batch 6", "Solution 1 diverges in batch 6", "diverges in batch 1"]
    )
    def test_a_run_that_stops_draws_on(self, monkeypatch, kernel_calls, name):
        # three batches per call: the kernel stops mid-call, draws the rest of the call's
        # batches, and the blocks after (drawn by _pcg.fill) go on with the same stream:
        # every kept batch's d is Disturbances.draw's, the run the step-by-step one
        make, plant, T, K, specs, seed = CASES[name]
        monkeypatch.setattr(driver, "BLOCK_BYTES", 3 * 2 * (T + 1) * 8)
        pair = both(make(), step_ref(T), plant, DisturbanceDraw(specs, K, seed))
        fast, _ = assert_both_agree(pair)
        assert fast.diverged_at is not None and kernel_calls[0]
        np.testing.assert_array_equal(fast.d, Disturbances.draw(specs, K, T, seed).d)

    @pytest.mark.parametrize("E", [2, 3, 5, 6, 9])
    def test_ensembles_draw_in_blocks(self, monkeypatch, kernel_calls, E):
        # an ensemble (scalar kernel below 4 members, lanes of 4 and a part-filled block
        # above) is drawn by _pcg.fill into blocks, not by the kernel: its members are the
        # given runs, to the bit
        T, K = 30, 5
        specs = (self.KINDS[1], self.KINDS[0])
        monkeypatch.setattr(driver, "BLOCK_BYTES", 2 * 2 * (T + 1) * 8 * 3)  # blocks of 2 x 3
        plants = perturbed_plants(PAPER.plant, E, 0.05, seed=2)
        ctrl = controller(paper_cascade(), step_ref(T))
        seeds = tuple(range(20, 20 + E))
        ens = simulate_ensemble(ctrl, plants, DisturbanceDraw(specs, K, seeds))
        assert kernel_calls and not any(kernel_calls)
        given = simulate_ensemble(ctrl, plants, [Disturbances.draw(specs, K, T, s) for s in seeds])
        for name in ("d", "y", "u", "sae"):
            np.testing.assert_array_equal(getattr(ens, name), getattr(given, name))
