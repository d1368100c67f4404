"""Tests of cascade_ilc.learning_filter and of the filter in the controllers."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cascade_ilc import learning_filter
from cascade_ilc.controllers import BatchRecord, IntegratedController, LoopController
from cascade_ilc.design import design_cascade
from cascade_ilc.exceptions import DesignError
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, SignalSpec, simulate

PAPER = paper_scenario()


class TestGain:
    @pytest.mark.parametrize(("cutoff", "order"), [(0.1, 1), (1.0, 2), (2.5, 4)])
    def test_butterworth_forward_backward(self, cutoff, order):
        q = LearningFilter(cutoff, order)
        w = np.linspace(0, np.pi, 101)
        H = q.gain(w)
        assert H[0] == 1.0 and H[-1] == 0.0
        assert q.gain([cutoff])[0] == pytest.approx(0.5)  # -6 dB at the cut-off (filtfilt)
        assert np.all(np.diff(H) <= 0) and np.all((H >= 0) & (H <= 1))
        # |H_butter|^2 of the order-n digital Butterworth filter (bilinear transform)
        import scipy.signal

        b, a = scipy.signal.butter(order, cutoff / np.pi)
        _, resp = scipy.signal.freqz(b, a, worN=w[1:-1])
        assert np.allclose(H[1:-1], np.abs(resp) ** 2, atol=1e-10)

    def test_kernel_has_that_response(self):
        q = LearningFilter(0.7, 3)
        h = q.kernel()
        w = np.linspace(0, np.pi, 33)
        H = h[0] + 2 * np.cos(np.outer(w, np.arange(1, h.size))) @ h[1:]
        assert np.allclose(H, q.gain(w), atol=1e-13)
        assert h[0] + 2 * h[1:].sum() == pytest.approx(1.0, abs=1e-15)
        assert abs(h[-1]) < 1e-15  # cut where it has decayed

    def test_validation(self):
        for bad in (0.0, np.pi, -1.0, "1", [1.0]):
            with pytest.raises(DesignError, match="cutoff"):
                LearningFilter(bad)
        for bad in (0, 9, 1.5, True):
            with pytest.raises(DesignError, match="order"):
                LearningFilter(1.0, bad)
        with pytest.raises(DesignError, match="omega"):
            LearningFilter(1.0).gain([4.0])
        with pytest.raises(DesignError, match="T must be"):
            LearningFilter(1.0).matrix(0)
        with pytest.raises(DesignError, match="signal"):
            LearningFilter(1.0).apply(3.0)


class TestMatrix:
    def test_rows_and_boundaries(self):
        q = LearningFilter(1.0, 2)
        h = q.kernel()
        L = h.size - 1
        T = 3 * L
        Q = q.matrix(T)
        assert Q.shape == (T + 1, T + 1)
        assert np.allclose(Q.sum(axis=1), 1.0, atol=1e-14)  # constants pass unchanged
        t = T // 2
        assert np.allclose(Q[t, t - L : t + L + 1], np.concatenate([h[::-1], h[1:]]))
        # mirror before t = 0: f(-1) = f(0), so Q[0, 0] = h(0) + h(1)
        assert Q[0, 0] == pytest.approx(h[0] + h[1])
        # hold beyond T: Q[T, T] = h(0) + sum_{m >= 1} h(m)
        assert Q[T, T] == pytest.approx(h[0] + h[1:].sum())
        assert np.allclose(Q[:-L, :-L], Q[:-L, :-L].T)  # zero phase away from the hold
        assert not Q.flags.writeable

    def test_apply_is_the_matrix(self):
        q = LearningFilter(0.4, 2)
        x = np.random.default_rng(0).standard_normal((3, 4, 51))
        Q = q.matrix(50)
        assert np.allclose(q.apply(x), x @ Q.T, atol=1e-14)
        assert np.allclose(q.apply(np.moveaxis(x, -1, 0), axis=0), np.moveaxis(x @ Q.T, -1, 0))

    def test_low_pass(self):
        q = LearningFilter(0.5, 2)
        T = 400
        t = np.arange(T + 1)
        mid = slice(100, 300)
        for w in (0.1, 0.5, 1.5):
            out = q.apply(np.cos(w * t))
            assert np.allclose(out[mid], q.gain([w])[0] * np.cos(w * t)[mid], atol=1e-9)

    def test_a_long_kernel_on_a_short_batch(self):
        q = LearningFilter(0.05, 2)  # the kernel is longer than the batch
        assert q.kernel().size > 100
        Q = q.matrix(20)
        assert np.allclose(Q.sum(axis=1), 1.0)
        assert np.allclose(q.apply(np.full(21, 3.0)), 3.0)

    def test_to_dict(self):
        assert LearningFilter(1.25, 3).to_dict() == {"cutoff": 1.25, "order": 3}


class TestRecursion:
    """The recursive form the compiled engine runs (_recursion, _apply_recursion) is Q."""

    @pytest.mark.parametrize(
        ("cutoff", "order"),
        [(0.3, 1), (1.0, 2), (0.8, 2), (2.0, 4), (3.0, 3), (1.5, 5), (0.5, 8), (0.05, 8)],
    )
    @pytest.mark.parametrize("T", [1, 4, 37, 200])
    def test_equals_the_matrix(self, cutoff, order, T):
        q = LearningFilter(cutoff, order)
        rec = learning_filter._recursion(cutoff, order)
        assert rec is not None and rec[0].shape == ((order + 1) // 2, 4)  # pairs + real pole
        x = np.random.default_rng(order).normal(50.0, 30.0, size=(3, T + 1))
        got = learning_filter._apply_recursion(*rec, x)
        # the matrix Q (mirror before t = 0, hold beyond T) is the reference, to 1e-12
        np.testing.assert_allclose(got, q.apply(x), rtol=0, atol=1e-12 * np.max(np.abs(x)))

    def test_impulse_response_is_the_kernel(self):
        # away from both ends, Q of a unit impulse is h(t - s) itself
        q = LearningFilter(0.7, 3)
        h = q.kernel()
        T = 4 * h.size
        x = np.zeros(T + 1)
        x[T // 2] = 1.0
        got = learning_filter._apply_recursion(*learning_filter._recursion(0.7, 3), x)
        np.testing.assert_allclose(got[T // 2 : T // 2 + h.size], h, atol=1e-15)

    def test_clustered_poles_are_refused(self):
        # a very low cut-off: the check against the kernel fails, the engine keeps Q
        assert learning_filter._recursion(0.001, 1) is None
        assert learning_filter._recursion(0.01, 8) is None


def paper_design(filt):
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=filt)


def stable(rng, n):
    return np.poly(rng.uniform(-0.8, 0.8, size=n)) if n else np.ones(1)


class TestControllersWithFilter:
    """The loop form (35)-(41) stays equal to the integrated law (33) with the filter."""

    def test_paper_with_noise(self):
        d = paper_design(LearningFilter(1.0, 2))
        T, K = 60, 6
        ref = PAPER.reference[: T + 1]
        dist = Disturbances.draw(PAPER.disturbances, K, T, seed=4)
        a = simulate(IntegratedController(d, ref), CascadePlant(PAPER.plant), dist)
        b = simulate(LoopController(d, ref), CascadePlant(PAPER.plant), dist)
        assert np.max(np.abs(a.u - b.u)) < 1e-12 * np.max(np.abs(a.u))

    @settings(max_examples=12, deadline=None)
    @given(
        seed=st.integers(0, 10_000),
        S=st.sampled_from([2, 3]),
        cutoff=st.floats(0.2, 3.0),
        order=st.integers(1, 4),
        recorded=st.booleans(),
    )
    def test_property(self, seed, S, cutoff, order, recorded):
        rng = np.random.default_rng(seed)
        stages = [
            SubProcess(stable(rng, rng.integers(1, 3)), np.r_[0.0, rng.uniform(0.3, 1.0, 2)])
            for _ in range(S - 1)
        ]
        stages.append(SubProcess(stable(rng, 1), rng.uniform(0.3, 1.0, 2)))
        model = Cascade(tuple(stages))
        d = design_cascade(
            model, 5, 2, 1.0, 1.0, 0.5, learning_filter=LearningFilter(cutoff, order)
        )
        T, K = 25, 4
        ref = np.where(np.arange(T + 1) < 12, 1.0, 2.0)
        batch0 = None
        if recorded:
            batch0 = BatchRecord(rng.standard_normal((S, T + 1)), rng.standard_normal(T + 1))
        dist = Disturbances.draw([SignalSpec(noise=0.1)] * S, K, T, seed=seed)
        plant = CascadePlant(model)
        a = simulate(IntegratedController(d, ref, batch0), plant, dist)
        b = simulate(LoopController(d, ref, batch0), CascadePlant(model), dist)
        assert np.max(np.abs(a.u - b.u)) < 1e-10 * max(np.max(np.abs(a.u)), 1.0)

    def test_memory_is_filtered_and_the_record_is_not(self):
        q = LearningFilter(0.5, 2)
        d = paper_design(q)
        T = 30
        ctrl = IntegratedController(d, PAPER.reference[: T + 1])
        plant = CascadePlant(PAPER.plant)
        ctrl.start_batch()
        plant.start_batch()
        ys, us = [], []
        for _ in range(T + 1):
            y0 = plant.measure(np.zeros(2))
            u = ctrl.step(y0)
            y1 = plant.apply(u, np.zeros(2))
            ctrl.observe_inner(y1)
            ys.append((y0, y1))
            us.append(u)
        closed = ctrl.end_batch()
        assert np.array_equal(closed.u, us)  # end_batch returns the batch as measured
        assert np.allclose(ctrl.memory.u, q.apply(np.array(us)))  # the next batch learns Q u
        assert np.allclose(ctrl.memory.y, q.apply(np.array(ys).T))

    def test_no_filter_is_the_paper_law(self):
        d = paper_design(None)
        assert d.learning_filter is None
        assert replace(d, learning_filter=LearningFilter(1.0)).law is d.law


class TestScenarioFilter:
    """``[design] learning_filter`` in a scenario file: Solution 2 learns through it."""

    TOML = """
T = 40
batches = 3
solutions = ["solution2", "solution2-loops"]
[[plant.stages]]
A = [1, -0.75]
B = [0, 0, 0.9, 0.1]
[[plant.stages]]
A = [1, -0.45]
B = [1.1]
[[model.stages]]
A = [1, -0.7]
B = [0, 0, 1]
[[model.stages]]
A = [1, -0.5]
B = [1]
[design]
N = 4
M = 3
alpha = 1
beta = 0.1
gamma = 0.001
learning_filter = { cutoff = 0.8, order = 3 }
[reference]
initial = 1
steps = [{ at = 20, value = 2 }]
[disturbance.d1]
noise = 0.1
"""

    def test_load_design_and_run(self, tmp_path):
        from cascade_ilc.scenarios import (
            load_scenario,
            make_design,
            run_scenario,
            scenario_from_dict,
        )

        path = tmp_path / "f.toml"
        path.write_text(self.TOML)
        sc = load_scenario(path)
        assert sc.learning_filter == LearningFilter(0.8, 3)
        assert make_design(sc, "solution2").learning_filter == LearningFilter(0.8, 3)
        again = scenario_from_dict(sc.to_dict())
        assert again.learning_filter == sc.learning_filter
        fast = run_scenario(sc)  # the compiled engine, given the filter's matrix
        slow = run_scenario(sc, engine="python")
        for key in sc.solutions:
            assert np.allclose(fast[key].u, slow[key].u, rtol=1e-9, atol=1e-12)
        assert np.allclose(slow["solution2"].u, slow["solution2-loops"].u, rtol=1e-12)
        data = sc.to_dict()
        del data["design"]["learning_filter"]
        plain = run_scenario(scenario_from_dict(data))
        assert not np.allclose(plain["solution2"].u[-1], slow["solution2"].u[-1])

    def test_bad_filter_keys(self, tmp_path):
        from cascade_ilc.exceptions import ScenarioError
        from cascade_ilc.scenarios import load_scenario

        for bad, match in [
            ("learning_filter = { cutoff = 4.0 }", "cutoff must be a frequency"),
            ("learning_filter = { order = 2 }", "missing key 'design.learning_filter.cutoff'"),
            (
                "learning_filter = { cutoff = 1.0, width = 2 }",
                "unknown key 'design.learning_filter.width'",
            ),
            ("learning_filter = 1.0", "design.learning_filter must be a table"),
        ]:
            path = tmp_path / "bad.toml"
            path.write_text(self.TOML.replace("learning_filter = { cutoff = 0.8, order = 3 }", bad))
            with pytest.raises(ScenarioError, match=match):
                load_scenario(path)
