"""Tests of cascade_ilc.engine: the compiled closed loop against the step-by-step path.

The reference is always :func:`cascade_ilc.simulation.simulate` with the step-by-step
controllers of :mod:`cascade_ilc.controllers` and a :class:`CascadePlant`; the engine
must give the same signals to 1e-9 relative, with the same divergence rule.
"""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

import cascade_ilc.engine as engine
from cascade_ilc.controllers import BaselineController, BatchRecord, IntegratedController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.engine import (
    CampaignResult,
    DisturbanceDraw,
    FastController,
    FastEnsembleResult,
    perturbed_plants,
    sae_summary,
    simulate_fast,
    simulate_fast_ensemble,
)
from cascade_ilc.exceptions import CallOrderError, DesignError, SimulationError
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario, run_scenario
from cascade_ilc.simulation import (
    CascadePlant,
    Disturbances,
    SaturatingPlant,
    SignalSpec,
    SimulationResult,
    simulate,
)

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


def reference_run(design, ref, plant, dist, initial_batch=None, observed=None, kind=None):
    """The step-by-step path: what the engine must reproduce."""
    if kind is None:
        kind = IntegratedController if hasattr(design, "C") else BaselineController
    if kind is BaselineController:
        ctrl = kind(design, ref, initial_batch, stages=len(plant.stages))
    else:
        ctrl = kind(design, ref, initial_batch, observed=observed)
    return simulate(ctrl, CascadePlant(plant), dist)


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
    assert_same_signal(fast.y, ref.y, rel)
    assert_same_signal(fast.u, ref.u, rel)
    np.testing.assert_array_equal(fast.d, ref.d)
    np.testing.assert_allclose(fast.sae, ref.sae, rtol=rel)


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
        fast = simulate_fast(design, ref, plant, dist, label="x")
        assert isinstance(fast, SimulationResult) and fast.label == "x"
        assert_same_run(fast, reference_run(design, ref, plant, dist))

    def test_divergence_cases_diverge(self):
        # the cases above do reach the limit (1e100) where they say they do
        for name, k in (("diverges in batch 6", 6), ("diverges in batch 1", 1)):
            design, ref, plant, dist = case(name)
            res = simulate_fast(design, ref, plant, dist)
            assert res.diverged_at[0] == k
            assert np.all(np.isnan(res.u[k:])) and np.all(np.isinf(res.sae[k - 1 :]))
            assert np.all(np.isfinite(res.sae[: k - 1]))

    def test_recorded_initial_batch(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        rng = np.random.default_rng(5)
        batch0 = BatchRecord(rng.normal(size=(2, ref.size)) * 50, rng.normal(size=ref.size))
        fast = simulate_fast(design, ref, plant, dist, initial_batch=batch0)
        assert_same_run(fast, reference_run(design, ref, plant, dist, initial_batch=batch0))

    def test_two_stage_design_on_a_three_stage_plant(self):
        # observed=(0, 2): y0 and the innermost output only (Cascade.observed)
        model = MODEL3.observed((0, 2))
        design = design_cascade(model, 6, 2, 1.0, 1.0, 10.0)
        ref, dist = step_ref(40), Disturbances.draw(NOISE3, 4, 40, 7)
        fast = simulate_fast(design, ref, PLANT3, dist, observed=(0, 2))
        assert_same_run(fast, reference_run(design, ref, PLANT3, dist, observed=(0, 2)))

    def test_cascade_plant_accepted(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        a = simulate_fast(design, ref, CascadePlant(plant), dist)
        np.testing.assert_array_equal(a.u, simulate_fast(design, ref, plant, dist).u)

    def test_overflow_raises_like_the_controller(self):
        # y_r - y0(., 0) = 1e308 - (-1e308) overflows in the law at t = 0 (every signal
        # measured so far is 0): the controller refuses to return u, and so does the engine
        design, _, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        ref = np.full(61, 1e308)
        y = np.zeros((2, 61))
        y[0] = -1e308
        batch0 = BatchRecord(y, np.zeros(61))
        with pytest.raises(SimulationError, match=r"u\(t=0, k=1\) is (inf|nan)"):
            reference_run(design, ref, plant, dist, initial_batch=batch0)
        with pytest.raises(SimulationError, match=r"u\(t=0, k=1\) is not finite.*overflow"):
            simulate_fast(design, ref, plant, dist, initial_batch=batch0)

    def test_paper_numbers(self):
        # The paper scenario, seed 0 (the preamble's regression values of Solution 2).
        dist = Disturbances.draw(PAPER.disturbances, 20, PAPER.T, 0)
        res = simulate_fast(paper_cascade(), PAPER.reference, PAPER.plant, dist)
        np.testing.assert_allclose(res.sae[[0, 4, 19]], [15255.38, 1054.75, 809.53], atol=0.01)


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


class TestRandomChains:
    @pytest.mark.parametrize("seed", range(24))
    def test_engine_equals_step_by_step(self, seed):
        # random S = 2..4, model and plant orders, horizons, weights, T (down to 1), K
        rng = np.random.default_rng(seed)
        S = int(rng.integers(2, 5))
        model, plant = random_chain(rng, S), random_chain(rng, S)
        N = int(rng.integers(S, 8))
        M = int(rng.integers(1, N + 1))
        T, K = int(rng.integers(1, 30)), int(rng.integers(1, 4))
        if seed % 3:
            weights = (rng.uniform(0.5, 2), rng.uniform(0, 5), rng.uniform(0.1, 10))
            design = design_cascade(model, N, M, *weights)
        else:
            design = design_baseline(model, N, M, rng.uniform(0.5, 2), rng.uniform(0.1, 10))
        ref = rng.normal(size=T + 1) * 10
        specs = [SignalSpec(noise=float(rng.uniform(0, 2))) for _ in range(S)]
        dist = Disturbances.draw(specs, K, T, seed)
        assert_same_run(
            simulate_fast(design, ref, plant, dist), reference_run(design, ref, plant, dist)
        )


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
        ens = simulate_fast_ensemble(design, ref, plants, draw, label="mc")
        assert isinstance(ens, FastEnsembleResult) and len(ens) == E and ens.label == "mc"
        assert ens.y.shape == (E, 2, K, T + 1) and ens.u.shape == (E, K, T + 1)
        assert ens.sae.shape == ens.rmse.shape == (E, K)
        for e in range(E):
            dist = Disturbances.draw(NOISE2, K, T, 10 + e)
            member = ens[e]
            assert isinstance(member, SimulationResult)
            np.testing.assert_array_equal(member.d, dist.d)
            single = simulate_fast(design, ref, plants[e], dist)
            np.testing.assert_array_equal(member.u, single.u)  # the same arithmetic
            assert_same_run(member, reference_run(design, ref, plants[e], dist))
        assert not np.array_equal(ens.u[0], ens.u[1])

    def test_shared_plant_or_shared_disturbances(self):
        design, T, K = paper_baseline(), 30, 3
        ref = step_ref(T)
        dists = [Disturbances.draw(NOISE2, K, T, s) for s in range(3)]
        plants = perturbed_plants(PAPER.plant, 3, 0.02, seed=4)
        by_noise = simulate_fast_ensemble(design, ref, PAPER.plant, dists)
        by_plant = simulate_fast_ensemble(design, ref, plants, dists[0])
        for e in range(3):
            np.testing.assert_array_equal(
                by_noise.u[e], simulate_fast(design, ref, PAPER.plant, dists[e]).u
            )
            np.testing.assert_array_equal(
                by_plant.u[e], simulate_fast(design, ref, plants[e], dists[0]).u
            )
            np.testing.assert_array_equal(by_plant.d[e], dists[0].d)

    def test_divergent_members(self):
        design, ref = paper_cascade(), step_ref(60)
        plants = (PAPER.plant, unstable_plant(20.0), unstable_plant(60.0))
        dist = Disturbances.draw(NOISE2, 8, 60, 1)
        ens = simulate_fast_ensemble(design, ref, plants, dist)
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
        whole = simulate_fast_ensemble(design, ref, plants, draw)
        monkeypatch.setattr(engine, "BLOCK_BYTES", 2 * 31 * 8 * 3)  # 3 batches of one member
        blocks = simulate_fast_ensemble(design, ref, plants, draw)
        np.testing.assert_array_equal(blocks.y, whole.y)
        np.testing.assert_array_equal(blocks.d, whole.d)
        np.testing.assert_array_equal(blocks.sae, whole.sae)

    def test_member_counts(self):
        design, ref = paper_cascade(), step_ref(20)
        dists = [Disturbances.zeros(2, 20)] * 3
        with pytest.raises(SimulationError, match="plants must have 1 or 3 members, got 2"):
            simulate_fast_ensemble(design, ref, [PAPER.plant] * 2, dists)
        with pytest.raises(SimulationError, match="same shape"):
            simulate_fast_ensemble(
                design, ref, PAPER.plant, [Disturbances.zeros(2, 20), Disturbances.zeros(3, 20)]
            )
        with pytest.raises(SimulationError, match="same number of stages"):
            simulate_fast_ensemble(design, ref, [PAPER.plant, PLANT3], dists[0])
        with pytest.raises(SimulationError, match="member index"):
            simulate_fast_ensemble(design, ref, PAPER.plant, dists)[3]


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
    def test_every_nth_and_sae_only(self):
        design, ref = paper_cascade(), step_ref(40)
        dist = Disturbances.draw(NOISE2, 10, 40, 3)
        full = simulate_fast(design, ref, PAPER.plant, dist)
        for keep, kept in ((3, [3, 6, 9, 10]), ("sae", [10]), (1, list(range(1, 11)))):
            part = simulate_fast(design, ref, PAPER.plant, dist, keep=keep)
            assert isinstance(part, CampaignResult)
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
        full = simulate_fast(design, ref, PAPER.plant, dist)
        monkeypatch.setattr(engine, "BLOCK_BYTES", 2 * 31 * 8 * 2)  # two batches at a time
        part = simulate_fast(design, ref, PAPER.plant, DisturbanceDraw(NOISE2, 9, 8), keep="sae")
        np.testing.assert_array_equal(part.d[:, 0], dist.d[:, -1])
        np.testing.assert_array_equal(part.u[0], full.u[-1])
        np.testing.assert_allclose(part.sae, full.sae, rtol=1e-12)

    def test_divergence_with_thinned_signals(self):
        design, ref = paper_cascade(), step_ref(60)
        dist = Disturbances.draw(NOISE2, 8, 60, 1)
        full = simulate_fast(design, ref, unstable_plant(20.0), dist)
        part = simulate_fast(design, ref, unstable_plant(20.0), dist, keep=3)
        assert part.diverged_at == full.diverged_at == (6, 59)
        np.testing.assert_array_equal(part.u, full.u[[2, 5, 7]])  # batch 6 partly NaN, 8 NaN
        np.testing.assert_array_equal(np.isinf(part.sae), np.isinf(full.sae))
        assert np.all(np.isinf(part.rmse[5:]))

    @pytest.mark.parametrize("keep", [0, -1, "some", 2.0, True])
    def test_bad_keep(self, keep):
        design, ref = paper_cascade(), step_ref(20)
        with pytest.raises(SimulationError, match="keep must be"):
            simulate_fast(design, ref, PAPER.plant, Disturbances.zeros(2, 20), keep=keep)

    def test_python_engine_keeps_the_same(self):
        design, ref = paper_baseline(), step_ref(30)
        dist = DisturbanceDraw(NOISE2, 5, 2)
        fast = simulate_fast(design, ref, PAPER.plant, dist, keep=2)
        slow = simulate_fast(design, ref, PAPER.plant, dist, keep=2, engine="python")
        np.testing.assert_array_equal(fast.kept, slow.kept)
        assert_same_signal(fast.u, slow.u)
        np.testing.assert_allclose(fast.sae, slow.sae, rtol=1e-9)
        np.testing.assert_allclose(fast.rmse, slow.rmse, rtol=1e-9)


class FilteredController(IntegratedController):
    """The next batch learns from Q times the batch just closed (test reference)."""

    Q = None

    def end_batch(self):
        p, S = self._pad, self.stages
        batch = BatchRecord(self._cur[:S, p:], self._cur[S, p:])  # record the batch as run
        super().end_batch()
        return batch

    def _on_end_batch(self):
        p = self._pad
        for row in self._prev:
            row[p:] = self.Q @ row[p:]
        self._y0p_ext = self._held(self._prev[0])


class TestMemoryFilter:
    def test_identity_changes_nothing(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        plain = simulate_fast(design, ref, plant, dist)
        ident = simulate_fast(design, ref, plant, dist, memory_filter=np.eye(ref.size))
        np.testing.assert_array_equal(plain.u, ident.u)

    def test_filter_against_a_filtering_controller(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        n = ref.size
        # a symmetric three-tap smoother along t: (x(t-1) + 2 x(t) + x(t+1)) / 4
        Q = (2 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)) / 4
        FilteredController.Q = Q
        expected = simulate(FilteredController(design, ref), CascadePlant(plant), dist)
        for eng in ("compiled", "python"):
            got = simulate_fast(design, ref, plant, dist, memory_filter=Q, engine=eng)
            assert_same_run(got, expected)
        plain = simulate_fast(design, ref, plant, dist)
        assert not np.allclose(plain.u[1:], expected.u[1:])  # the filter does act

    @pytest.mark.parametrize("recorded", [False, True])
    def test_design_with_a_learning_filter(self, recorded):
        # design.filter (the learning filter of docs/analysis.md) is read by the engine
        # itself: the same runs as the step-by-step controller that filters its memory,
        # recorded batch 0 included.
        from cascade_ilc.learning_filter import LearningFilter

        w = PAPER.design
        design = design_cascade(
            PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, filter=LearningFilter(0.8, 2)
        )
        T = 60
        ref = step_ref(T)
        rng = np.random.default_rng(3)
        batch0 = (
            BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1)) if recorded else None
        )
        dist = Disturbances.draw([PAPER.d0, PAPER.d1], 6, T, seed=2)
        expected = simulate(
            IntegratedController(design, ref, batch0), CascadePlant(PAPER.plant), dist
        )
        for eng in ("compiled", "python"):
            got = simulate_fast(design, ref, PAPER.plant, dist, initial_batch=batch0, engine=eng)
            assert_same_run(got, expected)
        with pytest.raises(SimulationError, match="memory_filter must not be given as well"):
            simulate_fast(design, ref, PAPER.plant, dist, memory_filter=np.eye(T + 1))

    def test_bad_filter(self):
        design, ref = paper_cascade(), step_ref(20)
        with pytest.raises(
            SimulationError, match=r"memory_filter must be a function or a finite \(21, 21\)"
        ):
            simulate_fast(
                design, ref, PAPER.plant, Disturbances.zeros(2, 20), memory_filter=np.eye(20)
            )


class TestFallback:
    @pytest.fixture
    def no_numba(self, monkeypatch):
        monkeypatch.setattr(engine, "_KERNEL", None)
        monkeypatch.setattr(engine, "_KERNEL_ERROR", "numba is not installed (test)")
        monkeypatch.setattr(engine, "_WARNED", False)

    def test_auto_falls_back_with_a_message(self, no_numba):
        design, ref, plant, dist = case("three stages, other plant orders")
        assert not engine.compiled_available()
        with pytest.warns(RuntimeWarning, match="numba is not installed.*pure-Python"):
            slow = simulate_fast(design, ref, plant, dist)
        assert_same_run(slow, reference_run(design, ref, plant, dist), rel=1e-15)
        with pytest.raises(SimulationError, match="compiled engine is not available"):
            simulate_fast(design, ref, plant, dist, engine="compiled")

    def test_scenario_falls_back(self, no_numba):
        with pytest.warns(RuntimeWarning, match="numba is not installed"):
            res = run_scenario(PAPER, batches=2)
        assert_same_run(
            res["solution2"], run_scenario(PAPER, batches=2, engine="python")["solution2"]
        )

    def test_python_engine_needs_no_numba(self, no_numba):
        design, ref, plant, dist = case("paper, Solution 1 (explodes)")
        simulate_fast_ensemble(design, ref, plant, [dist, dist], engine="python")

    def test_compile_failure_falls_back(self, monkeypatch):
        # numba present but unable to compile: the same fall-back, with numba's reason
        monkeypatch.setattr(engine, "_KERNEL", None)
        monkeypatch.setattr(engine, "_KERNEL_ERROR", None)
        monkeypatch.setattr(engine, "_WARNED", False)
        monkeypatch.setattr(engine, "_smoke_arguments", lambda: ("not", "arrays"))
        design, ref, plant, dist = case("paper, Solution 1 (explodes)")
        with pytest.warns(RuntimeWarning, match="numba could not compile the engine"):
            slow = simulate_fast(design, ref, plant, dist)
        assert_same_run(slow, reference_run(design, ref, plant, dist), rel=1e-15)

    def test_bad_engine(self):
        with pytest.raises(SimulationError, match="engine must be one of"):
            simulate_fast(
                paper_cascade(), step_ref(20), PAPER.plant, Disturbances.zeros(1, 20), engine="c"
            )


class TestCompiledOnce:
    def test_one_signature(self):
        # every call above and below uses the same argument types: compiled once
        design, ref, plant, dist = case("three stages, Solution 1")
        simulate_fast(design, ref, plant, dist, memory_filter=np.eye(ref.size))
        simulate_fast_ensemble(design, ref, perturbed_plants(plant, 2, 0.01, 0), dist)
        simulate_fast_ensemble(design, ref, plant, DisturbanceDraw(NOISE3, 2, (1, 2)), keep="sae")
        assert engine.compiled_available()
        assert len(engine._kernel().signatures) == 1

    def test_second_process_loads_the_cache(self):
        simulate_fast(paper_cascade(), step_ref(20), PAPER.plant, Disturbances.zeros(1, 20))
        code = (
            "import numpy as np, cascade_ilc.engine as e;"
            "from cascade_ilc.scenarios import paper_scenario, make_design;"
            "from cascade_ilc.simulation import Disturbances;"
            "p = paper_scenario();"
            "e.simulate_fast(make_design(p, 'solution2'), p.reference, p.plant,"
            " Disturbances.zeros(1, p.T));"
            "s = e._kernel().stats; print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
        )
        hits, misses = map(int, out.stdout.split())
        assert (hits, misses) == (1, 0)


class TestValidation:
    @pytest.mark.parametrize(
        ("change", "error", "match"),
        [
            ({"design": object()}, DesignError, "design must be a CascadeDesign"),
            ({"reference": [1.0]}, SimulationError, "reference must hold"),
            ({"plant": object()}, SimulationError, "run any other BatchPlant with simulate"),
            ({"plant": PLANT3}, SimulationError, "the plant has 3 stages, the design reads 2"),
            ({"disturbances": 3}, SimulationError, "disturbances must be Disturbances"),
            ({"disturbances": Disturbances.zeros(2, 21)}, SimulationError, "cover t = 0..21"),
            ({"disturbances": Disturbances.zeros(2, 20, 3)}, SimulationError, "disturbances 3"),
            (
                {"disturbances": [Disturbances.zeros(2, 20)] * 2},
                SimulationError,
                "describe one run",
            ),
            ({"initial_batch": "x"}, SimulationError, "initial_batch must be a BatchRecord"),
            ({"observed": (0, 2)}, SimulationError, "the plant has 2 stages, the design reads 3"),
            ({"observed": (1, 2)}, DesignError, "observed must give"),
        ],
    )
    def test_bad_arguments(self, change, error, match):
        args = {
            "design": paper_cascade(),
            "reference": step_ref(20),
            "plant": PAPER.plant,
            "disturbances": Disturbances.zeros(2, 20),
        }
        args.update(change)
        with pytest.raises(error, match=match):
            simulate_fast(**args)

    def test_observed_with_a_baseline(self):
        with pytest.raises(SimulationError, match="observed applies to a cascade design"):
            simulate_fast(
                paper_baseline(),
                step_ref(20),
                PAPER.plant,
                Disturbances.zeros(1, 20),
                observed=(0, 1),
            )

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
        full = simulate_fast(design, ref, PAPER.plant, Disturbances.draw(specs, 6, 20, 0))
        monkeypatch.setattr(engine, "BLOCK_BYTES", 2 * 21 * 8 * 2)
        part = simulate_fast(design, ref, PAPER.plant, DisturbanceDraw(specs, 6, 0), keep=1)
        np.testing.assert_array_equal(part.d, full.d)
        np.testing.assert_array_equal(part.u, full.u)

    def test_result_checks(self):
        with pytest.raises(SimulationError, match="kept must be increasing"):
            CampaignResult("", np.ones(3), [2, 1], np.zeros((2, 2, 3)), np.zeros((2, 3)),
                           np.zeros((2, 2, 3)), np.zeros(2), np.zeros(2))  # fmt: skip
        with pytest.raises(SimulationError, match="u has shape"):
            CampaignResult("", np.ones(3), [1], np.zeros((2, 1, 3)), np.zeros((2, 3)),
                           np.zeros((2, 1, 3)), np.zeros(2), np.zeros(2))  # fmt: skip
        res = CampaignResult("", np.ones(3), [2], np.zeros((2, 1, 3)), np.zeros((1, 3)),
                             np.zeros((2, 1, 3)), np.zeros(2), np.zeros(2))  # fmt: skip
        assert not res.y.flags.writeable and res.kept.tolist() == [2]


class TestPerturbedPlants:
    def test_reproducible_and_structured(self):
        a = perturbed_plants(PAPER.plant, 4, 0.1, seed=3)
        b = perturbed_plants(PAPER.plant, 4, 0.1, seed=3)
        assert a == b and len(a) == 4 and a[0] != a[1]
        for c in a:
            for st, nominal in zip(c.stages, PAPER.plant.stages, strict=True):
                assert st.A[0] == 1.0 and st.name == nominal.name
                np.testing.assert_array_equal(st.B == 0, nominal.B == 0)  # b_0 = 0 kept
                np.testing.assert_allclose(st.A, nominal.A, rtol=0.6)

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


# -- the fast step-by-step controller -----------------------------------------------------


def replay(ctrl, ref_run: SimulationResult, inner=True):
    """Feed a recorded closed loop's measurements to ``ctrl``; return its inputs."""
    S = ref_run.stages
    u = np.empty_like(ref_run.u)
    for j in range(ref_run.batches):
        ctrl.start_batch()
        for t in range(ref_run.T + 1):
            y = ref_run.y[: S - 1, j, t]
            u[j, t] = ctrl.step(y[0] if S == 2 else y)
            if inner:
                ctrl.observe_inner(ref_run.y[S - 1, j, t])
        ctrl.end_batch()
    return u


class TestFastController:
    @pytest.mark.parametrize(
        "name",
        [
            "paper, Solution 2 (mismatch, noise)",
            "paper, Solution 1 (explodes)",
            "three stages, other plant orders",
            "three stages, Solution 1",
        ],
    )
    def test_same_inputs(self, name):
        design, ref, plant, dist = case(name)
        expected = reference_run(design, ref, plant, dist)
        stages = len(plant.stages) if not hasattr(design, "C") else None
        got = replay(FastController(design, ref, stages=stages), expected)
        np.testing.assert_allclose(got, expected.u, rtol=0, atol=1e-12 * np.max(np.abs(expected.u)))

    def test_in_simulate_with_a_recorded_batch_and_observed(self):
        model = MODEL3.observed((0, 2))
        design = design_cascade(model, 5, 2, 1.0, 2.0, 10.0)
        ref, dist = step_ref(30), Disturbances.draw(NOISE3, 3, 30, 1)
        rng = np.random.default_rng(0)
        batch0 = BatchRecord(rng.normal(size=(3, 31)), rng.normal(size=31))
        expected = reference_run(design, ref, PLANT3, dist, initial_batch=batch0, observed=(0, 2))
        ctrl = FastController(design, ref, batch0, observed=(0, 2))
        got = simulate(ctrl, CascadePlant(PLANT3), dist)
        np.testing.assert_allclose(
            got.u, expected.u, rtol=0, atol=1e-12 * np.max(np.abs(expected.u))
        )
        assert ctrl.stages == 3 and ctrl.observed == (0, 2) and ctrl.k == 4
        ref_ctrl = IntegratedController(design, ref, batch0, observed=(0, 2))
        simulate(ref_ctrl, CascadePlant(PLANT3), dist)
        np.testing.assert_allclose(ctrl.memory.u, ref_ctrl.memory.u, rtol=1e-12)
        np.testing.assert_allclose(ctrl.memory.y, ref_ctrl.memory.y, rtol=1e-12)

    def test_nonlinear_plant(self):
        class SaturatingValve:
            """y1 = 3 tanh(u / 3) through a first-order lag: not a CARMA process."""

            stages = 2

            def start_batch(self):
                self.y0 = self.y1 = 0.0

            def measure(self, d):
                self.y0 = 0.9 * self.y0 + 0.5 * self.y1 + d[0]
                return self.y0

            def apply(self, u, d):
                self.y1 = 0.5 * self.y1 + 3 * np.tanh(u / 3) + d[1]
                return self.y1

        design, ref = paper_cascade(), np.full(31, 2.0)
        dist = Disturbances.draw(NOISE2, 4, 30, 0)
        a = simulate(IntegratedController(design, ref), SaturatingValve(), dist)
        b = simulate(FastController(design, ref), SaturatingValve(), dist)
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-12 * np.max(np.abs(a.u)))
        with pytest.raises(SimulationError, match="simulate"):
            simulate_fast(design, ref, SaturatingValve(), dist)

    @pytest.mark.parametrize("learn", [False, True])
    @pytest.mark.parametrize(
        "name", ["paper, Solution 2 (mismatch, noise)", "three stages, Solution 1"]
    )
    def test_saturating_actuator_and_aborted_batches(self, name, learn):
        # the applied input is reported back (observe_inner(applied_u=)), and an aborted
        # batch is learned from or not: FastController follows the base class exactly
        design, ref, plant, dist = case(name)
        runs = []
        S = len(plant.stages)
        twins = (
            IntegratedController(design, ref)
            if hasattr(design, "C")
            else BaselineController(design, ref, stages=S),
            FastController(design, ref, stages=None if hasattr(design, "C") else S),
        )
        for ctrl in twins:
            actuator = SaturatingPlant(CascadePlant(plant), lower=-50.0, upper=60.0, rate=8.0)
            runs.append(simulate(ctrl, actuator, dist, aborts={2: 25}, learn_aborted=learn))
        expected, got = runs
        assert expected.aborted.tolist() == [False, False, True] + [False] * (dist.batches - 3)
        np.testing.assert_array_equal(got.aborted, expected.aborted)
        assert_same_signal(got.u, expected.u, rel=1e-12)
        assert_same_signal(got.y, expected.y, rel=1e-12)

    def test_report_applied_and_current(self):
        design, ref = paper_cascade(), step_ref(4)
        ctrl, twin = FastController(design, ref), IntegratedController(design, ref)
        for c in (ctrl, twin):
            c.start_batch()
            c.step(1.0)
            c.report_applied(0.25)
            with pytest.raises(SimulationError, match="must be finite"):
                c.observe_inner(np.nan, applied_u=0.5)  # refused: the memory is unchanged
            c.observe_inner(2.0)
            c.step(3.0)
            c.observe_inner(1.0, applied_u=-0.5)
        np.testing.assert_array_equal(ctrl.current.u, twin.current.u)
        np.testing.assert_array_equal(ctrl.current.u[:2], [0.25, -0.5])
        assert ctrl.abort_batch(learn=True) == twin.abort_batch(learn=True) == 2
        np.testing.assert_array_equal(ctrl.memory.u, twin.memory.u)
        ctrl.start_batch()
        twin.start_batch()
        assert ctrl.step(1.0) == pytest.approx(twin.step(1.0), rel=1e-12)

    def test_call_order_and_bad_measurements(self):
        design, ref = paper_cascade(), step_ref(3)
        ctrl, twin = FastController(design, ref), IntegratedController(design, ref)
        with pytest.raises(CallOrderError, match="start_batch"):
            ctrl.step(1.0)
        ctrl.start_batch()
        twin.start_batch()
        with pytest.raises(SimulationError, match="must be finite"):
            ctrl.step(float("nan"))
        with pytest.raises(SimulationError, match="must be a number"):
            ctrl.step("1")
        with pytest.raises(CallOrderError, match="observe_inner"):
            ctrl.observe_inner(1.0)
        assert ctrl.step(2.0) == pytest.approx(twin.step(2.0), rel=1e-12)  # memory unchanged
        with pytest.raises(CallOrderError, match="observe_inner"):
            ctrl.step(1.0)
        with pytest.raises(SimulationError, match="must be finite"):
            ctrl.observe_inner(np.inf)
        ctrl.observe_inner(np.float64(0.5))
        twin.observe_inner(0.5)
        with pytest.raises(CallOrderError, match="incomplete"):
            ctrl.end_batch()
        for _ in range(3):
            assert ctrl.step(1) == pytest.approx(twin.step(1), rel=1e-12)
            ctrl.observe_inner(-1.0)
            twin.observe_inner(-1.0)
        with pytest.raises(CallOrderError, match="call end_batch"):
            ctrl.step(1.0)
        np.testing.assert_allclose(ctrl.end_batch().u, twin.end_batch().u, rtol=1e-12)

    def test_three_stage_measurements_and_baseline_without_inner(self):
        design = design_cascade(MODEL3, 4, 2, 1.0, 1.0, 1.0)
        ctrl = FastController(design, step_ref(5))
        ctrl.start_batch()
        with pytest.raises(SimulationError, match="takes the 2 output"):
            ctrl.step(1.0)
        ctrl.step([1.0, 2.0])
        base = FastController(paper_baseline(), step_ref(5), stages=3)
        twin = BaselineController(paper_baseline(), step_ref(5), stages=3)
        base.start_batch()
        twin.start_batch()
        for t in range(6):  # observe_inner is optional for the baseline
            assert base.step([t, 1.0]) == pytest.approx(twin.step([t, 1.0]), rel=1e-12)
        np.testing.assert_allclose(base.end_batch().u, twin.end_batch().u, rtol=1e-12)

    def test_overflow(self):
        ref = np.full(6, 1e308)
        y = np.zeros((2, 6))
        y[0] = -1e308
        ctrl = FastController(paper_cascade(), ref, BatchRecord(y, np.zeros(6)))
        ctrl.start_batch()
        with pytest.raises(SimulationError, match="overflow"):
            ctrl.step(0.0)
        assert ctrl.t == -1

    @pytest.mark.parametrize(
        ("args", "kwargs", "error", "match"),
        [
            ((object(),), {}, DesignError, "needs a CascadeDesign or BaselineDesign"),
            ((paper_cascade(),), {"stages": 3}, SimulationError, "stages must be 2"),
            ((paper_baseline(),), {"stages": 1}, SimulationError, "stages must be an integer"),
            ((paper_baseline(),), {"observed": (0, 1)}, SimulationError, "observed applies"),
        ],
    )
    def test_bad_arguments(self, args, kwargs, error, match):
        with pytest.raises(error, match=match):
            FastController(*args, step_ref(5), **kwargs)


class TestResultsShareNoWritableMemory:
    def test_engine_hands_over_read_only_arrays(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        res = simulate_fast(design, ref, plant, dist)
        assert not res.y.flags.writeable and not res.u.flags.writeable
        assert np.shares_memory(res.d, dist.d)  # the frozen disturbances, not a copy
        part = simulate_fast(design, ref, plant, dist, keep="sae")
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


class TestMemoryFilterFunction:
    def test_function_equals_matrix(self):
        design, ref, plant, dist = case("three stages, other plant orders")
        n = ref.size
        Q = (2 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)) / 4
        seen = []

        def smooth(rows):
            seen.append(rows.shape)
            return rows @ Q.T

        by_matrix = simulate_fast(design, ref, plant, dist, memory_filter=Q)
        by_function = simulate_fast(design, ref, plant, dist, memory_filter=smooth)
        assert_same_run(by_function, by_matrix, rel=1e-12)
        assert seen == [(4, n)] * dist.batches  # every batch, rows y0, y1, y2, u
        slow = simulate_fast(design, ref, plant, dist, memory_filter=smooth, engine="python")
        assert_same_run(slow, by_matrix)
        ens = simulate_fast_ensemble(design, ref, plant, [dist, dist], memory_filter=smooth)
        np.testing.assert_allclose(ens.u[1], by_matrix.u, rtol=1e-12)

    def test_bad_result(self):
        design, ref, plant, dist = case("paper, Solution 2 (mismatch, noise)")
        with pytest.raises(SimulationError, match="memory_filter must return finite rows"):
            simulate_fast(design, ref, plant, dist, memory_filter=lambda rows: rows[:1])
        with pytest.raises(SimulationError, match="memory_filter's result must be"):
            simulate_fast(design, ref, plant, dist, memory_filter=lambda rows: "x")


class TestSpecializedKernels:
    """Kernels generated for one structure (cascade_ilc._kernels) give the same numbers."""

    @pytest.fixture(autouse=True)
    def always(self, monkeypatch):
        monkeypatch.setattr(engine, "SPECIALIZE_SAMPLES", 0)  # every run specializes

    def specialized(self, design, plant, observed=None):
        from cascade_ilc import _kernels

        rows = (0,) if not hasattr(design, "C") else (observed or tuple(range(design.stages)))
        law, plants = engine._law_of(design, rows), engine._plants_of((plant,))
        key = _kernels.structure(
            plants.stages, plants.n, plants.m, law.rows, law.last, law.width, law.moves.size
        )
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
        fast = simulate_fast(design, ref, plant, dist)
        assert self.specialized(design, plant)
        assert_same_run(fast, reference_run(design, ref, plant, dist))

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_random_chains_with_filter_and_recorded_batch(self, seed):
        # random S = 2..4, orders, horizons; a banded memory filter; a recorded batch 0
        rng = np.random.default_rng(100 + seed)
        S = 2 + seed % 3
        model, plant = random_chain(rng, S), random_chain(rng, S)
        N = int(rng.integers(S, 8))
        M = int(rng.integers(1, N + 1))
        T, K = int(rng.integers(5, 30)), 3
        design = design_cascade(model, N, M, 1.0, rng.uniform(0, 5), rng.uniform(1, 10))
        ref = rng.normal(size=T + 1) * 10
        dist = Disturbances.draw([SignalSpec(noise=1.0)] * S, K, T, seed)
        batch0 = BatchRecord(rng.normal(size=(S, T + 1)), rng.normal(size=T + 1))
        Q = (2 * np.eye(T + 1) + np.eye(T + 1, k=1) + np.eye(T + 1, k=-1)) / 4
        FilteredController.Q = Q
        expected = simulate(FilteredController(design, ref, batch0), CascadePlant(plant), dist)
        got = simulate_fast(design, ref, plant, dist, initial_batch=batch0, memory_filter=Q)
        assert self.specialized(design, plant)
        assert_same_run(got, expected)

    @pytest.mark.parametrize("name", ["diverges in batch 6", "three stages, other plant orders"])
    def test_ensemble_in_lanes_with_divergent_members(self, name):
        # 6 members: one full block of 4 lanes and a partial one; per-lane plants
        from cascade_ilc import _kernels

        design, ref, plant, dist = case(name)
        plants = perturbed_plants(plant, 6, 0.3, seed=1)
        res = simulate_fast_ensemble(design, ref, plants, dist)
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
        # y0(t) = -a0_1 y0(t-1) + b0_0 * 0 (y1(t) not yet measured) + b0_1 y1(t-1) + d0
        assert "sb += b0_0 * 0.0" in text and "sb += b0_1 * x1_1" in text
        # the law's windows: y0(t-1..t) and y1(t-1), in registers
        assert "v += w0_0 * x0_1" in text and "v += w0_1 * x0_0" in text
        assert "v += w1_0 * x1_1" in text
