"""Tests of cascade_ilc.analysis: the lifted map, the verdict, robustness and tuning maps.

Every prediction is checked against the step-by-step controllers run by ``simulate()``
on a ``CascadePlant`` (the pure-Python path), never against the analysis itself.
"""

import functools
import importlib
import inspect
import pkgutil
import re
from dataclasses import replace

import numpy as np
import pytest

import cascade_ilc
from cascade_ilc import analysis
from cascade_ilc.analysis import (
    FILTER_PLACEMENTS,
    VERDICTS,
    _robustness,
    _spectra,
    _tuning_map,
    analyze,
    analyze_scenario,
    choose_filter,
    largest_perturbation,
    learning_gain,
    lifted_map,
    robustness,
    time_direction,
    tuning_map,
    uncertainty_set,
    verdict,
)
from cascade_ilc.controllers import BaselineController, IntegratedController, LoopController
from cascade_ilc.design import Weights, design_baseline, design_cascade
from cascade_ilc.exceptions import DesignError, ModelError, NumericalError, SimulationError
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.metrics import sae
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, SignalSpec, simulate

PAPER = paper_scenario()

# Small processes (coefficients chosen by hand: stable, mismatched, one non-minimum-phase).
# (delay 2 from u to y0, so that e(1) is out of reach and the SAE limit is not 0)
TWO_MODEL = Cascade.of(SubProcess([1, -0.7], [0, 0, 1.0]), SubProcess([1, -0.5], [1.0]))
TWO_PLANT = Cascade.of(SubProcess([1, -0.75], [0, 0, 0.9, 0.1]), SubProcess([1, -0.45], [1.1]))
THREE_MODEL = Cascade(
    (
        SubProcess([1, -0.8], [0, 0.5]),
        SubProcess([1, -0.6], [0, 1.0]),
        SubProcess([1, -0.5], [1.0]),
    )
)
THREE_PLANT = Cascade(
    (
        SubProcess([1, -0.82], [0, 0.45]),
        SubProcess([1, -0.55, 0.05], [0, 1.1]),
        SubProcess([1, -0.45], [0.9, 0.1]),
    )
)
# delay 1: the plant's extra sample of delay is out of the law's reach (e(1) is read but
# cannot be changed), which drives the inputs beyond T - 2 at the limit
ONE_MODEL = Cascade.of(SubProcess([1, -0.7], [0, 1.0]), SubProcess([1, -0.5], [1.0]))
# zero of B0 at q = 2: a non-minimum-phase outer stage
NMP = Cascade.of(SubProcess([1, -0.9], [0, -0.5, 1.0]), SubProcess([1, -0.7], [1.0, 0.3]))


def step_reference(T):
    return np.where(np.arange(T + 1) < (T + 1) // 2, 1.0, 2.0)


def repeatable(S, T):
    """A sinusoid on the outer stage and offsets on the others, the same in every batch."""
    t = np.arange(T + 1)
    return np.stack([0.3 * np.sin(0.2 * t)] + [np.full(T + 1, 0.1)] * (S - 1))


def controller(kind, design, ref, S, observed=None):
    if kind == "baseline":
        return BaselineController(design, ref, stages=S)
    cls = IntegratedController if kind == "integrated" else LoopController
    return cls(design, ref, observed=observed)


def record(res, k):
    """Batch ``k`` (0-based) of a simulation as the lifted state X."""
    return np.concatenate([*res.y[:, k], res.u[k]])


def relgap(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


def paper_design(**kw):
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, **kw)


# (label, design, plant, controller kind, observed)
MAP_CASES = [
    ("paper S2, M<N", lambda: paper_design(), PAPER.plant, "integrated", None),
    ("paper S2 loops", lambda: paper_design(), PAPER.plant, "loops", None),
    (
        "paper S1",
        lambda: design_baseline(PAPER.model, 5, 2, 1.0, 100.0),
        PAPER.plant,
        "baseline",
        None,
    ),
    (
        "three stages S2",
        lambda: design_cascade(THREE_MODEL, 4, 2, 1.0, [[1.0], [2.0]], 0.5),
        THREE_PLANT,
        "integrated",
        None,
    ),
    (
        "three stages S1",
        lambda: design_baseline(THREE_MODEL, 4, 2, 1.0, 0.5),
        THREE_PLANT,
        "baseline",
        None,
    ),
    (
        "two-stage design on three",
        lambda: design_cascade(THREE_MODEL.observed((0, 2)), 5, 2, 1.0, 1.0, 0.5),
        THREE_PLANT,
        "integrated",
        (0, 2),
    ),
    (
        "paper S2 with filter",
        lambda: paper_design(learning_filter=LearningFilter(0.9, 2)),
        PAPER.plant,
        "integrated",
        None,
    ),
    (
        "filter, three stages, loops",
        lambda: design_cascade(
            THREE_MODEL, 4, 2, 1.0, 1.0, 0.5, learning_filter=LearningFilter(1.2, 1)
        ),
        THREE_PLANT,
        "loops",
        None,
    ),
]


class TestLiftedMap:
    """X_k = Φ X_{k-1} + c_k reproduces simulate() batch by batch (issue item 1)."""

    @pytest.mark.parametrize(("label", "make", "plant", "kind", "observed"), MAP_CASES)
    @pytest.mark.parametrize("noise", [False, True])
    def test_matches_simulation(self, label, make, plant, kind, observed, noise):
        design = make()
        T, K, S = 30, 5, len(plant.stages)
        ref = step_reference(T)
        d = repeatable(S, T)
        specs = [SignalSpec(values=row, noise=0.05 if noise else 0.0) for row in d]
        dist = Disturbances.draw(specs, K, T, seed=11)
        res = simulate(controller(kind, design, ref, S, observed), CascadePlant(plant), dist)
        lm = lifted_map(design, plant, ref, observed=observed)
        Phi = lm.matrix()
        X = np.zeros(lm.size)  # batch 0 is all zeros (docs/conventions.md)
        for k in range(K):
            X_next = Phi @ X + lm.offset(dist.d[:, k])
            assert relgap(X_next, record(res, k)) < 1e-9, (label, k)
            # step() without forming Φ, from the simulated record
            assert relgap(lm.step(X, dist.d[:, k]), X_next) < 1e-9
            X = record(res, k)

    def test_structure(self):
        lm = lifted_map(paper_design(), PAPER.plant, step_reference(20))
        n = 21
        assert lm.matrix().shape == (3 * n, 3 * n)
        Gamma = np.vstack([*lm.outputs, np.eye(n)])
        assert np.allclose(lm.input_map, lm.law @ Gamma)  # Φ_u = Ψ Γ
        # P_i is the true plant's impulse response: y0 = P_0 u for u = impulse
        h = lm.outputs[0][:, 0]
        assert h[0] == 0.0 and h[1] == pytest.approx(1.239)  # b_{0,1} b_{1,0} of (42)-(43)
        # without a filter Φ_u = I - Λ^-1 E P_0, and u(T) (delay 1) is an integrator
        assert lm.input_map[n - 1, n - 1] == 1.0
        assert not np.any(lm.input_map[: n - 1, n - 1])

    def test_bad_input(self):
        lm = lifted_map(paper_design(), PAPER.plant, step_reference(10))
        with pytest.raises(SimulationError, match="shape"):
            lm.step(np.zeros(5), np.zeros((2, 11)))
        with pytest.raises(SimulationError, match="d must be finite"):
            lm.offset(np.zeros((3, 11)))
        with pytest.raises(DesignError, match="filter_on"):
            lifted_map(paper_design(), PAPER.plant, step_reference(10), filter_on="u")
        with pytest.raises(ModelError, match="plant must be a Cascade"):
            lifted_map(paper_design(), PAPER.plant.inner, step_reference(10))
        with pytest.raises(DesignError, match="observed"):
            lifted_map(paper_design(), THREE_PLANT, step_reference(10))
        with pytest.raises(DesignError, match="design must be"):
            lifted_map(PAPER.model, PAPER.plant, step_reference(10))


class TestTimeDirection:
    """Within a batch the loop is LTI in t; its poles explain Solution 1's failure."""

    def test_hand_computed_characteristic(self):
        # First-order inner and outer stages, N = M = 1 (hand-derived): the law's first
        # row is E0 e(t+1) + Y0 Δk y0(t) + Y1 Δk y1(t-1..) and χ = (1-q^-1) A0 A1 - ...;
        # here we rebuild χ from the collapsed law's coefficients independently.
        model = Cascade.of(SubProcess([1, -0.5], [0, 1.0]), SubProcess([1, -0.2], [1.0]))
        d = design_cascade(model, 1, 1, 1.0, 0.0, 1.0)
        Y0 = d.law.outputs[0][0]  # Δk y0(t): lag 0 (p = 1)
        Y1 = d.law.outputs[1][0]  # Δk y1(t-2..t-1): lags 2, 1
        A0, A1 = np.array([1, -0.5]), np.array([1, -0.2])
        base = np.convolve([1, -1], np.convolve(A0, A1))  # (1 - q^-1) A0 A1 (no moves term)
        fb0 = np.convolve([Y0[-1]], [0, 1.0])  # Y0 B0 B1
        fb1 = np.convolve(np.concatenate([[0], Y1[::-1]]), np.convolve(A0, [1.0]))  # Y1 A0 B1
        chi = np.zeros(5)
        chi[:4] += base
        chi[: fb0.size] -= fb0
        chi[: fb1.size] -= fb1
        td = time_direction(d, model)
        assert np.allclose(np.trim_zeros(td.characteristic, "b"), np.trim_zeros(chi, "b"))
        assert np.allclose(
            np.sort_complex(td.poles), np.sort_complex(np.roots(np.trim_zeros(chi, "b")))
        )

    def test_solution1_on_the_paper_is_unstable_in_time(self):
        d = design_baseline(PAPER.model, 5, 2, 1.0, 100.0)
        td = time_direction(d, PAPER.plant)
        # a real pole near 1.206 (computed; the paper only reports the explosion)
        assert not td.stable and td.radius == pytest.approx(1.2064, abs=1e-4)
        assert abs(td.poles[0].imag) < 1e-12
        # while on the exact model the same law is stable in time
        assert time_direction(d, PAPER.model).stable
        # the explosion of batch 1 of the paper's run (2.8e17 with noise) is that pole:
        a = analyze(d, PAPER.plant, PAPER.reference, PAPER.disturbances, batches=1)
        assert 1e16 < a.batch.predicted_sae[0] < 1e18
        assert a.verdict.kind == "diverges in time"

    def test_solution2_on_the_paper_is_stable_in_time(self):
        td = time_direction(paper_design(), PAPER.plant)
        assert td.stable and td.radius == pytest.approx(0.9123, abs=1e-4)


def run(kind, design, plant, T, K, observed=None):
    """A noise-free run with the repeatable disturbances, and the analysis of it."""
    S = len(plant.stages)
    ref = step_reference(T)
    d = repeatable(S, T)
    res = simulate(
        controller(kind, design, ref, S, observed),
        CascadePlant(plant),
        Disturbances(list(d), batches=K),
    )
    a = analyze(design, plant, ref, d, observed=observed, batches=K)
    return res, a


# (label, design, plant, controller, observed, T, K, expected verdict)
VERDICT_CASES = [
    (
        "S2 converges, M<N",
        lambda: design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001),
        TWO_PLANT,
        "integrated",
        None,
        24,
        60,
        "converges",
    ),
    (
        "S1 converges, M<N",
        lambda: design_baseline(TWO_MODEL, 4, 3, 1.0, 0.01),
        TWO_PLANT,
        "baseline",
        None,
        24,
        60,
        "converges",
    ),
    (
        "S2 three stages",
        lambda: design_cascade(THREE_MODEL, 2, 1, 1.0, 0.01, 0.01),
        THREE_PLANT,
        "loops",
        None,
        24,
        60,
        "converges",
    ),
    (
        "S2 design of two on three",
        lambda: design_cascade(THREE_MODEL.observed((0, 2)), 2, 1, 1.0, 0.01, 0.01),
        THREE_PLANT,
        "integrated",
        (0, 2),
        24,
        60,
        "converges",
    ),
    (
        "S2 with filter",
        lambda: paper_design(learning_filter=LearningFilter(1.0, 2)),
        PAPER.plant,
        "integrated",
        None,
        30,
        250,
        "converges",
    ),
    (
        "S1 unstable in time",
        lambda: design_baseline(PAPER.model, 5, 2, 1.0, 100.0),
        PAPER.plant,
        "baseline",
        None,
        100,
        2,
        "diverges in time",
    ),
    (
        "S2 exact model, unstable in time",
        lambda: design_cascade(PAPER.model, 2, 1, 1.0, 0.0, 10.0),
        PAPER.model,
        "integrated",
        None,
        100,
        2,
        "diverges in time",
    ),
    (
        "S2 exact model, slowly diverging",
        lambda: design_cascade(NMP, 3, 1, 1.0, 1.0, 10.0),
        NMP,
        "integrated",
        None,
        30,
        400,
        "diverges across batches",
    ),
]


class TestVerdictAgainstSimulation:
    """The verdict and the SAE limit against long noise-free runs (issue item 4)."""

    @pytest.mark.parametrize(
        ("label", "make", "plant", "kind", "observed", "T", "K", "expected"), VERDICT_CASES
    )
    def test_case(self, label, make, plant, kind, observed, T, K, expected):
        res, a = run(kind, make(), plant, T, K, observed)
        v = a.verdict
        assert v.kind == expected, v.reason
        finite = np.isfinite(res.sae)
        # the exact map predicts every batch of the simulation
        assert relgap(a.batch.predicted_sae[finite], res.sae[finite]) < 1e-8
        if expected == "converges":
            last, before = res.sae[-1], res.sae[-2]
            step = abs(last - before) / last
            assert step < 1e-6, "the run has not settled"
            # Settled to `step` per batch at a rate rho <= 0.92 (these cases), the run is
            # within about step * rho / (1 - rho) <= 12 step of its limit; 20 step allows
            # for the transient (measured: gap <= 1.2 step), 1e-12 for rounding.
            assert v.sae_limit == pytest.approx(last, rel=20 * step + 1e-12)
            assert v.spectral_radius < 1 and a.batch.error_limit is not None
            # the same bound on the error itself (its largest sample is below its SAE)
            tol = (20 * step + 1e-12) * last
            assert np.max(np.abs(a.batch.error_limit - res.error[-1])) <= tol
        elif expected == "diverges across batches":
            assert v.spectral_radius > 1 and v.time_radius < 1
            assert res.diverged_at is None  # no batch explodes within itself
            assert res.sae[-1] > 10 * np.min(res.sae)  # ... but the SAE grows
            assert np.argmin(res.sae) < K // 2
            # its asymptotic rate is the spectral radius (seen as a bound on the last ratio)
            assert res.sae[-1] / res.sae[-2] < v.spectral_radius + 0.05
        else:
            # batch 1 already grows along t like the unstable pole
            assert v.time_radius > 1
            u = np.abs(res.u[0])
            assert np.max(u[T // 2 :]) > v.time_radius ** (T // 4) * np.max(u[: T // 2])

    def test_paper_scenario_diverges_slowly(self):
        """Issue: 300 noise-free batches of the paper diverge slowly from about batch 40."""
        K = 90
        sc = PAPER
        d = np.stack([spec.repeatable(sc.T) for spec in sc.disturbances])
        res = simulate(
            IntegratedController(paper_design(), sc.reference),
            CascadePlant(sc.plant),
            Disturbances(list(d), batches=K),
        )
        a = analyze_scenario(sc, "solution2", batches=K)
        assert relgap(a.batch.predicted_sae, res.sae) < 1e-8
        v = a.verdict
        assert v.kind == "diverges across batches"
        # 1.00124 ± 0.002 in double precision (1.000527 to 40 digits, mpmath): the
        # eigenvalues cannot tell, the norms grow like the long-batch gain's peak
        assert 1.0 < v.spectral_radius < 1.003 and v.spectral_radius_error > 1e-4
        assert v.norm_growth == pytest.approx(a.frequency.peak, abs=0.002)
        assert 25 < int(np.argmin(res.sae)) < 50
        # the growing wave has period ~4.6 samples: the long-batch gain peaks there
        assert a.frequency.peak > 1 and a.frequency.peak_frequency == pytest.approx(1.36, abs=0.02)
        assert 40 < a.batch.predicted_sae[-1] - np.min(a.batch.predicted_sae)
        # unlearned: e(1), which the model (delay 2) never reads, and the horizon's blind
        # spots at the start (roots of the first row of E inside the unit disc)
        assert 1 in a.batch.unlearned and max(a.batch.unlearned) < 10
        assert a.batch.invisible_inputs == (sc.T,)  # u(T) acts beyond T (plant delay 1)
        assert np.allclose(a.batch.invisible_eigenvalues, [1.0])


class TestBatchFigures:
    def test_far_from_normal(self):
        # spectral radius 0.95, yet the error grows a million-fold before it decays
        a = analyze(design_cascade(ONE_MODEL, 3, 2, 1.0, 0.1, 0.1), TWO_PLANT,
                    step_reference(24), repeatable(2, 24), batches=200)  # fmt: skip
        assert a.verdict.kind == "converges" and a.verdict.spectral_radius < 0.96
        assert a.batch.transient_growth > 1e6 and 50 < a.batch.peak_batch < 150
        assert "max ||Φ^k||" in a.verdict.reason

    def test_invisible_inputs_drift(self):
        # u(T-1), u(T) act beyond T (plant delay 2): at the limit they ramp by a constant
        # amount every batch while the error has settled
        res, a = run("integrated", design_cascade(ONE_MODEL, 3, 2, 1.0, 1.0, 0.01), TWO_PLANT,
                     24, 350)  # fmt: skip
        assert a.verdict.kind == "converges" and a.batch.invisible_inputs == (23, 24)
        inc = res.u[-1, 23:] - res.u[-2, 23:]
        assert a.batch.input_drift == pytest.approx(np.max(np.abs(inc)), rel=1e-6)
        assert a.verdict.sae_limit == pytest.approx(res.sae[-1], rel=1e-6)

    def test_norms_are_those_of_the_powers(self):
        # Dense check on a small case: ||Φ^k|| on the learning part equals the norm of
        # the k-th power restricted to the visible rows/columns (no unlearned directions).
        design = design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001)
        ref = step_reference(16)
        a = analyze(design, TWO_PLANT, ref, batches=6)
        lm = lifted_map(design, TWO_PLANT, ref)
        assert a.batch.unlearned == ()
        n = 17
        Phi = lm.matrix()
        tail = list(a.batch.invisible_inputs)
        Gam = np.vstack([*lm.outputs, np.eye(n)])
        W = ~np.any(Gam[:, tail] != 0, axis=1)
        Pk = np.eye(Phi.shape[0])
        for k in range(6):
            Pk = Pk @ Phi
            assert a.batch.norms[k] == pytest.approx(np.linalg.norm(Pk[np.ix_(W, W)], 2), rel=1e-9)
        assert a.batch.transient_growth == pytest.approx(np.max(a.batch.norms))
        assert a.batch.norm == a.batch.norms[0]

    def test_eigenvalues_are_those_of_the_input_map(self):
        design = design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001)
        ref = step_reference(16)
        a = analyze(design, TWO_PLANT, ref, batches=2)
        lm = lifted_map(design, TWO_PLANT, ref)
        assert a.batch.invisible_inputs == (15, 16)  # delay 2: u(T-1), u(T) act beyond T
        head = lm.input_map[:15, :15]
        assert not np.any(lm.input_map[:15, 15:])  # they never feed back
        ev = np.linalg.eigvals(head)
        learned = ev[np.abs(ev - 1) > 1e-8]
        assert ev.size - learned.size == len(a.batch.unlearned)
        assert a.batch.spectral_radius == pytest.approx(np.max(np.abs(learned)), rel=1e-8)

    def test_exact_triangular_case(self):
        # N = 2, M = 1 on the exact paper model: the law reads one sample of the horizon,
        # the error map is lower-triangular Toeplitz (a single, defective eigenvalue)
        d = design_cascade(PAPER.model, 2, 1, 1.0, 1.0, 1.0)
        a = analyze(d, PAPER.model, step_reference(30), batches=3)
        assert a.batch.spectral_radius_error == 0.0
        assert np.allclose(a.batch.eigenvalues, a.batch.eigenvalues[0])

    def test_nmp_zero_is_unlearned(self):
        # Solution 1 on the exact non-minimum-phase model: the input shape 2^t that the
        # zero at 2 blocks is never learned; the rest converges and the run settles there
        d = design_baseline(NMP, 4, 2, 1.0, 1.0)
        a = analyze(d, NMP, step_reference(30), batches=3)
        assert a.verdict.kind == "converges" and len(a.batch.unlearned) == 1

    def test_learning_gain_matches_the_lifted_map_inside_a_long_batch(self):
        # Away from the ends, Φ_u is Toeplitz with symbol G: a slowly modulated sinusoid
        # u(t) = w(t) cos(ωt) comes back as w(t) |G| cos(ωt + arg G).
        design = paper_design()
        T, omega = 600, 0.9
        lm = lifted_map(design, PAPER.plant, np.ones(T + 1))
        t = np.arange(T + 1)
        window = np.exp(-(((t - 300) / 80.0) ** 2))
        out = lm.input_map @ (window * np.cos(omega * t))
        G = learning_gain(design, PAPER.plant, points=4097)
        g = G.response[np.argmin(np.abs(G.omega - omega))]
        pred = window * np.abs(g) * np.cos(omega * t + np.angle(g))
        mid = slice(240, 360)
        assert np.max(np.abs(out[mid] - pred[mid])) < 0.02


class TestPeakOnlyNorms:
    """``_powers_norms(..., peak_only=True)``: what the tuning maps read, exactly."""

    @staticmethod
    def sandwich():
        # the paper's Solution 2 with T = 60: norms that grow, then decay (R1, A, R2 as
        # _batch hands them to _powers_norms)
        from cascade_ilc.analysis._batch import _sandwich, _tail
        from cascade_ilc.analysis._lifted import _build, _prepare

        law, plant, _ = _prepare(paper_design(), PAPER.plant, step_reference(60), None)
        b = _build(law, plant, 60, "record")
        start = _tail(b)
        R1, R2, _ = _sandwich(b, start, 0)
        return R1, b.phi_u[:start, :start], R2

    @pytest.mark.parametrize("K", [1, 2, 7, 40])
    def test_the_largest_first_and_last_are_those_of_every_norm(self, K):
        R1, A, R2 = self.sandwich()
        full = _spectra._powers_norms(R1, A, R2, K)
        peak = _spectra._powers_norms(R1, A, R2, K, peak_only=True)
        q = max(1, K // 4)
        computed = ~np.isnan(peak)
        # the entries computed are the full sequence's to the bit (the same SVD), the
        # largest is among them, and so are k = 1, K - q and K (norm, norm_growth)
        np.testing.assert_array_equal(peak[computed], full[computed])
        assert np.nanmax(peak) == np.max(full)
        assert np.nanargmax(peak) == np.argmax(full)
        assert computed[0] and computed[-1] and (K <= q or computed[K - 1 - q])
        if K == 40:  # the bound leaves some out (else the option would save nothing)
            assert not computed.all()
        # a batch is left out only when its norm is below the largest before it
        for k in np.flatnonzero(~computed):
            assert full[k] < np.max(full[:k])

    def test_tuning_map_figures_are_those_of_the_full_analysis(self):
        # the tuning map analyses with beyond=False (peak only): the same transient
        # growth and peak as the analysis with every norm
        ref = step_reference(60)
        tm = tuning_map(PAPER.model, PAPER.plant, ref, weights=PAPER.design,
                        x=("N", [5]), y=("M", [2]), batches=12)  # fmt: skip
        a = analyze(paper_design(), PAPER.plant, ref, batches=12)
        assert tm.transient_growth[0, 0] == a.batch.transient_growth
        assert tm.spectral_radius[0, 0] == a.batch.spectral_radius


class TestFilterInTheAnalysis:
    """Filtering only some of the stored signals can be much worse (issue item 6)."""

    def test_partial_filtering_is_worse(self):
        design = paper_design(learning_filter=LearningFilter(0.3, 2))
        out = {
            on: analyze(
                design,
                PAPER.plant,
                PAPER.reference,
                PAPER.disturbances,
                batches=20,
                filter_on=on,
                transient=False,
            ).verdict
            for on in FILTER_PLACEMENTS
        }
        assert out["record"].kind == "converges" and out["record"].spectral_radius < 0.6
        for on in ("input", "outputs"):
            assert out[on].kind == "diverges across batches", on
        # the error alone: nothing above the cut-off is damped, the radius is 1 (marginal)
        assert out["error"].kind != "converges"
        assert abs(out["error"].spectral_radius - 1) < 1e-5
        assert out["input"].spectral_radius > 1.05
        assert out["outputs"].spectral_radius > 1.3
        assert out["input"].learning_gain_peak > 1.4 > out["record"].learning_gain_peak

    def test_filter_gain_multiplies_the_learning_gain(self):
        q = LearningFilter(0.8, 2)
        plain = learning_gain(paper_design(), PAPER.plant, points=257)
        filt = learning_gain(paper_design(learning_filter=q), PAPER.plant, points=257)
        assert np.allclose(filt.response, q.gain(plain.omega) * plain.response)

    def test_filter_makes_the_paper_converge(self):
        a = analyze(
            paper_design(learning_filter=LearningFilter(1.0, 2)),
            PAPER.plant,
            PAPER.reference,
            PAPER.disturbances,
            batches=20,
            transient=False,
        )
        assert a.verdict.kind == "converges"
        assert a.batch.invisible_inputs == ()  # the filter mixes u(T) back in


class TestRobustness:
    def test_uncertainty_set(self):
        vertices = uncertainty_set(TWO_MODEL, 0.1)
        m = 4  # a_{0,1}, b_{0,1}, a_{1,1}, b_{1,0}
        assert len(vertices) == 2**m + 1 and vertices[0] is TWO_MODEL
        assert vertices[1].stages[0].A[1] == pytest.approx(-0.7 * 0.9)
        mc = uncertainty_set(PAPER.plant, 0.2, samples=5, seed=3)
        again = uncertainty_set(PAPER.plant, 0.2, samples=5, seed=3)
        assert len(mc) == 6
        for a, b in zip(mc, again, strict=True):
            assert all(np.array_equal(x.B, y.B) for x, y in zip(a.stages, b.stages, strict=True))
        for plant in mc:  # zeros stay zero: delays and strict properness are kept
            assert plant.stages[0].B[0] == 0.0
            assert np.all(np.abs(plant.stages[0].A[1:] / PAPER.plant.stages[0].A[1:] - 1) <= 0.2)
        with pytest.raises(DesignError, match="p must be"):
            uncertainty_set(TWO_MODEL, -1)
        with pytest.raises(DesignError, match="samples"):
            uncertainty_set(THREE_PLANT.observed((0, 2)), 0.1, samples=0)

    def test_worst_case_is_the_max_over_plants(self):
        design = design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001)
        ref = step_reference(20)
        plants = uncertainty_set(TWO_MODEL, 0.15, samples=4, seed=1)
        rob = robustness(design, plants, ref, batches=5)
        each = [verdict(design, p, ref, batches=5) for p in plants]
        for name in ("spectral_radius", "transient_growth", "time_radius", "norm"):
            vals = [getattr(v, name) for v in each]
            assert rob.worst[name] == pytest.approx(max(vals))
            assert rob.worst_plant[name] == int(np.argmax(vals))
        assert rob.converges == all(v.kind == "converges" for v in each)
        assert rob.to_dict()["plants"] == len(plants)

    def test_plants_of_equal_coefficients_are_analysed_once(self, monkeypatch):
        real, seen = _robustness._analyze, []

        def counted(law, plant, *args, **kwargs):
            seen.append(plant)
            return real(law, plant, *args, **kwargs)

        monkeypatch.setattr(_robustness, "_analyze", counted)
        design = design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001)
        ref = step_reference(20)
        # p = 0: every draw is the centre, with its own arrays (only the coefficients agree)
        same = uncertainty_set(TWO_MODEL, 0.0, samples=3, seed=1)
        other = uncertainty_set(TWO_MODEL, 0.15, samples=1, seed=1)[1]
        plants = [*same, other, same[0]]
        rob = robustness(design, plants, ref, batches=5)
        assert len(seen) == 2  # the centre and the perturbed plant
        assert same[1] is not same[0] and same[1].stages[0].A is not same[0].stages[0].A
        monkeypatch.setattr(_robustness, "_analyze", real)
        for v, p in zip(rob.verdicts, plants, strict=True):  # as each on its own
            alone = verdict(design, p, ref, batches=5)
            assert v.kind == alone.kind and v.spectral_radius == alone.spectral_radius
        # plants 0-3 and 5 are the centre (uncertainty_set: the centre and 3 draws at
        # p = 0); the worst is the one perturbed plant, index 4
        assert rob.worst_plant["spectral_radius"] == 4

    def test_largest_perturbation_brackets_the_boundary(self):
        design = design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001)
        ref = step_reference(16)
        p = largest_perturbation(design, TWO_MODEL, ref, samples=6, seed=2, p_max=2.0, tol=0.01)
        assert 0 < p < 2.0
        inside = robustness(
            design,
            uncertainty_set(TWO_MODEL, p, samples=6, seed=2),
            ref,
            batches=1,
            transient=False,
        )
        outside = robustness(
            design,
            uncertainty_set(TWO_MODEL, p + 0.01, samples=6, seed=2),
            ref,
            batches=1,
            transient=False,
        )
        assert inside.converges and not outside.converges


class TestChooseFilter:
    def test_choice_converges_with_the_smallest_worst_sae(self):
        T = 40
        ref = step_reference(T)
        # (the plant's pole at 0.996 leaves the unit circle beyond 0.4 % on a_{0,1})
        plants = list(uncertainty_set(PAPER.plant, 0.01, samples=2, seed=0))
        cutoffs = [0.3, 0.6, 1.0, 1.5, 2.5]
        choice = choose_filter(paper_design(), plants, ref, cutoffs=cutoffs)
        assert choice.learning_filter is not None
        for p in plants:
            v = verdict(choice.design, p, ref, batches=2)
            assert v.kind == "converges"
        worst = max(verdict(choice.design, p, ref, batches=2).sae_limit for p in plants)
        assert worst <= np.min(choice.sae_limit[np.isfinite(choice.sae_limit)]) + 1e-9
        assert not np.isfinite(choice.sae_limit[-1])  # 2.5 rad/sample diverges
        with pytest.raises(DesignError, match="Solution 2"):
            choose_filter(design_baseline(PAPER.model, 5, 2), plants, ref)


class TestTuningMap:
    def test_grid(self):
        ref = step_reference(20)
        w = Weights(4, 2, 1.0, 0.1, 0.01)
        tm = tuning_map(
            TWO_MODEL,
            TWO_PLANT,
            ref,
            weights=w,
            x=("beta", [0.1, 1.0]),
            y=("gamma", [0.01, 0.1, 10.0]),
            batches=3,
        )
        assert tm.verdict.shape == (3, 2)
        for i, g in enumerate([0.01, 0.1, 10.0]):
            for j, b in enumerate([0.1, 1.0]):
                v = verdict(design_cascade(TWO_MODEL, 4, 2, 1.0, b, g), TWO_PLANT, ref, batches=3)
                assert tm.verdict[i, j] == v.kind
                assert tm.spectral_radius[i, j] == pytest.approx(v.spectral_radius)

    def test_invalid_points_and_cutoff(self):
        ref = step_reference(20)
        w = Weights(4, 2, 1.0, 0.1, 0.01)
        tm = tuning_map(
            TWO_MODEL,
            TWO_PLANT,
            ref,
            weights=w,
            x=("N", [2, 3]),
            y=("M", [1, 3]),
            solution="solution1",
            batches=2,
        )
        assert tm.verdict[1, 0] == "invalid" and np.isnan(tm.spectral_radius[1, 0])  # M > N
        assert tm.verdict[0, 0] in VERDICTS
        tc = tuning_map(
            PAPER.model,
            PAPER.plant,
            step_reference(30),
            weights=PAPER.design,
            x=("cutoff", [0.5, 2.5]),
            y=("gamma", [100.0]),
            batches=2,
        )
        assert tc.verdict[0, 0] == "converges" and tc.verdict[0, 1] != "converges"
        assert set(tc.to_dict()) >= {"verdict", "sae_limit", "transient_growth"}
        with pytest.raises(DesignError, match="different"):
            tuning_map(TWO_MODEL, TWO_PLANT, ref, weights=w, x=("N", [2]), y=("N", [3]))
        with pytest.raises(DesignError, match="Solution 2"):
            tuning_map(
                TWO_MODEL,
                TWO_PLANT,
                ref,
                weights=w,
                x=("cutoff", [1]),
                y=("N", [3]),
                solution="solution1",
            )


class TestReport:
    def test_to_dict_is_json(self):
        import json

        a = analyze_scenario(PAPER, "solution1", batches=3)
        text = json.dumps(a.to_dict(), allow_nan=False)
        assert "diverges in time" in text

    def test_disturbance_specs_and_arrays_agree(self):
        d = np.stack([s.repeatable(PAPER.T) for s in PAPER.disturbances])
        a = analyze(paper_design(), PAPER.plant, PAPER.reference, d, batches=3, transient=False)
        b = analyze(
            paper_design(),
            PAPER.plant,
            PAPER.reference,
            PAPER.disturbances,
            batches=3,
            transient=False,
        )
        assert np.array_equal(a.batch.predicted_sae, b.batch.predicted_sae)
        with pytest.raises(SimulationError, match="disturbances"):
            analyze(paper_design(), PAPER.plant, PAPER.reference, np.zeros((2, 5)))
        with pytest.raises(DesignError, match="batches"):
            analyze(paper_design(), PAPER.plant, PAPER.reference, batches=0)


@functools.cache
def test_every_returned_type_is_exported():
    # issue 17: a type a public function returns can be named by the user. Every public
    # function of every public module: each capitalised name in its return annotation (read
    # as a string: `from __future__ import annotations`) is in the `__all__` of a public
    # module (its own, or another's); for a function of cascade_ilc.__all__ in
    # cascade_ilc.__all__ itself, the same object.
    modules = [cascade_ilc] + [
        importlib.import_module(m.name)
        for m in pkgutil.walk_packages(cascade_ilc.__path__, "cascade_ilc.")
        if not any(part.startswith("_") for part in m.name.split(".")[1:])
        and m.name != "cascade_ilc.dashboard.app"  # the panel app: no __all__
    ]
    exported = {name: mod for mod in modules for name in getattr(mod, "__all__", ())}
    foreign = {"Any", "Path", "Figure", "SubFigure", "Axes", "None"}  # not the library's
    checked = 0
    for mod in modules:
        for name in mod.__all__:
            obj = getattr(mod, name)
            if not inspect.isfunction(obj):
                continue
            returned = inspect.signature(obj).return_annotation
            for t in set(re.findall(r"\b[A-Z]\w*", str(returned))) - foreign:
                checked += 1
                assert t in exported, (mod.__name__, name, returned)
                if name in cascade_ilc.__all__ and getattr(cascade_ilc, name) is obj:
                    assert t in cascade_ilc.__all__, (name, returned)
    assert checked > 40  # the loop saw the library (every function returning one of its types)
    assert cascade_ilc.Robustness is analysis.Robustness  # the same object, not a copy


def test_sae_of_limit_is_metric():
    a = analyze(
        design_cascade(TWO_MODEL, 4, 3, 1.0, 0.1, 0.001), TWO_PLANT, step_reference(20), batches=2
    )
    assert a.batch.sae_limit == pytest.approx(float(sae(a.batch.error_limit)))


def test_filter_is_a_design_option():
    base = paper_design()
    d = replace(base, learning_filter=LearningFilter(1.0))
    assert d.learning_filter == LearningFilter(1.0) and base.learning_filter is None
    assert d.law is base.law  # the law is unchanged; only what it learns from is filtered
    with pytest.raises(DesignError, match="learning_filter must be a LearningFilter"):
        replace(base, learning_filter=1.0)


class TestSlowlyLearnedDirections:
    def test_limit_of_nearly_unlearned_directions(self):
        # Exact model, beta = 0, N = 10: the learning operator has two singular values below
        # UNLEARNED_TOL at sample 1, yet they are learned (slowly, rho = 0.99982). The limit is
        # where 2**30 batches lead (repeated squaring), not a projection: here 0, which a run of
        # 200000 batches approaches (SAE 2e3 at batch 1e4, 2.4e-7 at batch 2e5; acceptance
        # review of issue 4).
        from cascade_ilc.controllers import IntegratedController
        from cascade_ilc.simulation import simulate

        T = 100
        ref = np.where(np.arange(T + 1) < 50, 1.0, 2.0)
        plant = Cascade.of(
            SubProcess([1, -1.2, 0.4], [0, 0.5, 0.3]), SubProcess([1, -0.7], [0.8, 0.1])
        )
        specs = (SignalSpec(sinusoids=((0.1, 0.07, 0.3),)), SignalSpec(offset=0.05))
        design = design_cascade(plant, N=10, M=2, alpha=1, beta=0, gamma=0.1)
        a = analyze(design, plant, ref, specs, transient=False)
        assert a.verdict.kind == "converges"
        assert a.batch.unlearned  # the nearly unlearned directions are still reported
        assert a.verdict.sae_limit < 1e-6
        dist = Disturbances([s.repeatable(T) for s in specs], batches=200_000)
        sim = simulate(IntegratedController(design, ref), plant, dist, keep="sae")
        assert sim.sae[-1] < 1e-4 < sim.sae[10_000]


def test_lfilter_equals_scipy():
    # the analysis's own filter against scipy.signal.lfilter (what it replaces)
    import scipy.signal

    from cascade_ilc.analysis._terms import _lfilter

    rng = np.random.default_rng(1)
    for b, a in (([1.0], [1, -1.5, 0.7]), ([0, 0.5, 0.2], [2.0, -1.5, 0.7, 0.1]), ([1, 2], [1.0])):
        x = rng.normal(size=(40, 3))
        np.testing.assert_allclose(
            _lfilter(b, a, x), scipy.signal.lfilter(b, a, x, axis=0), rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(_lfilter(b, a, x[:, 0]), scipy.signal.lfilter(b, a, x[:, 0]))


class TestNumericalFailures:
    """One grid point or plant that fails numerically never takes down the rest."""

    def test_svd_falls_back_to_gesvd(self, monkeypatch):
        B = np.random.default_rng(0).standard_normal((6, 6))
        expected = np.linalg.svd(B)[1]

        def broken(*args, **kwargs):
            raise np.linalg.LinAlgError("SVD did not converge")

        monkeypatch.setattr(np.linalg, "svd", broken)
        # scipy's gesvd gives the same singular values (to rounding)
        np.testing.assert_allclose(_spectra._svd(B)[1], expected, rtol=1e-12)

    def test_tuning_map_marks_the_failed_point(self, monkeypatch):
        real = _tuning_map._analyze
        seen = []

        def fails_at_n11_m1(law, *args, **kwargs):
            if law.N == 11 and not seen:  # the first N = 11 point is M = 1 (rows first)
                seen.append(law)
                raise np.linalg.LinAlgError("SVD did not converge")
            return real(law, *args, **kwargs)

        monkeypatch.setattr(_tuning_map, "_analyze", fails_at_n11_m1)
        tm = tuning_map(
            PAPER.model, PAPER.plant, PAPER.reference[:41],
            weights=PAPER.design, x=("N", [5, 11]), y=("M", [1, 2]), batches=5,
        )  # fmt: skip
        # the failing point is marked, its neighbours analysed as usual
        assert tm.verdict[0, 1] == "failed"
        assert tm.failures == ((1.0, 11.0, "LinAlgError: SVD did not converge"),)
        assert all(k in VERDICTS for k in (tm.verdict[0, 0], tm.verdict[1, 0], tm.verdict[1, 1]))
        assert np.isnan(tm.spectral_radius[0, 1])

    def test_robustness_marks_the_failed_plant(self, monkeypatch):
        real = _robustness._analyze
        plants = uncertainty_set(TWO_MODEL, 0.05, samples=2, seed=1)

        def fails_on_second(law, plant, *args, **kwargs):
            if plant is plants[1]:
                raise NumericalError("eigenvalues did not converge")
            return real(law, plant, *args, **kwargs)

        monkeypatch.setattr(_robustness, "_analyze", fails_on_second)
        design = design_cascade(TWO_MODEL, 4, 2, 1.0, 1.0, 0.5)
        rob = robustness(design, plants, step_reference(20), batches=3)
        assert [v.kind for v in rob.verdicts][1] == "failed"
        assert not rob.converges  # a failed plant is not known to converge
        assert rob.to_dict()["failed"] == [1]
