"""Tests of cascade_ilc.long_run: verdicts over all batches, checked by long simulations.

Every verdict is checked against the compiled engine (:func:`~cascade_ilc.simulation.simulate`)
run noise-free
for as many batches as the verdict speaks of, never against the analysis itself.
"""

import math
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from cascade_ilc.analysis import analyze
from cascade_ilc.controllers import BaselineController, IntegratedController
from cascade_ilc.design import BaselineDesign, design_baseline, design_cascade
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.long_run import SETTLED, SETTLED_FLOOR, long_run
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import Disturbances, simulate

PAPER = paper_scenario()
# tests/test_analysis.py's three-stage process and its mismatched design model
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


def paper_exact(T, N, M, gamma):
    """The paper's plant (42)-(43) as its own design model, alpha = 1, beta = 10."""
    return (
        design_cascade(PAPER.plant, N, M, 1.0, 10.0, gamma),
        PAPER.plant,
        PAPER.reference[: T + 1],
    )


def step(T):
    return np.where(np.arange(T + 1) < (T + 1) // 2, 1.0, 2.0)


# name: (design, plant, reference, batches simulated). Measured figures in the comments
# (growth rate per batch, and the batch the verdict names); docs/analysis.md has the table.
CASES = {
    # rate 1 + 5.0e-5 (gamma found by bisection on the rate): SAE twice its best at 6251
    "rate 1+5e-5": (*paper_exact(40, 3, 3, 74.3186), 10_000),
    # rate 1 + 9.4e-5, the paper's gamma 100: the "exact model, N = M = 3" edge
    "exact N=M=3 T=40": (*paper_exact(40, 3, 3, 100.0), 10_000),
    # rate 1.00029: best batch 6694, twice the best at 7120
    "exact N=M=3 T=60": (*paper_exact(60, 3, 3, 100.0), 10_000),
    # the paper's mismatched model, T = 40: rate 1.00024 after a long plateau
    "paper T=40": (design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0), PAPER.plant,
                   PAPER.reference[:41], 12_000),
    # S = 3, mismatched: rate 1 + 3.8e-6
    "three stages": (design_cascade(THREE_MODEL, 4, 2, 1.0, [[5.0], [5.0]], 10.0), THREE_PLANT,
                     step(40), 5_000),
    # Solution 1 on its own model: stable within the batch, rate 1.00052 across batches
    "baseline exact": (design_baseline(PAPER.plant, 5, 2, 1.0, 100.0), PAPER.plant,
                       PAPER.reference[:41], 8_000),
    # the paper's design with a learning filter at 1.47 rad/sample: rate 0.980
    "paper T=40 filter": (replace(design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0),
                                  learning_filter=LearningFilter(1.47, 2)),
                          PAPER.plant, PAPER.reference[:41], 2_000),
    # S = 3 with a learning filter: rate 0.917
    "three stages filter": (replace(design_cascade(THREE_MODEL, 4, 2, 1.0, [[5.0], [5.0]], 10.0),
                                    learning_filter=LearningFilter(1.0, 2)),
                            THREE_PLANT, step(40), 1_000),
    # exact model, N = 10: rate 0.99961, settles after ~3.7e4 batches
    "exact N=10 T=40": (*paper_exact(40, 10, 2, 100.0), 45_000),
    # far from normal: max ||Φ^k|| = 32.6 at batch ~7265, long after any window
    "exact N=6 T=30": (*paper_exact(30, 6, 2, 100.0), 50_000),
    # S = 3, exact: rate 1 - 6.3e-5, max ||Φ^k|| = 119 at batch ~12353, settles near 1e5
    "three stages exact": (design_cascade(THREE_PLANT, 4, 2, 1.0, [[5.0], [5.0]], 10.0),
                           THREE_PLANT, step(20), 110_000),
}  # fmt: skip


def simulated(design, plant, ref, K):
    """Noise-free SAE of batches 1..K (no disturbance at all)."""
    T = ref.size - 1
    S = len(plant.stages)
    d = Disturbances([np.zeros(T + 1)] * S, batches=K)
    if isinstance(design, BaselineDesign):
        ctrl = BaselineController(design, ref, stages=S)
    else:
        ctrl = IntegratedController(design, ref)
    return np.asarray(simulate(ctrl, plant, d, keep="sae").sae)


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    design, plant, ref, K = CASES[request.param]
    v = analyze(design, plant, ref, batches=50).verdict
    return request.param, v, simulated(design, plant, ref, K)


def test_verdict_holds_over_the_long_run(case):
    name, v, s = case
    K = s.size
    assert v.kind in ("converges", "diverges across batches"), (name, v.reason)
    assert v.growth_rate_low <= v.growth_rate <= v.growth_rate_high
    finite = s[np.isfinite(s)]
    best = float(np.min(finite))
    if v.kind == "diverges across batches" or v.horizon_batch < K // 2:
        # the best batch over all batches, as the simulation finds it (both are sums of
        # powers of a far-from-normal map, by two different routes: 1e-3 apart at most)
        assert v.best_sae == pytest.approx(best, rel=1e-3, abs=1e-4 * s[0]), name
    if v.kind == "diverges across batches":
        # the first batch after the best whose SAE exceeds twice the best
        after = np.flatnonzero((s > 2.0 * best) & (np.arange(1, K + 1) > np.argmin(s) + 1))
        assert after.size, f"{name}: no blow-up within {K} simulated batches"
        assert v.horizon_batch == pytest.approx(after[0] + 1, rel=1e-3, abs=2), name
    else:
        limit = v.sae_limit
        tol = max(SETTLED * limit, SETTLED_FLOOR * s[0])
        outside = np.flatnonzero(np.abs(s - limit) > tol)
        assert outside.size == 0 or outside[-1] + 1 < K, f"{name}: not settled in {K}"
        first_inside = outside[-1] + 2 if outside.size else 1
        # rounding noise of the simulation near a zero limit moves it by a few batches
        assert v.horizon_batch == pytest.approx(first_inside, rel=1e-3, abs=3), name


def test_near_one_rates_are_decided():
    """Rates within 1e-4 of 1 are separated from 1 with bounds that exclude it."""
    for name in ("rate 1+5e-5", "three stages", "three stages exact"):
        design, plant, ref, _ = CASES[name]
        v = analyze(design, plant, ref, batches=10, transient=False).verdict
        assert abs(v.growth_rate - 1.0) < 1e-4, name
        assert v.growth_rate_high < 1.0 or v.growth_rate_low > 1.0, name


class TestLongRunDirect:
    def test_diagonal_map(self):
        """A = diag(0.5, 0.9): rate 0.9 exactly, proven; u_k = A u_{k-1} + f by hand."""
        A = np.diag([0.5, 0.9])
        f = np.array([1.0, 1.0])
        u1 = f.copy()
        g = np.array([0.0, 2.0, 10.0])  # t = 0 is not counted in the SAE
        P0 = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        # limit u* = (I - A)^-1 f = (2, 10): error (0, 0, 0), SAE limit 0
        lr = long_run(
            A, f, u1, g, P0, np.eye(2), np.eye(2), None, np.array([10.0]), np.array([1.0]), 0.0
        )
        assert lr.decided == "converges" and lr.proven
        assert lr.rate == pytest.approx(0.9, rel=1e-9)
        assert lr.rate_low <= 0.9 <= lr.rate_high
        # the first batch within the floor, by iterating the map itself
        u, k = u1.copy(), 1
        while (
            abs(np.sum(np.abs(g[1:] - P0[1:] @ u))) > SETTLED_FLOOR * 10.0
        ):  # SAE(1) = |2 - 1| + |10 - 1|
            u, k = A @ u + f, k + 1
        assert lr.horizon_batch == k
        assert lr.worst_transient == 1.0  # ||A^k|| <= 1, at k = 1 (the window)

    def test_jordan_block_transient(self):
        """A = [[0.99, 1], [0, 0.99]]: ||A^k|| ~ k 0.99^(k-1) peaks near k = 100 (late)."""
        A = np.array([[0.99, 1.0], [0.0, 0.99]])
        norms = [np.linalg.norm(np.linalg.matrix_power(A, k - 1), 2) for k in range(1, 11)]
        z = np.zeros(2)
        lr = long_run(A, z, z, np.zeros(3), np.zeros((3, 2)), np.eye(2), np.eye(2), None,
                      np.zeros(10), np.array(norms), 0.0)  # fmt: skip
        exact = [np.linalg.norm(np.linalg.matrix_power(A, k - 1), 2) for k in range(1, 400)]
        assert lr.worst_transient == pytest.approx(max(exact), rel=1e-3)
        assert abs(lr.worst_transient_batch - (int(np.argmax(exact)) + 1)) <= 3
        assert lr.decided == "converges" and lr.rate == pytest.approx(0.99, abs=1e-6)

    def test_unit_rate_is_marginal(self):
        """A rotation: rate exactly 1, and 1 stays inside the bounds."""
        c, s_ = math.cos(0.3), math.sin(0.3)
        A = np.array([[c, -s_], [s_, c]])
        z = np.zeros(2)
        lr = long_run(A, z, z, np.zeros(3), np.zeros((3, 2)), np.eye(2), np.eye(2), None,
                      np.zeros(4), np.ones(4), None)  # fmt: skip
        assert lr.decided == "marginal"
        assert lr.rate_low <= 1.0 <= lr.rate_high
        assert lr.rate_high - lr.rate_low < 1e-12

    def test_decision_only_matches_the_full_run(self):
        """``beyond=False`` (tuning maps, bisections): the same decision, figures of the window."""
        for name in ("rate 1+5e-5", "three stages"):
            design, plant, ref, _ = CASES[name]
            full = analyze(design, plant, ref, batches=10).batch
            quick = analyze_fast(design, plant, ref)
            assert quick.long_run.decided == full.long_run.decided, name
            assert quick.spectral_radius == full.spectral_radius, name  # the same eigenvalues
            assert quick.long_run.horizon_batch is None  # not searched
            # the best SAE of the window (batches 1..10), the full run's is over all batches
            assert quick.long_run.best_sae == pytest.approx(np.min(full.predicted_sae), rel=0)

    @pytest.mark.parametrize("dd", [False, True])
    def test_unlearned_projection_by_rank_p_corrections(self, dd):
        """``||P X P||_F`` and ``tr(P X P)``, ``P = I - Z Z'``, against the dense products."""
        from cascade_ilc.long_run import _Chain

        rng = np.random.default_rng(3)
        X = rng.standard_normal((7, 7))
        Z = np.linalg.qr(rng.standard_normal((7, 2)))[0]  # orthonormal, as long_run is given
        P = np.eye(7) - Z @ Z.T
        chain = _Chain(X, dd=dd)
        nrm, nrm_up, tr, tr_err = chain.learned(0, Z)
        dense = P @ chain.X[0] @ P  # the chain keeps X scaled by 2^-e: compare like for like
        assert nrm == pytest.approx(np.linalg.norm(dense), rel=1e-13)
        assert nrm <= nrm_up <= nrm * (1.0 + 1e-12)  # the bound adds rounding only
        assert tr == pytest.approx(np.trace(dense), rel=1e-12, abs=0)
        assert abs(tr - np.trace(dense)) <= tr_err + 1e-14  # 1e-14: the dense products' own
        assert tr_err < 1e-13


class TestDoubleDouble:
    """The double-double product (cascade_ilc._double_double) and the chain built on it."""

    @staticmethod
    def exact_square(H, L):
        X = [[Fraction(H[i, j]) + Fraction(L[i, j]) for j in range(len(H))] for i in range(len(H))]
        n = len(H)
        return [[sum(X[i][k] * X[k][j] for k in range(n)) for j in range(n)] for i in range(n)]

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_product_within_its_bound(self, seed):
        """Against exact rational arithmetic: within ``gamma(n) |H| |H|``, entry by entry."""
        from cascade_ilc._double_double import U, gamma, matmul

        rng = np.random.default_rng(seed)
        n = 8
        # entries over 8 decades and of both signs (cancellation), low parts |L| <= u |H|
        H = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-4, 4, (n, n))
        L = H * rng.uniform(-1.0, 1.0, (n, n)) * U
        Ch, Cl = matmul((H, L), (H, L))
        exact = self.exact_square(H, L)
        S = np.abs(H) @ np.abs(H)
        g = gamma(n)
        assert g < 100 * n * n * U * U  # not vacuous: about n² u² = 7.8e-31, not n u
        dd_err = np.array([[abs(Fraction(Ch[i, j]) + Fraction(Cl[i, j]) - exact[i][j])
                            for j in range(n)] for i in range(n)], dtype=float)  # fmt: skip
        assert np.all(dd_err <= g * S)
        assert np.all(np.abs(Cl) <= U * np.abs(Ch))  # renormalized
        # the bound can fail: the double product alone (Ch without Cl) is outside it
        hi_err = np.array([[abs(Fraction(Ch[i, j]) - exact[i][j]) for j in range(n)]
                           for i in range(n)], dtype=float)  # fmt: skip
        assert np.any(hi_err > g * S)

    def test_hand_checked_product(self):
        """``(1 + 2^-60)² = 1 + 2^-59 + 2^-120``: hi 1, lo 2^-59 (2^-120 within the bound)."""
        from cascade_ilc._double_double import gamma, matmul

        Ch, Cl = matmul((np.ones((1, 1)), np.full((1, 1), 2.0**-60)), (np.ones((1, 1)),
                        np.full((1, 1), 2.0**-60)))  # fmt: skip
        assert Ch[0, 0] == 1.0 and Cl[0, 0] == 2.0**-59
        # 2x2 with cancellation: [[1, 1], [1, -1]]^2 = 2 I exactly, no low part
        A = np.array([[1.0, 1.0], [1.0, -1.0]])
        Ch, Cl = matmul((A, np.zeros_like(A)), (A, np.zeros_like(A)))
        assert np.array_equal(Ch, 2.0 * np.eye(2)) and not np.any(Cl)
        # gamma(n) ~ n² u²: u² + γ_(n+2) u (n (1 + γ_(n+1)) + 3 + u) = (1 + 202·203) u²
        # for n = 200 (γ_k = k u to 1e-13), 5.05e-28
        assert gamma(200) == pytest.approx((1 + 202 * 203) * 2.0**-106, rel=1e-9, abs=0)

    def test_non_normal_map_proven_in_double_double(self):
        """``A = [[1.001, 4, 0], [0, 0.5, 4], [0, 0, 0.5]]``: rate 1.001 (its eigenvalues).

        Far from normal: ``||A^K||_F`` stays at 60-80 for ``K = 2^3 .. 2^8`` while ``1.001^K``
        is near 1, which multiplies the rounding bound by about 130 at every squaring
        (``2 ||A^K||² / ||A^2K||``; measured on the chain, 2026-12-17). Double and the former
        long-double chain (``u = 5.4e-20``) could not prove it: ``proven=False``, the
        estimate ``[1.001, 1.001]`` after 19 squarings (measured, 2026-12-17);
        double-double proves it diverges after 11.
        """
        A = np.array([[1.001, 4.0, 0.0], [0.0, 0.5, 4.0], [0.0, 0.0, 0.5]])
        z = np.zeros(3)
        lr = long_run(A, z, z, np.zeros(3), np.zeros((3, 3)), np.eye(3), np.eye(3), None,
                      np.zeros(4), np.full(4, np.nan), None, beyond=False)  # fmt: skip
        assert lr.proven and lr.precision == "double-double"
        assert lr.decided == "diverges"
        assert 1.0 < lr.rate_low <= 1.001 <= lr.rate_high
        assert lr.rate == pytest.approx(1.001, rel=1e-9)


def analyze_fast(design, plant, ref):
    """The batch direction with the decision only (what tuning maps and bisections run)."""
    from cascade_ilc.analysis._analysis import _analyze
    from cascade_ilc.analysis._terms import _law_terms

    law = _law_terms(design, None, len(plant.stages))
    return _analyze(law, plant, ref, None, "record", 10, True, 257, beyond=False).batch


class TestHugeMaps:
    """Norms whose squares overflow a double (a review found them "proven converges")."""

    @pytest.mark.parametrize(
        ("A", "rho"),
        [(2e154 * np.eye(4), 2e154), (np.array([[1e300]]), 1e300), (0.5 * np.eye(3), 0.5)],
    )
    def test_bounds_hold_the_spectral_radius(self, A, rho):
        m = A.shape[0]  # A = rho I: its spectral radius is rho (by hand)
        z = np.zeros(m)
        r = long_run(A, z, z, z, np.eye(m), np.eye(m), np.eye(m), None, np.ones(3),
                     np.full(3, np.nan), None, beyond=False)  # fmt: skip
        assert r.rate_low <= rho <= r.rate_high
        assert r.decided == ("diverges" if rho > 1 else "converges") and r.proven


def test_rate_is_that_of_the_learned_part():
    # A = [[1, .3, 0], [0, .9, 0], [0, 0, .5]] with the unlearned direction e1 (A e1 = e1):
    # the learned part's eigenvalues are .9 and .5 (by hand), so the rate is 0.9; the
    # whole power's rate is 1 (a review found the estimate read it: 0.99999999)
    A = np.diag([1.0, 0.9, 0.5])
    A[0, 1] = 0.3
    Z, z = np.array([[1.0], [0.0], [0.0]]), np.zeros(3)
    r = long_run(A, z, z, z, np.eye(3), np.eye(3), np.eye(3), Z, np.ones(3),
                 np.full(3, np.nan), None)  # fmt: skip
    assert r.rate == pytest.approx(0.9, rel=1e-9)
    assert r.rate_low <= r.rate <= r.rate_high and r.decided == "converges"
