"""Tests of cascade_ilc.simulation: the true process, disturbances, closed-loop runs."""

import numpy as np
import pytest
from scipy.signal import lfilter

from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.exceptions import SimulationError
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import (
    BatchPlant,
    CascadePlant,
    Disturbances,
    SignalSpec,
    SimulationResult,
    simulate,
    simulate_ensemble,
)

PAPER = paper_scenario()


def paper_design():
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma)


class TestCascadePlant:
    def test_open_loop_matches_lfilter(self):
        # A0 y0 = B0 y1 + d0 and A1 y1 = B1 u + d1 (docs/conventions.md: equation errors), so
        # y1 = B1/A1 u + 1/A1 d1 and y0 = B0/A0 y1 + 1/A0 d0, as scipy.signal.lfilter computes.
        rng = np.random.default_rng(0)
        plant = CascadePlant(PAPER.plant)
        u, d0, d1 = rng.normal(size=(3, 50))
        plant.start_batch()
        y0 = np.empty(50)
        y1 = np.empty(50)
        for t in range(50):
            y0[t] = plant.measure(np.array([d0[t], d1[t]]))
            y1[t] = plant.apply(u[t], np.array([d0[t], d1[t]]))
        outer, inner = PAPER.plant.outer, PAPER.plant.inner
        y1_ref = lfilter(inner.B, inner.A, u) + lfilter([1.0], inner.A, d1)
        y0_ref = lfilter(outer.B, outer.A, y1_ref) + lfilter([1.0], outer.A, d0)
        np.testing.assert_allclose(y1, y1_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(y0, y0_ref, rtol=1e-12, atol=1e-12)

    def test_causal_order(self):
        # y0(t) is measured before u(t) is chosen: it cannot depend on u(t) (docs/conventions.md).
        plant = CascadePlant(PAPER.plant)
        plant.start_batch()
        zero = np.zeros(2)
        assert plant.measure(zero) == 0.0
        assert plant.apply(1.0, zero) == 1.0  # (43): y1(0) = u(0), b_{1,0} = 1
        # (42): y0(1) = 1.239 y1(0) (only lag 1 of B0 reaches back to t = 0).
        assert plant.measure(zero) == pytest.approx(1.239)

    def test_start_batch_returns_to_rest(self):
        plant = CascadePlant(PAPER.plant)
        plant.start_batch()
        plant.measure(np.ones(2))
        plant.apply(1.0, np.ones(2))
        plant.start_batch()
        assert plant.measure(np.zeros(2)) == 0.0

    def test_three_stages_match_lfilter(self):
        # A_i y_i = B_i y_{i+1} + d_i down the chain (docs/conventions.md: equation errors).
        rng = np.random.default_rng(1)
        chain = Cascade(
            (
                SubProcess([1.0, -0.9], [0.0, 0.5, 0.2]),
                SubProcess([1.0, -0.7, 0.1], [0.0, 0.8]),
                SubProcess([1.0, -0.5], [1.0, 0.3]),
            )
        )
        plant = CascadePlant(chain)
        assert plant.stages == 3
        u, d = rng.normal(size=40), rng.normal(size=(3, 40))
        plant.start_batch()
        y = np.empty((3, 40))
        for t in range(40):
            y[:2, t] = plant.measure(d[:, t])  # y0(t), y1(t) before u(t)
            y[2, t] = plant.apply(u[t], d[:, t])
        x = u
        for i in (2, 1, 0):
            st = chain.stages[i]
            x = lfilter(st.B, st.A, x) + lfilter([1.0], st.A, d[i])
            np.testing.assert_allclose(y[i], x, rtol=1e-12, atol=1e-12)

    def test_rejects_non_cascade(self):
        with pytest.raises(SimulationError, match="cascade must be a Cascade, got SubProcess"):
            CascadePlant(PAPER.plant.outer)

    def test_is_a_batch_plant(self):
        assert isinstance(CascadePlant(PAPER.plant), BatchPlant)


class TestDisturbances:
    def test_paper_disturbances(self):
        # (44) d0 = 5 sin(0.05 t); (45) d1 = 2 n(t, k), n uniform on [-1, 1].
        dist = Disturbances.draw([PAPER.d0, PAPER.d1], 4, 200, seed=1)
        np.testing.assert_allclose(dist.d0[2], 5 * np.sin(0.05 * np.arange(201)))
        assert np.all(np.abs(dist.d1) <= 2.0)
        assert np.std(dist.d1) == pytest.approx(2 / np.sqrt(3), rel=0.05)  # std of U[-2, 2]
        assert not np.array_equal(dist.d1[0], dist.d1[1])  # drawn afresh per batch

    def test_seeds(self):
        a = Disturbances.draw([SignalSpec(noise=1.0), SignalSpec(noise=2.0)], 3, 20, seed=7)
        b = Disturbances.draw([SignalSpec(noise=1.0), SignalSpec(noise=2.0)], 3, 20, seed=7)
        c = Disturbances.draw([SignalSpec(noise=1.0), SignalSpec(noise=2.0)], 3, 20, seed=8)
        np.testing.assert_array_equal(a.d0, b.d0)
        np.testing.assert_array_equal(a.d1, b.d1)
        assert not np.array_equal(a.d1, c.d1)

    def test_streams_are_independent(self):
        # d1's noise does not change when d0's noise is switched off.
        a = Disturbances.draw([SignalSpec(noise=1.0), SignalSpec(noise=2.0)], 3, 20, seed=7)
        b = Disturbances.draw([SignalSpec(), SignalSpec(noise=2.0)], 3, 20, seed=7)
        np.testing.assert_array_equal(a.d1, b.d1)

    def test_gaussian(self):
        d = Disturbances.draw(
            [SignalSpec(noise=3.0, noise_kind="gaussian"), SignalSpec()], 50, 99, 0
        )
        assert np.std(d.d0) == pytest.approx(3.0, rel=0.05)

    def test_broadcast_repeatable(self):
        d = Disturbances([np.arange(5.0), np.zeros((3, 5))])
        assert d.d0.shape == (3, 5)
        np.testing.assert_array_equal(d.d0[2], np.arange(5.0))
        assert d.batches == 3 and d.T == 4

    @pytest.mark.parametrize(
        ("d0", "d1", "batches", "match"),
        [
            (np.zeros(5), np.zeros(5), None, "give batches=K"),
            (np.zeros((2, 5)), np.zeros((3, 5)), None, "give batches=K"),
            (np.zeros((2, 5)), np.zeros((2, 6)), None, "every stage's disturbance must have"),
            (np.zeros((2, 2, 5)), np.zeros(5), 2, "shape"),
            (np.full(5, np.nan), np.zeros(5), 2, "d0 must be finite"),
        ],
    )
    def test_validation(self, d0, d1, batches, match):
        with pytest.raises(SimulationError, match=match):
            Disturbances([d0, d1], batches)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"noise": -1.0}, "noise must be >= 0"),
            ({"noise_kind": "pink"}, "noise_kind must be 'uniform' or 'gaussian'"),
            ({"sinusoids": ((1.0, 2.0),)}, "triples"),
            ({"sinusoids": (("a", 1, 2),)}, "triples"),
            ({"offset": np.inf}, "finite"),
        ],
    )
    def test_signal_spec_validation(self, kwargs, match):
        with pytest.raises(SimulationError, match=match):
            SignalSpec(**kwargs)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"offset": "a"}, "offset must be a number"),
            ({"noise": None}, "noise must be a number"),
            ({"noise": [1, 2]}, "noise must be a finite number"),
            ({"values": [[1, 2], [3]]}, "values must be a table of numbers"),
            ({"values": "abc"}, "values must be a table of numbers"),
            ({"values": 5}, r"values must be finite, of shape \(T\+1,\) or \(K, T\+1\)"),
            ({"values": [1, np.nan]}, "values must be finite"),
            ({"sinusoids": ((1.0, np.inf, 0.0),)}, "sinusoids must be finite"),
        ],
    )
    def test_signal_spec_types(self, kwargs, match):
        with pytest.raises(SimulationError, match=match):
            SignalSpec(**kwargs)

    def test_signal_spec_values_equality(self):
        assert SignalSpec(values=[1.0, 2.0]) == SignalSpec(values=np.array([1, 2]))
        assert SignalSpec(values=[1.0, 2.0]) != SignalSpec(values=[1.0, 3.0])
        assert hash(SignalSpec(noise=2)) == hash(SignalSpec(noise=2.0))

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"batches": -1}, "batches must be an integer >= 1, got -1"),
            ({"batches": 2.5}, "batches must be an integer >= 1, got 2.5"),
            ({"batches": True}, "batches must be an integer >= 1"),
            ({"T": 0}, "T must be an integer >= 1, got 0"),
            ({"seed": -1}, "seed must be an integer >= 0, got -1"),
            ({"seed": None}, "seed must be an integer >= 0, got None"),
            ({"specs": [None, SignalSpec()]}, "d0 must be a SignalSpec, got NoneType"),
            ({"specs": [SignalSpec()]}, "one per stage"),
            ({"specs": SignalSpec()}, "one per stage"),
        ],
    )
    def test_draw_validation(self, kwargs, match):
        args = {"specs": [SignalSpec(), SignalSpec(noise=1)], "batches": 2, "T": 10, "seed": 0}
        args.update(kwargs)
        with pytest.raises(SimulationError, match=match):
            Disturbances.draw(**args)

    def test_values_must_cover_the_run(self):
        spec = SignalSpec(values=np.zeros((2, 11)))
        with pytest.raises(SimulationError, match=r"d1: values has shape \(2, 11\).*K >= 3"):
            Disturbances.draw([SignalSpec(), spec], 3, 10, seed=0)
        with pytest.raises(
            SimulationError, match=r"d0: values has shape \(2, 11\): expected \(13,\)"
        ):
            Disturbances.draw([spec, SignalSpec()], 2, 12, seed=0)

    def test_zeros_validation(self):
        with pytest.raises(SimulationError, match="T must be an integer >= 1, got -1"):
            Disturbances.zeros(2, -1)
        with pytest.raises(SimulationError, match="batches must be an integer >= 1, got 0"):
            Disturbances.zeros(0, 5)

    def test_does_not_freeze_the_callers_array(self):
        d0 = np.zeros((2, 5))
        dist = Disturbances([d0, d0])
        assert d0.flags.writeable and not np.shares_memory(dist.d, d0)  # a copy was taken
        d0[0, 0] = 1.0  # the caller's array is still writable ...
        assert dist.d[0, 0, 0] == 0.0 and dist.d[1, 0, 0] == 0.0  # ... and the copy unchanged
        assert not dist.d.flags.writeable  # the copy is frozen (results are not written)


class TestSimulationResult:
    def test_indices_by_hand(self):
        ref = np.array([5.0, 5.0, 5.0])
        y0 = np.array([[0.0, 4.0, 7.0], [9.0, 5.0, 5.0]])
        z = np.zeros_like(y0)
        res = SimulationResult("x", ref, np.stack([y0, z]), z, np.stack([z, z]))
        np.testing.assert_array_equal(res.error, [[5, 1, -2], [-4, 0, 0]])
        # (50) skips t = 0: SAE(1) = |1| + |-2| = 3, SAE(2) = 0.
        np.testing.assert_array_equal(res.sae, [3.0, 0.0])
        np.testing.assert_allclose(res.rmse, [np.sqrt(2.5), 0.0])
        np.testing.assert_array_equal(res.iae, res.sae)

    def test_error_and_iae_are_computed_once_when_read(self):
        ref = np.array([5.0, 5.0, 5.0])
        y0 = np.array([[0.0, 4.0, 7.0], [9.0, 5.0, 5.0]])
        z = np.zeros_like(y0)
        res = SimulationResult(
            "x", ref, np.stack([y0, z]), z, np.stack([z, z]), aborted=np.array([False, True])
        )
        assert "error" not in vars(res) and "iae" not in vars(res)  # not computed yet
        # IAE = SAE at sample time 1: |1| + |-2| = 3 (t = 0 not counted); aborted: NaN
        np.testing.assert_array_equal(res.iae, [3.0, np.nan])
        np.testing.assert_array_equal(res.error, [[5, 1, -2], [-4, 0, 0]])
        assert res.error is res.error and res.iae is res.iae  # computed once, then kept
        assert not res.error.flags.writeable and not res.iae.flags.writeable

    def test_types_checked(self):
        zz = np.zeros((2, 2, 3))
        with pytest.raises(SimulationError, match=r"u must have shape \(K, T\+1\), got \(3,\)"):
            SimulationResult("x", np.zeros(3), zz, np.zeros(3), zz)
        with pytest.raises(SimulationError, match="u must be numbers"):
            SimulationResult("x", np.zeros(3), zz, [["a"] * 3] * 2, zz)

    def test_shapes_checked(self):
        z = np.zeros((2, 3))
        zz = np.zeros((2, 2, 3))
        with pytest.raises(SimulationError, match=r"y has shape \(2, 2, 2\), expected \(S, 2, 3\)"):
            SimulationResult("x", np.zeros(3), np.zeros((2, 2, 2)), z, zz)
        with pytest.raises(SimulationError, match=r"y has shape \(1, 2, 3\)"):
            SimulationResult("x", np.zeros(3), np.zeros((1, 2, 3)), z, np.zeros((1, 2, 3)))
        with pytest.raises(SimulationError, match=r"d has shape \(3, 2, 3\)"):
            SimulationResult("x", np.zeros(3), zz, z, np.zeros((3, 2, 3)))
        with pytest.raises(SimulationError, match="reference has shape"):
            SimulationResult("x", np.zeros(4), zz, z, zz)


class QuadraticValvePlant:
    """A user-supplied nonlinear plant: the inner stage responds to u + 0.01 u^2."""

    stages = 2

    def __init__(self):
        self.start_batch()

    def start_batch(self):
        self.y0 = [0.0, 0.0]
        self.y1 = 0.0

    def measure(self, d):
        y = 0.9 * self.y0[0] + 0.1 * self.y1 + d[0]
        self.y0 = [y, self.y0[0]]
        return y

    def apply(self, u, d):
        self.y1 = 0.5 * self.y1 + u + 0.01 * u * u + d[1]
        return self.y1


class TestSimulate:
    def test_records_and_metrics(self):
        T, K = 50, 3
        ref = np.ones(T + 1)
        res = simulate(
            IntegratedController(paper_design(), ref),
            CascadePlant(PAPER.model),
            Disturbances.zeros(K, T),
            label="s2",
        )
        assert res.y0.shape == res.y1.shape == res.u.shape == (K, T + 1)
        assert res.batches == K and res.T == T and res.label == "s2"
        np.testing.assert_array_equal(res.error, ref - res.y0)
        assert res.diverged_at is None
        assert not res.y0.flags.writeable

    def test_same_as_step_by_step(self):
        # simulate(engine="python") is the documented loop of the step interface, nothing
        # more (the compiled engine gives the same to rounding: tests/test_engine.py).
        T = 30
        ref = PAPER.reference[: T + 1]
        dist = Disturbances.draw([PAPER.d0, PAPER.d1], 2, T, seed=4)
        res = simulate(
            IntegratedController(paper_design(), ref),
            CascadePlant(PAPER.plant),
            dist,
            engine="python",
        )
        ctrl, plant = IntegratedController(paper_design(), ref), CascadePlant(PAPER.plant)
        for j in range(2):
            ctrl.start_batch()
            plant.start_batch()
            for t in range(T + 1):
                u = ctrl.step(plant.measure(dist.d[:, j, t]))
                assert u == res.u[j, t]
                ctrl.observe_inner(plant.apply(u, dist.d[:, j, t]))
            ctrl.end_batch()

    def test_nonlinear_user_plant(self):
        T = 40
        res = simulate(
            IntegratedController(paper_design(), np.full(T + 1, 2.0)),
            QuadraticValvePlant(),
            Disturbances.zeros(8, T),
        )
        assert np.all(np.isfinite(res.y0))
        assert res.sae[-1] < res.sae[0]

    def test_divergence_is_stopped_and_flagged(self):
        # A true inner stage whose gain has the opposite sign of the model's: positive feedback.
        plant = Cascade.of(PAPER.model.outer, SubProcess([1, -0.8], [-3.0]))
        T = 200
        res = simulate(
            IntegratedController(paper_design(), PAPER.reference),
            CascadePlant(plant),
            Disturbances.zeros(3, T),
        )
        k, _ = res.diverged_at
        assert k == 1
        assert np.isnan(res.y0[0, -1])
        assert np.isinf(res.sae[0]) and np.isinf(res.sae[-1])

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"controller": object()}, "controller must be a BatchController"),
            ({"plant": object()}, "plant must have stages, start_batch"),
            ({"disturbances": np.zeros((2, 11))}, "disturbances must be Disturbances"),
            (
                {"disturbances": Disturbances.zeros(2, 12)},
                r"cover t = 0..12, the reference t = 0..10",
            ),
        ],
    )
    def test_validation(self, kwargs, match):
        args = {
            "controller": IntegratedController(paper_design(), np.ones(11)),
            "plant": CascadePlant(PAPER.model),
            "disturbances": Disturbances.zeros(2, 10),
        }
        args.update(kwargs)
        with pytest.raises(SimulationError, match=match):
            simulate(args["controller"], args["plant"], args["disturbances"])


class TestEnsemble:
    def test_seeds_and_plants(self):
        T, K = 20, 3
        ref = PAPER.reference[: T + 1]
        dists = [Disturbances.draw([PAPER.d0, PAPER.d1], K, T, seed=s) for s in range(3)]
        plants = [CascadePlant(PAPER.plant), CascadePlant(PAPER.model), CascadePlant(PAPER.plant)]
        ctrl = IntegratedController(paper_design(), ref)
        for engine in ("auto", "python"):
            ens = simulate_ensemble(ctrl, plants, dists, engine=engine)
            assert len(ens) == 3 and ctrl.k == 1  # the controller passed is not advanced
            assert ens.y0.shape == (3, K, T + 1) and ens.sae.shape == (3, K)
            for name in ("y1", "u", "error"):
                np.testing.assert_array_equal(getattr(ens, name)[1], getattr(ens[1], name))
            for e in range(3):
                one = IntegratedController(paper_design(), ref)
                single = simulate(one, plants[e], dists[e], engine=engine)
                np.testing.assert_array_equal(ens[e].u, single.u)
            assert not np.array_equal(ens.u[0], ens.u[2])  # same plant, other noise

    def test_members_start_from_the_controllers_state(self):
        T, K = 20, 2
        ref = PAPER.reference[: T + 1]
        dist = Disturbances.draw([PAPER.d0, PAPER.d1], K, T, seed=3)
        ctrl = IntegratedController(paper_design(), ref)
        simulate(ctrl, PAPER.plant, dist)  # ctrl is now at batch 3
        ens = simulate_ensemble(ctrl, [PAPER.plant, QuadraticValvePlant()], dist)
        assert ctrl.k == K + 1
        for e, plant in enumerate([PAPER.plant, QuadraticValvePlant()]):
            again = IntegratedController(paper_design(), ref)
            again.restore(ctrl.state())
            np.testing.assert_allclose(ens[e].u, simulate(again, plant, dist).u, rtol=1e-12)

    def test_broadcast_one_plant(self):
        dists = [
            Disturbances.draw([SignalSpec(), SignalSpec(noise=1)], 2, 10, seed=s) for s in range(4)
        ]
        ens = simulate_ensemble(
            IntegratedController(paper_design(), np.ones(11)), CascadePlant(PAPER.model), dists
        )
        assert ens.sae.shape == (4, 2)

    def test_controller_checked(self):
        with pytest.raises(SimulationError, match="controller must be a BatchController"):
            simulate_ensemble(None, CascadePlant(PAPER.model), Disturbances.zeros(2, 10))

    def test_members_share_shapes(self):
        dists = [Disturbances.zeros(2, 10), Disturbances.zeros(3, 10)]
        with pytest.raises(SimulationError, match="same shape"):
            simulate_ensemble(
                IntegratedController(paper_design(), np.ones(11)), CascadePlant(PAPER.model), dists
            )

    def test_member_counts(self):
        dists = [Disturbances.zeros(2, 10)] * 3
        plants = [CascadePlant(PAPER.model)] * 2
        ctrl = IntegratedController(paper_design(), np.ones(11))
        with pytest.raises(SimulationError, match="plants must have 1 or 3 members, got 2"):
            simulate_ensemble(ctrl, plants, dists)
        with pytest.raises(SimulationError, match="non-empty sequence"):
            simulate_ensemble(ctrl, [], dists)
        with pytest.raises(SimulationError, match="plants must be a BatchPlant or Cascade"):
            simulate_ensemble(ctrl, 3, dists)
