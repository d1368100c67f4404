"""Tests of cascade_ilc.controllers: the two realizations of Solution 2 and Solution 1."""

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matrix_form import MatrixBaseline, MatrixIntegrated

from cascade_ilc.constraints import Bounds, Constraints
from cascade_ilc.controllers import (
    BaselineController,
    BatchRecord,
    IntegratedController,
    LoopController,
    as_reference,
)
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.exceptions import CallOrderError, DesignError, SimulationError
from cascade_ilc.faults import FaultPolicy
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, SignalSpec, simulate

PAPER = paper_scenario()


def stable(rng, n, *, scale=0.8):
    """A monic polynomial with n real roots drawn in (-scale, scale)."""
    return np.poly(rng.uniform(-scale, scale, size=n)) if n else np.ones(1)


def random_cascade(rng, n0, m0, n1, m1):
    """A random stable cascade: outer B strictly proper, inner b_{1,0} != 0."""
    b0 = np.concatenate([[0.0], rng.uniform(0.2, 1.0, size=m0)])
    b1 = rng.uniform(0.2, 1.0, size=m1 + 1)
    return Cascade.of(SubProcess(stable(rng, n0), b0), SubProcess(stable(rng, n1), b1))


def perturbed(cascade, rng, p=0.05):
    """The same orders with coefficients perturbed by up to p (relative): a mismatched plant."""
    stages = []
    for s in cascade.stages:
        a = s.A * (1 + rng.uniform(-p, p, s.A.size))
        a[0] = 1.0
        b = s.B * (1 + rng.uniform(-p, p, s.B.size))
        stages.append(SubProcess(a, b))
    return Cascade(tuple(stages))


def relative_gap(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


# (n0, m0, n1, m1, N, M, beta): several orders, M < N and M = N, N = 1.
IDENTITY_CASES = [
    (1, 2, 1, 0, 5, 2, 10.0),
    (2, 3, 2, 1, 6, 6, 1.0),
    (3, 1, 1, 2, 4, 1, 0.5),
    (1, 1, 0, 0, 1, 1, 2.0),
    (2, 2, 3, 2, 8, 3, 5.0),
]


class TestThreeLoopEqualsIntegrated:
    """(35)-(41) are an exact rewriting of (33) (section 4, docs/conventions.md)."""

    @pytest.mark.parametrize(("n0", "m0", "n1", "m1", "N", "M", "beta"), IDENTITY_CASES)
    def test_closed_loop_with_mismatch_and_noise(self, n0, m0, n1, m1, N, M, beta):
        rng = np.random.default_rng(100 + 7 * n0 + m0 + 11 * n1 + m1)
        model = random_cascade(rng, n0, m0, n1, m1)
        plant = perturbed(model, rng)
        design = design_cascade(model, N, M, alpha=1.0, beta=beta, gamma=rng.uniform(0.5, 5.0))
        T, K = 60, 6
        ref = np.where(np.arange(T + 1) < 30, 1.0, 2.0)
        dist = Disturbances.draw(
            [SignalSpec(sinusoids=((0.1, 0.2, 0.0),)), SignalSpec(noise=0.05)], K, T, seed=3
        )
        a = simulate(IntegratedController(design, ref), CascadePlant(plant), dist)
        b = simulate(LoopController(design, ref), CascadePlant(plant), dist)
        assert a.diverged_at is None
        assert relative_gap(b.u, a.u) < 1e-9  # docs/conventions.md: agree to about 1e-12
        assert relative_gap(b.y0, a.y0) < 1e-9

    def test_paper_scenario(self):
        sc = PAPER
        w = sc.design
        design = design_cascade(sc.model, w.N, w.M, w.alpha, w.beta, w.gamma)
        dist = Disturbances.draw([sc.d0, sc.d1], 10, sc.T, seed=1)
        a = simulate(IntegratedController(design, sc.reference), CascadePlant(sc.plant), dist)
        b = simulate(LoopController(design, sc.reference), CascadePlant(sc.plant), dist)
        assert relative_gap(b.u, a.u) < 1e-12

    def test_per_index_weights(self):
        rng = np.random.default_rng(5)
        model = random_cascade(rng, 2, 2, 1, 1)
        N, M = 5, 3
        design = design_cascade(
            model, N, M, alpha=rng.uniform(0.1, 2, N), beta=rng.uniform(0.1, 2, N),
            gamma=rng.uniform(0.5, 3, M),
        )  # fmt: skip
        ref = np.linspace(0, 3, 41)
        dist = Disturbances.draw([SignalSpec(), SignalSpec(noise=0.1)], 5, 40, seed=2)
        plant = CascadePlant(perturbed(model, np.random.default_rng(9)))
        a = simulate(IntegratedController(design, ref), plant, dist)
        b = simulate(LoopController(design, ref), plant, dist)
        assert relative_gap(b.u, a.u) < 1e-9

    def test_recorded_initial_batch(self):
        # With a recorded batch 0 the three-loop form carries a fixed feed-forward c(t),
        # which keeps it equal to the integrated law (see LoopController).
        rng = np.random.default_rng(11)
        model = random_cascade(rng, 2, 2, 1, 1)
        design = design_cascade(model, 4, 2, 1.0, 2.0, 3.0)
        T = 30
        batch0 = BatchRecord.of(
            rng.normal(size=T + 1), rng.normal(size=T + 1), rng.normal(size=T + 1)
        )
        ref = np.ones(T + 1)
        dist = Disturbances.zeros(4, T)
        a = simulate(IntegratedController(design, ref, batch0), CascadePlant(model), dist)
        b = simulate(LoopController(design, ref, batch0), CascadePlant(model), dist)
        assert relative_gap(b.u, a.u) < 1e-9

    def test_outer_ilc_reference_41(self):
        # (41) with y_r0(., 0) = 0 and batch 0 zero: y_r0(t, 1) = e(t+1..t+N, 0) = y_r(t+1..t+N),
        # held at y_r(T) beyond T.
        ref = np.arange(8.0)
        ctrl = LoopController(paper_design(), ref)
        ctrl.start_batch()
        for _ in range(8):
            ctrl.step(0.0)
            ctrl.observe_inner(0.0)
        ctrl.end_batch()
        yr0 = ctrl.outer_ilc_reference
        assert yr0.shape == (8, 5)
        np.testing.assert_array_equal(yr0[0], [1, 2, 3, 4, 5])
        np.testing.assert_array_equal(yr0[5], [6, 7, 7, 7, 7])

    def test_needs_nonsingular_p(self):
        # beta = 0 with b_{0,1} = 0 (model (46): B0 = q^-2) makes G0'QG0 + R singular.
        design = design_cascade(PAPER.model, 5, 2, 1.0, 0.0, 100.0)
        assert design.L is None
        with pytest.raises(DesignError, match=r"loop form .* non-singular"):
            LoopController(design, PAPER.reference)
        IntegratedController(design, PAPER.reference)  # the integrated law still exists


class TestIntegratedLaw:
    def test_hand_computed_first_input(self):
        # Paper's model (46)-(47), N = 2, M = 1, alpha = 1, beta = 0, gamma = 1.
        d = design_cascade(PAPER.model, 2, 1, alpha=1.0, beta=0.0, gamma=1.0)
        # (14)-(15): A01 = [[1, 0], [-0.995, 1]], B01 = [[b01, 0], [b02, b01]] = [[0, 0], [1, 0]],
        # so G0 = A01^-1 B01 = [[0, 0], [1, 0]] (20).
        np.testing.assert_allclose(d.G0, [[0, 0], [1, 0]])
        # (10): A'1 = (1 - q^-1)(1 - 0.8 q^-1) = 1 - 1.8 q^-1 + 0.8 q^-2; (16)-(17):
        # A11 = [[1, 0], [-1.8, 1]], B11 = I, so G1 = A11^-1 = [[1, 0], [1.8, 1]] (23);
        # M = 1 keeps its first column (27).
        np.testing.assert_allclose(d.G1M[:, 0], [1, 1.8])
        # (32): H = (G0 G1M)'(G0 G1M) + 0 + 1 = 1 + 1 = 2 since G0 G1M = [0, 1]';
        # K = H^-1 G1M' = [0.5, 0.9].
        np.testing.assert_allclose(d.K, [[0.5, 0.9]])
        # (33) at t = 0 of batch 1, all signals zero: v = K1 G0'Q y_r(1..2) = [0, 0.5] y_r(1..2).
        np.testing.assert_allclose(d.Gamma, [0.0, 0.5])
        ctrl = IntegratedController(d, np.full(11, 3.0))
        ctrl.start_batch()
        assert ctrl.step(0.0) == pytest.approx(0.5 * 3.0)  # u(0, 1) = v(0, 1) = 1.5

    @pytest.mark.parametrize("cls", [IntegratedController, LoopController])
    def test_zero_previous_error_repeats_the_previous_input(self, cls):
        # (34) integrates along both directions: u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + v.
        # If batch k-1 tracked its reference exactly and batch k sees the same measurements,
        # every Δk term and e(., k-1) vanish, so v = 0 at every t and u(., k) = u(., k-1).
        rng = np.random.default_rng(3)
        T = 25
        y0, y1, u = rng.normal(size=(3, T + 1))
        batch0 = BatchRecord.of(y0, y1, u)
        ctrl = cls(paper_design(), y0, initial_batch=batch0)  # reference = batch 0's y0
        ctrl.start_batch()
        for t in range(T + 1):
            assert ctrl.step(y0[t]) == pytest.approx(u[t], abs=1e-9 * np.max(np.abs(u)))
            ctrl.observe_inner(y1[t])
        ctrl.end_batch()


class TestBaseline:
    def test_explodes_on_paper_scenario_first_batch(self):
        # Section 5: "the control system is totally unstable" (Fig. 4); docs/conventions.md:
        # "its SAE explodes, already within the first batch".
        sc = PAPER
        b = sc.baseline
        design = design_baseline(sc.model, b.N, b.M, b.alpha, b.gamma)
        dist = Disturbances.draw([sc.d0, sc.d1], 1, sc.T, seed=0)
        res = simulate(BaselineController(design, sc.reference), CascadePlant(sc.plant), dist)
        assert res.sae[0] > 1e6

    def test_tracks_exact_model(self):
        # With plant = series model and no disturbance the baseline is a sound GPC.
        sc = PAPER
        design = design_baseline(sc.model, 5, 2, 1.0, 100.0)
        res = simulate(
            BaselineController(design, sc.reference),
            CascadePlant(sc.model),
            Disturbances.zeros(10, sc.T),
        )
        assert res.sae[-1] < res.sae[0]

    def test_observe_inner_is_optional(self):
        d = design_baseline(PAPER.model, 5, 2, 1.0, 100.0)
        ctrl = BaselineController(d, np.ones(4))
        ctrl.start_batch()
        for _ in range(4):
            ctrl.step(0.0)
        ctrl.end_batch()
        assert ctrl.k == 2


def paper_design():
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma)


@pytest.mark.parametrize("cls", [IntegratedController, LoopController])
class TestStepInterface:
    def test_call_order(self, cls):
        ctrl = cls(paper_design(), np.ones(3))
        with pytest.raises(CallOrderError, match="start_batch"):
            ctrl.step(0.0)
        with pytest.raises(CallOrderError, match="must follow step"):
            ctrl.observe_inner(0.0)
        ctrl.start_batch()
        with pytest.raises(CallOrderError, match="in progress"):
            ctrl.start_batch()
        ctrl.step(0.0)
        with pytest.raises(CallOrderError, match=r"observe_inner\(\) for t=0"):
            ctrl.step(0.0)
        ctrl.observe_inner(0.0)
        with pytest.raises(CallOrderError, match="incomplete: 1 of 3 samples"):
            ctrl.end_batch()
        for _ in range(2):
            ctrl.step(0.0)
            ctrl.observe_inner(0.0)
        with pytest.raises(CallOrderError, match="T \\+ 1 = 3 samples"):
            ctrl.step(0.0)
        ctrl.end_batch()
        assert ctrl.k == 2

    @pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, "x", "1.0", None, [1.0]])
    def test_bad_measurement_leaves_memory_intact(self, cls, bad):
        ref = PAPER.reference[:21]
        clean, faulty = cls(paper_design(), ref), cls(paper_design(), ref)
        for ctrl in (clean, faulty):
            ctrl.start_batch()
        us = []
        for t in range(21):
            y0 = 10.0 * np.sin(0.3 * t)
            if t == 7:
                with pytest.raises(SimulationError, match=r"y0\(t=7, k=1\)"):
                    faulty.step(bad)
            u_clean, u_faulty = clean.step(y0), faulty.step(y0)
            assert u_faulty == u_clean
            if t == 9:
                with pytest.raises(SimulationError, match=r"y1\(t=9, k=1\)"):
                    faulty.observe_inner(bad)
            clean.observe_inner(0.5 * y0)
            faulty.observe_inner(0.5 * y0)
            us.append(u_clean)
        assert np.all(np.isfinite(us))

    def test_pickled_controller_continues_identically(self, cls):
        # A controller pickled between batches (with constraints, whose generated check
        # is made again when loaded) makes bit-identical moves to the original.
        cons = Constraints(u=Bounds(-3.0, 13.0), rate=Bounds(-0.5, 0.5))
        ctrl = cls(paper_design(), PAPER.reference[:16], constraints=cons)

        def batch(c, j):
            c.start_batch()
            us = []
            for t in range(16):
                us.append(c.step(5.0 * np.sin(0.4 * t + j)))
                c.observe_inner(2.0 * np.sin(0.4 * t + j))
            c.end_batch()
            return us, c.constraint_status.tolist()

        batch(ctrl, 0)
        copy = pickle.loads(pickle.dumps(ctrl))
        for j in (1, 2):
            (u_copy, s_copy), (u_ctrl, s_ctrl) = batch(copy, j), batch(ctrl, j)
            assert u_copy == u_ctrl and s_copy == s_ctrl
            assert max(s_ctrl) > 0  # the bounds were active: the check was exercised

    def test_the_last_restore_is_what_the_next_batch_learns_from(self, cls):
        # What a memory fixes is computed when the next batch starts: a controller that
        # started a batch from one state and is then restored to another learns from the
        # other, as a controller only ever given that one; restoring a controller's own
        # state continues it as if nothing happened.
        ref = PAPER.reference[:16]

        def batch(c, j, abort=False):
            c.start_batch()
            us = []
            for t in range(16):
                us.append(c.step(5.0 * np.sin(0.4 * t + j)))
                c.observe_inner(2.0 * np.sin(0.4 * t + j))
                if abort and t == 3:
                    c.abort_batch()
                    return us
            c.end_batch()
            return us

        ran = cls(paper_design(), ref)
        batch(ran, 0)
        first = ran.state()
        batch(ran, 1)
        second = ran.state()
        switched, once, resumed = (cls(paper_design(), ref) for _ in range(3))
        switched.restore(second)
        batch(switched, 7, abort=True)  # a batch started (and aborted) from `second`
        switched.restore(first)
        once.restore(first)
        resumed.restore(second)
        assert batch(switched, 2) == batch(once, 2)
        assert batch(resumed, 2) == batch(ran, 2) != batch(cls(paper_design(), ref), 2)

    def test_public_names_of_the_package(self, cls):
        # The package is split into modules; every public object keeps the package's
        # name (pickles and documentation name cascade_ilc.controllers.X).
        import cascade_ilc
        import cascade_ilc.controllers as pkg

        for name in pkg.__all__:
            assert getattr(pkg, name).__module__ == "cascade_ilc.controllers", name
        assert cascade_ilc.IntegratedController is pkg.IntegratedController
        state = cls(paper_design(), np.ones(4)).state()
        assert b"cascade_ilc.controllers" in pickle.dumps(state)
        assert b"cascade_ilc.controllers._" not in pickle.dumps(state)

    def test_memory_is_bounded(self, cls):
        # A controller keeps the previous batch, not the history: everything it holds
        # (as pickle serializes it, lists and dicts included) keeps the same size.
        ctrl = cls(paper_design(), PAPER.reference[:11])

        def nbytes():
            return len(pickle.dumps(ctrl))

        sizes = []
        for _ in range(30):
            ctrl.start_batch()
            for t in range(11):
                ctrl.step(float(t))
                ctrl.observe_inner(0.0)
            ctrl.end_batch()
            sizes.append(nbytes())
        assert len(set(sizes)) == 1

    def test_overflowing_input_is_refused(self, cls):
        # Finite but huge measurements (±1.7e308) make the law overflow within a few
        # samples: the step is refused and the memory is as before it.
        ref = PAPER.reference[:6]
        clean, faulty = cls(paper_design(), ref), cls(paper_design(), ref)
        clean.start_batch()
        faulty.start_batch()
        huge = [1.7e308, -1.7e308, 1.7e308, -1.7e308]
        for t, y in enumerate(huge):
            try:
                u = faulty.step(y)
            except SimulationError as exc:
                assert f"u(t={t}, k=1)" in str(exc) and "overflow" in str(exc)
                break
            assert u == clean.step(y)
            clean.observe_inner(y)
            faulty.observe_inner(y)
        else:
            pytest.fail("the law did not overflow")
        assert faulty.t == t - 1
        # Everything the controller holds equals what a controller never given y(t) holds.
        assert pickle.dumps(faulty) == pickle.dumps(clean)

    def test_memory_is_last_batch(self, cls):
        ctrl = cls(paper_design(), np.ones(4))
        ctrl.start_batch()
        us = []
        for t in range(4):
            us.append(ctrl.step(float(t)))
            ctrl.observe_inner(2.0 * t)
        record = ctrl.end_batch()
        np.testing.assert_array_equal(record.y0, [0, 1, 2, 3])
        np.testing.assert_array_equal(record.y1, [0, 2, 4, 6])
        np.testing.assert_array_equal(record.u, us)
        assert not record.u.flags.writeable


class TestValidation:
    def test_wrong_design_kind(self):
        base = design_baseline(PAPER.model, 5, 2, 1.0, 100.0)
        with pytest.raises(DesignError, match="needs a CascadeDesign, got BaselineDesign"):
            IntegratedController(base, np.ones(5))
        with pytest.raises(DesignError, match="needs a BaselineDesign, got CascadeDesign"):
            BaselineController(paper_design(), np.ones(5))

    @pytest.mark.parametrize(
        ("ref", "match"),
        [
            ([1.0], "at least 2 values"),
            ([[1.0, 2.0]], "at least 2 values"),
            ([1.0, np.nan], "finite"),
            ("abc", "sequence of numbers"),
        ],
    )
    def test_reference(self, ref, match):
        with pytest.raises(SimulationError, match=match):
            as_reference(ref)

    def test_initial_batch_length(self):
        rec = BatchRecord.of(np.zeros(5), np.zeros(5), np.zeros(5))
        with pytest.raises(
            SimulationError, match="initial_batch must be a BatchRecord with 2 stages and T = 9"
        ):
            IntegratedController(paper_design(), np.ones(10), rec)

    def test_batch_record_types(self):
        with pytest.raises(SimulationError, match="y0 must be a sequence of numbers"):
            BatchRecord.of("ab", np.zeros(2), np.zeros(2))
        with pytest.raises(
            SimulationError, match=r"y0 must be one-dimensional, got shape \(1, 2\)"
        ):
            BatchRecord.of([[0.0, 1.0]], np.zeros(2), np.zeros(2))

    def test_batch_record(self):
        with pytest.raises(SimulationError, match=r"y1 must have shape \(3,\)"):
            BatchRecord.of(np.zeros(3), np.zeros(4), np.zeros(3))
        with pytest.raises(SimulationError, match="u must be finite"):
            BatchRecord.of(np.zeros(3), np.zeros(3), [0, np.nan, 0])


class TestIdentityProperty:
    """The three-loop form equals the integrated law for any model, weights and data."""

    @settings(max_examples=60, deadline=None)
    @given(
        n0=st.integers(0, 3),
        m0=st.integers(1, 3),
        n1=st.integers(0, 2),
        m1=st.integers(0, 2),
        N=st.integers(1, 6),
        data=st.data(),
    )
    def test_any_measurements(self, n0, m0, n1, m1, N, data):
        seed = data.draw(st.integers(0, 2**32 - 1))
        rng = np.random.default_rng(seed)
        M = data.draw(st.integers(1, N))
        model = random_cascade(rng, n0, m0, n1, m1)
        design = design_cascade(
            model, N, M, alpha=rng.uniform(0.1, 2, N), beta=rng.uniform(0.1, 2, N),
            gamma=rng.uniform(0.1, 5, M),
        )  # fmt: skip
        T = int(rng.integers(1, 15))
        ref = rng.normal(size=T + 1)
        a, b = IntegratedController(design, ref), LoopController(design, ref)
        # Measurements need not come from a plant: the identity is algebraic (section 4).
        for _ in range(3):
            a.start_batch()
            b.start_batch()
            for _ in range(T + 1):
                y0, y1 = rng.normal(size=2)
                ua, ub = a.step(y0), b.step(y0)
                assert ub == pytest.approx(ua, rel=1e-9, abs=1e-9 * (1 + abs(ua)))
                a.observe_inner(y1)
                b.observe_inner(y1)
            a.end_batch()
            b.end_batch()


def random_chain(rng, S, *, orders=None):
    """A random stable chain of S stages: all but the innermost strictly proper."""
    stages = []
    for i in range(S):
        n, m = orders[i] if orders else (int(rng.integers(0, 3)), int(rng.integers(1, 3)))
        b = rng.uniform(0.2, 1.0, size=m + 1)
        if i < S - 1:
            b[0] = 0.0
        stages.append(SubProcess(stable(rng, n), b))
    return Cascade(tuple(stages))


class TestChains:
    """S > 2 stages (docs/multistage.md): S + 1 loops equal the integrated law."""

    @pytest.mark.parametrize(
        ("S", "N", "M", "orders"),
        [
            (3, 5, 2, [(1, 2), (2, 1), (1, 1)]),
            (3, 4, 4, [(2, 1), (1, 2), (0, 0)]),
            (4, 6, 3, [(1, 1), (1, 2), (2, 1), (1, 0)]),
            (3, 2, 1, [(1, 1), (1, 1), (1, 1)]),  # N = S - 1: the shortest that reaches y0
        ],
    )
    def test_loops_equal_integrated_in_closed_loop(self, S, N, M, orders):
        rng = np.random.default_rng(S * 10 + N + M)
        model = random_chain(rng, S, orders=orders)
        plant = perturbed(model, rng)
        betas = rng.uniform(0.5, 3.0, size=(S - 1, N))
        design = design_cascade(model, N, M, 1.0, betas, rng.uniform(0.5, 5.0))
        T, K = 50, 5
        ref = np.where(np.arange(T + 1) < 25, 1.0, 2.0)
        specs = [SignalSpec(sinusoids=((0.1, 0.2, 0.0),))] + [SignalSpec(noise=0.05)] * (S - 1)
        dist = Disturbances.draw(specs, K, T, seed=S)
        a = simulate(IntegratedController(design, ref), CascadePlant(plant), dist)
        b = simulate(LoopController(design, ref), CascadePlant(plant), dist)
        assert a.diverged_at is None and a.y.shape == (S, K, T + 1)
        assert relative_gap(b.u, a.u) < 1e-9  # docs/multistage.md: an exact rewriting

    def test_recorded_initial_batch(self):
        rng = np.random.default_rng(4)
        model = random_chain(rng, 3)
        design = design_cascade(model, 4, 2, 1.0, 2.0, 3.0)
        T = 25
        batch0 = BatchRecord(rng.normal(size=(3, T + 1)), rng.normal(size=T + 1))
        ref = np.ones(T + 1)
        dist = Disturbances.zeros(3, T, stages=3)
        a = simulate(IntegratedController(design, ref, batch0), CascadePlant(model), dist)
        b = simulate(LoopController(design, ref, batch0), CascadePlant(model), dist)
        assert relative_gap(b.u, a.u) < 1e-9

    def test_chained_predictions_are_exact(self):
        # Plant = model, no disturbance: at every (t, k), Δk ŷ_0 = Π_0 G_{S-1,M} v + φ_0 with the
        # moves the run actually made (M = N, so nothing is truncated) equals the measured Δk y0
        # over t+1..t+N, using only measurements available at t (docs/multistage.md).
        rng = np.random.default_rng(8)
        model = random_chain(rng, 3, orders=[(1, 2), (2, 1), (1, 1)])
        N = 4
        design = design_cascade(model, N, N, 1.0, 1.0, 2.0)
        T, K = 30, 3
        ref = rng.normal(size=T + 1)
        res = simulate(
            IntegratedController(design, ref), CascadePlant(model), Disturbances.zeros(K, T, 3)
        )
        pad = 6
        y = np.pad(res.y, ((0, 0), (0, 0), (pad, N + 1)))
        u = np.pad(res.u, ((0, 0), (pad, N + 1)))
        y_prev = np.concatenate([np.zeros_like(y[:, :1]), y[:, :-1]], axis=1)
        u_prev = np.concatenate([np.zeros_like(u[:1]), u[:-1]])
        dy, du = y - y_prev, u - u_prev
        ddu = np.diff(du, axis=-1, prepend=0.0)
        for k in range(K):
            for t in range(0, T - N):
                c = pad + t

                def past(sig, last, count, c=c):
                    return sig[c + last - count + 1 : c + last + 1]

                F = []
                for j, pred in enumerate(design.predictors):
                    w = past(dy[j, k], pred.shift - 1, pred.n_w_past)
                    x_sig = ddu[k] if j == 2 else dy[j + 1, k]
                    F.append(pred.free_response(w, past(x_sig, pred.x_shift - 1, pred.n_x_past)))
                v = ddu[k, c : c + N]
                pred_y2 = design.G1M @ v + F[2]
                pred_y1 = design.predictors[1].G @ pred_y2 + F[1]
                pred_y0 = design.predictors[0].G @ pred_y1 + F[0]
                np.testing.assert_allclose(pred_y2, dy[2, k, c : c + N], atol=1e-9)
                np.testing.assert_allclose(pred_y1, dy[1, k, c + 1 : c + N + 1], atol=1e-9)
                np.testing.assert_allclose(pred_y0, dy[0, k, c + 1 : c + N + 1], atol=1e-9)

    def test_two_stage_design_on_three_stages(self):
        # observed=(0, 2): a design on the merged chain reads y0 and y2 only; y1 is recorded.
        rng = np.random.default_rng(6)
        chain = random_chain(rng, 3)
        design = design_cascade(chain.observed((0, 2)), 5, 2, 1.0, 1.0, 2.0)
        T = 30
        ref = np.ones(T + 1)
        dist = Disturbances.draw([SignalSpec(noise=0.05)] * 3, 3, T, seed=1)
        a = simulate(IntegratedController(design, ref, observed=(0, 2)), CascadePlant(chain), dist)
        b = simulate(LoopController(design, ref, observed=(0, 2)), CascadePlant(chain), dist)
        assert a.y.shape == (3, 3, T + 1)
        assert relative_gap(b.u, a.u) < 1e-9
        # the same inputs as the two-stage controller driven with y0 and y2 by hand
        c = IntegratedController(design, ref)
        for k in range(3):
            c.start_batch()
            for t in range(T + 1):
                assert c.step(a.y0[k, t]) == pytest.approx(a.u[k, t], rel=1e-12, abs=1e-12)
                c.observe_inner(a.y[2, k, t])
            c.end_batch()

    @pytest.mark.parametrize(
        ("observed", "match"),
        [((0, 1), "design's 2 stages"), ((1, 2), "from 0"), ((0, 2, 1), "2 stages"),
         ((0, 0), "increasing"), ("ab", "increasing")],
    )  # fmt: skip
    def test_observed_validation(self, observed, match):
        design = design_cascade(random_chain(np.random.default_rng(1), 2), 3, 1)
        if observed == (0, 1):
            IntegratedController(design, np.ones(5), observed=observed)  # the default, fine
            return
        with pytest.raises(DesignError, match=match):
            IntegratedController(design, np.ones(5), observed=observed)

    def test_step_takes_the_outer_outputs(self):
        design = design_cascade(random_chain(np.random.default_rng(2), 3), 3, 1)
        ctrl = IntegratedController(design, np.ones(5))
        ctrl.start_batch()
        with pytest.raises(SimulationError, match=r"takes the 2 output\(s\) measured before u"):
            ctrl.step(1.0)
        with pytest.raises(SimulationError, match=r"y1\(t=0, k=1\) is nan"):
            ctrl.step([1.0, np.nan])
        assert np.isfinite(ctrl.step([1.0, 2.0]))
        ctrl.observe_inner(0.5)
        assert ctrl.stages == 3

    @settings(max_examples=30, deadline=None)
    @given(S=st.integers(3, 5), extra=st.integers(0, 3), data=st.data())
    def test_identity_on_any_measurements(self, S, extra, data):
        N = S - 1 + extra  # u(t) reaches y0 at t + S - 1 at the earliest
        rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
        M = data.draw(st.integers(1, N))
        model = random_chain(rng, S)
        betas = rng.uniform(0.1, 2, size=(S - 1, N))
        design = design_cascade(model, N, M, rng.uniform(0.1, 2, N), betas, rng.uniform(0.1, 5, M))
        T = int(rng.integers(1, 12))
        ref = rng.normal(size=T + 1)
        a, b = IntegratedController(design, ref), LoopController(design, ref)
        for _ in range(3):
            a.start_batch()
            b.start_batch()
            for _ in range(T + 1):
                ys = rng.normal(size=S)
                ua, ub = a.step(ys[: S - 1]), b.step(ys[: S - 1])
                assert ub == pytest.approx(ua, rel=1e-9, abs=1e-9 * (1 + abs(ua)))
                a.observe_inner(ys[-1])
                b.observe_inner(ys[-1])
            a.end_batch()
            b.end_batch()


class TestTwoStageReduction:
    """Regression test: the general S-stage code reproduces the two-stage code's numbers.

    This is not a correctness check (the recording came from this project's own earlier
    code); correctness is checked against the independent oracles (test_independent.py for
    S = 2, test_independent_chain.py for S >= 3).
    """

    def test_paper_scenario_matches_the_two_stage_recording(self):
        # REGRESSION REFERENCE: tests/data/two_stage_reference.npz was recorded with the
        # two-stage-only code (commit 16d2938) from run_scenario(paper_scenario(), 20, seed=0).
        from pathlib import Path

        from cascade_ilc.scenarios import run_scenario

        ref = np.load(Path(__file__).parent / "data" / "two_stage_reference.npz")
        res = run_scenario(PAPER, batches=20, seed=0)["solution2"]
        assert relative_gap(res.u, ref["paper_u"]) < 1e-12
        assert relative_gap(res.y0, ref["paper_y0"]) < 1e-12
        assert relative_gap(res.y1, ref["paper_y1"]) < 1e-12


class TestCollapsedEqualsMatrixForm:
    """The controllers' collapsed law equals the matrix form of (33) (tests/matrix_form.py).

    Closed loop on a mismatched plant with noise: every u(t, k) of the fast controller
    equals the matrix-form reference's to 1e-9 relative, for random chains of S = 2..4
    stages, with and without a learning filter, constraints, a fault policy and a
    recorded batch 0; Solution 1 likewise.
    """

    @staticmethod
    def binding(u):
        """Bounds inside a free run's range of u and Δt u: the QP is solved at some samples."""
        lo, hi = u.min(), u.max()
        rate = 0.5 * np.abs(np.diff(u, axis=1)).max()
        cut = 0.2 * (hi - lo)
        return Constraints(u=Bounds(lo + cut, hi - cut), rate=Bounds(-rate, rate))

    @staticmethod
    def run_pair(fast, slow, plant_model, dist, bad=None):
        """Both controllers, each on its own copy of the plant.

        Returns the largest relative gap of u, the highest constraint status seen and the
        number of replaced measurements of every batch.
        """
        worst, pa, pb = 0.0, CascadePlant(plant_model), CascadePlant(plant_model)
        statuses, replaced = [], []
        for j in range(dist.batches):
            for c, p in ((fast, pa), (slow, pb)):
                c.start_batch()
                p.start_batch()
            for t in range(fast.T + 1):
                d = dist.d[:, j, t]
                ya, yb = pa.measure(d), pb.measure(d)
                if bad is not None and (j, t) in bad:  # a sensor fault, given to both
                    ya = yb = np.nan if np.ndim(ya) == 0 else [np.nan, *np.atleast_1d(ya)[1:]]
                ua, ub = fast.step(ya), slow.step(yb)
                assert np.isfinite(ua) and np.isfinite(ub), (j, t)  # max() would drop a NaN
                worst = max(worst, abs(ua - ub) / (1.0 + abs(ub)))
                fast.observe_inner(pa.apply(ua, d))
                slow.observe_inner(pb.apply(ub, d))
            fast.end_batch()
            slow.end_batch()
            assert np.array_equal(fast.constraint_status, slow.constraint_status)
            assert np.array_equal(fast.replaced, slow.replaced)
            statuses.append(fast.constraint_status.max())
            replaced.append(int(fast.replaced.sum()))
        return worst, max(statuses), replaced

    @pytest.mark.parametrize("S", [2, 3, 4])
    @pytest.mark.parametrize("extra", ["plain", "filter", "constraints", "faults", "batch0"])
    def test_integrated(self, S, extra):
        rng = np.random.default_rng(40 + S)
        model = random_chain(rng, S)
        N, M, T = 4 + S % 2, 2, 30
        q = LearningFilter(1.0) if extra == "filter" else None
        design = design_cascade(model, N, M, beta=2.0, gamma=5.0, learning_filter=q)
        ref = np.where(np.arange(T + 1) < 15, 1.0, 2.0)
        kw = {}
        b0 = None
        if extra == "batch0":  # a recorded batch 0 (random signals)
            b0 = BatchRecord(rng.normal(size=(S, T + 1)), rng.normal(size=T + 1))
        dist = Disturbances(0.05 * rng.uniform(-1, 1, size=(S, 4, T + 1)))
        plant = perturbed(model, rng)
        if extra == "constraints":
            free = simulate(IntegratedController(design, ref), CascadePlant(plant), dist)
            kw["constraints"] = self.binding(free.u)
        if extra == "faults":
            kw["faults"] = FaultPolicy("predict")
        fast = IntegratedController(design, ref, b0, **kw)
        slow = MatrixIntegrated(design, ref, b0, **kw)
        bad = {(1, 5), (2, 11)} if extra == "faults" else None  # (batch, sample) of a NaN y0
        worst, status, replaced = self.run_pair(fast, slow, plant, dist, bad)
        assert worst < 1e-9
        if extra == "constraints":
            assert status >= 1  # some samples solved the QP (the projection was exercised)
        if extra == "faults":  # one NaN y0 in batches 2 and 3 (bad), each replaced by "predict"
            assert replaced == [0, 1, 1, 0] and slow.k == 5

    @pytest.mark.parametrize("extra", ["plain", "constraints", "batch0"])
    def test_baseline(self, extra):
        rng = np.random.default_rng(7)
        model = random_cascade(rng, 1, 2, 1, 1)
        T = 30
        design = design_baseline(model, 5, 2, gamma=5.0)
        ref = np.where(np.arange(T + 1) < 15, 1.0, 2.0)
        b0, kw = None, {}
        if extra == "batch0":
            b0 = BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1))
        dist = Disturbances(0.05 * rng.uniform(-1, 1, size=(2, 4, T + 1)))
        plant = perturbed(model, rng, 0.02)
        if extra == "constraints":
            free = simulate(BaselineController(design, ref), CascadePlant(plant), dist)
            kw["constraints"] = self.binding(free.u)
        fast = BaselineController(design, ref, b0, **kw)
        slow = MatrixBaseline(design, ref, b0, **kw)
        worst, status, _ = self.run_pair(fast, slow, plant, dist)
        assert worst < 1e-9
        assert status >= 1 or extra != "constraints"
