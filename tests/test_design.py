"""Tests of cascade_ilc.design: the weights (29)-(31), the cascade law (32)-(41), the baseline."""

from __future__ import annotations

import dataclasses
import re
import warnings

import numpy as np
import pytest
from scipy.signal import lfilter

from cascade_ilc.design import (
    BaselineDesign,
    CascadeDesign,
    Weights,
    design_baseline,
    design_cascade,
    stage_predictors,
)
from cascade_ilc.exceptions import DesignError
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.prediction import banded_predictor, delta_t

# Paper's design models (46)-(47) and plant (42)-(43).
MODEL = Cascade.of(SubProcess([1.0, -0.995], [0.0, 0.0, 1.0]), SubProcess([1.0, -0.8], [1.0]))
PLANT = Cascade.of(
    SubProcess([1.0, -1.607, 0.6086], [0.0, 1.239, -0.9282]), SubProcess([1.0, -0.85], [1.0])
)
# A small cascade with b_{0,1} != 0, so G0 is non-singular.
SMALL = Cascade.of(
    SubProcess([1.0, -0.5, 0.1], [0.0, 1.0, 0.5, 0.25]), SubProcess([1.0, -0.5], [2.0, 1.0])
)
# Table 1, Solution 2.
TABLE1 = {"N": 5, "M": 2, "alpha": 1.0, "beta": 10.0, "gamma": 100.0}


def _toeplitz(first_column):
    n = len(first_column)
    return np.array([[first_column[i - j] if i >= j else 0.0 for j in range(n)] for i in range(n)])


def _cascade_minimizer(d: CascadeDesign, e0: np.ndarray, F1: np.ndarray) -> np.ndarray:
    """Minimize the cost (28) over v = ΔkΔt u(t .. t+M-1) by a stacked least-squares solve.

    With (25) and (27): Δk ŷ1 = G1M v + F1 and ê = e0 - G0 Δk ŷ1, e0 = y_r - F0 - H0, so
    2J = |√Q (e0 - G0 F1 - G0 G1M v)|² + |√R (F1 + G1M v)|² + |√S v|².
    """
    sq, sr, ss = (np.diag(np.sqrt(x)) for x in (d.weights.alpha, d.weights.beta, d.weights.gamma))
    lhs = np.vstack([sq @ d.G0 @ d.G1M, sr @ d.G1M, ss])
    rhs = np.concatenate([sq @ (e0 - d.G0 @ F1), -sr @ F1, np.zeros(d.M)])
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0]


def _cascade_cost(d: CascadeDesign, v: np.ndarray, e0: np.ndarray, F1: np.ndarray) -> float:
    """The cost (28) written out directly."""
    dy1 = d.G1M @ v + F1  # (27)
    e = e0 - d.G0 @ dy1  # (25)
    w = d.weights
    return 0.5 * (e @ w.Q @ e + dy1 @ w.R @ dy1 + v @ w.S @ v)


class TestWeights:
    def test_beta_per_stage(self):
        w = Weights(3, 1, 1.0, [[1.0], [2.0, 3.0, 4.0]], 1.0)
        np.testing.assert_array_equal(w.beta, [[1, 1, 1], [2, 3, 4]])  # (S - 1, N)
        np.testing.assert_array_equal(w.betas(2), w.beta)
        with pytest.raises(DesignError, match="one row per stage: use betas"):
            _ = w.R
        one = Weights(3, 1, 1.0, 2.0, 1.0)
        np.testing.assert_array_equal(one.betas(3), np.full((3, 3), 2.0))  # repeated per stage

    @pytest.mark.parametrize(
        ("beta", "match"),
        [([[1.0, 2.0]], r"beta must be .* got shape \(2,\) in row 0"), ([[[1.0]]], "got shape"),
         ([[1.0], [-1.0]], r"beta\[1\] must be >= 0"), (np.zeros((0, 3)), "got shape")],
    )  # fmt: skip
    def test_beta_rows_validation(self, beta, match):
        with pytest.raises(DesignError, match=match):
            Weights(3, 1, 1.0, beta, 1.0)

    def test_scalars_are_repeated(self):
        w = Weights(5, 2, 1.0, 10.0, 100.0)  # Table 1
        np.testing.assert_array_equal(w.alpha, np.ones(5))  # α_1..α_N
        np.testing.assert_array_equal(w.beta, np.full(5, 10.0))  # β_0..β_{N-1}
        np.testing.assert_array_equal(w.gamma, np.full(2, 100.0))  # γ_0..γ_{M-1}

    def test_diagonal_matrices_29_31(self):
        w = Weights(3, 2, [1.0, 2.0, 3.0], [0.0, 0.5, 1.0], [4.0, 5.0])
        np.testing.assert_array_equal(w.Q, np.diag([1.0, 2.0, 3.0]))  # (29)
        np.testing.assert_array_equal(w.R, np.diag([0.0, 0.5, 1.0]))  # (30)
        np.testing.assert_array_equal(w.S, np.diag([4.0, 5.0]))  # (31)

    def test_numpy_integers_are_accepted(self):
        w = Weights(np.int64(4), np.int32(2), 1, 1, 1)
        assert (w.N, w.M) == (4, 2)
        assert type(w.N) is int
        assert type(w.M) is int

    def test_m_equal_to_n_is_allowed(self):
        assert Weights(3, 3, 1, 1, 1).gamma.size == 3

    def test_zero_entries_of_alpha_and_beta_are_allowed(self):
        # (7): α_i >= 0 and β_i >= 0; only some α must be positive.
        w = Weights(3, 1, [0.0, 0.0, 1.0], 0.0, 1.0)
        np.testing.assert_array_equal(w.beta, np.zeros(3))

    def test_arrays_are_read_only(self):
        w = Weights(3, 2, 1, 1, 1)
        for arr in (w.alpha, w.beta, w.gamma):
            with pytest.raises(ValueError, match="read-only"):
                arr[0] = 2.0

    def test_inputs_are_copied(self):
        alpha = np.ones(3)
        w = Weights(3, 2, alpha, 1, 1)
        alpha[0] = 7.0
        assert w.alpha[0] == 1.0  # value at construction

    @pytest.mark.parametrize(
        ("kwargs", "message"),
        [
            # Horizons.
            ({"N": 0}, "N must be at least 1 (prediction horizon), got 0"),
            ({"N": -2}, "N must be at least 1 (prediction horizon), got -2"),
            ({"M": 4}, "M must satisfy 1 <= M <= N = 3 (control horizon, (27)), got 4"),
            ({"M": 0}, "M must satisfy 1 <= M <= N = 3 (control horizon, (27)), got 0"),
            ({"M": -1}, "M must satisfy 1 <= M <= N = 3 (control horizon, (27)), got -1"),
            ({"N": 3.0}, "N must be an integer horizon, got 3.0"),
            ({"M": 1.5}, "M must be an integer horizon, got 1.5"),
            ({"N": True}, "N must be an integer horizon, got True"),
            ({"M": False}, "M must be an integer horizon, got False"),
            ({"N": "3"}, "N must be an integer horizon, got '3'"),
            ({"N": None}, "N must be an integer horizon, got None"),
            # Lengths: alpha and beta have N entries, gamma has M.
            ({"alpha": [1.0, 1.0]}, "alpha must have 3 entries, got 2"),
            ({"beta": [1.0] * 4}, "beta must have 3 entries, got 4"),
            ({"gamma": [1.0, 1.0, 1.0]}, "gamma must have 2 entries, got 3"),
            ({"gamma": []}, "gamma must have 2 entries, got 0"),
            (
                {"alpha": [[1.0, 1.0, 1.0]]},
                "alpha must be a number or a sequence of 3 numbers, got [[1.0, 1.0, 1.0]]",
            ),
            ({"alpha": "1"}, "alpha must be a number or a sequence of 3 numbers, got '1'"),
            # Signs, (7).
            ({"alpha": -1.0}, "alpha must be >= 0 ((7)), got [-1.0, -1.0, -1.0]"),
            ({"beta": [1.0, -0.5, 1.0]}, "beta must be >= 0 ((7)), got [1.0, -0.5, 1.0]"),
            ({"gamma": 0.0}, "gamma must be > 0 (the paper requires γ_i > 0, (7)), got [0.0, 0.0]"),
            ({"gamma": [1.0, -1.0]}, "gamma must be > 0 (the paper requires γ_i > 0, (7))"),
            # Non-finite.
            ({"alpha": np.nan}, "alpha must be finite, got [nan, nan, nan]"),
            ({"beta": [1.0, np.inf, 1.0]}, "beta must be finite, got [1.0, inf, 1.0]"),
            ({"gamma": [1.0, np.nan]}, "gamma must be finite, got [1.0, nan]"),
            # All-zero alpha: nothing to track.
            ({"alpha": 0.0}, "alpha must have a positive entry: the cost (7) would not track y_r"),
            ({"alpha": [0.0, 0.0, 0.0]}, "alpha must have a positive entry"),
        ],
    )
    def test_rejects(self, kwargs, message):
        args = {"N": 3, "M": 2, "alpha": 1.0, "beta": 1.0, "gamma": 1.0} | kwargs
        with pytest.raises(DesignError, match=re.escape(message)):
            Weights(**args)

    def test_design_error_is_a_value_error(self):
        # exceptions.py: DesignError subclasses ValueError.
        with pytest.raises(ValueError, match="N must be at least 1"):
            Weights(0, 1, 1, 1, 1)

    @pytest.mark.parametrize("alpha", [[1.0, "a", 1.0], {"a": 1.0}, object(), None])
    def test_rejects_non_numeric_weights(self, alpha):
        with pytest.raises(DesignError, match="alpha must be a number or a sequence of 3 numbers"):
            Weights(3, 2, alpha, 1.0, 1.0)


# A three-stage chain (docs/multistage.md): y2 driven by u (b_{2,0} != 0), y1 by y2, y0 by y1.
CHAIN3 = Cascade(
    (
        SubProcess([1.0, -0.9], [0.0, 0.5, 0.2]),
        SubProcess([1.0, -0.7, 0.1], [0.0, 0.8]),
        SubProcess([1.0, -0.5], [1.0, 0.3]),
    )
)
CHAIN4 = Cascade((*CHAIN3.stages[:2], SubProcess([1.0, -0.6], [0.0, 1.0, 0.4]), CHAIN3.inner))


class TestChains:
    """Chains of S > 2 stages: the cost and law of docs/multistage.md."""

    @staticmethod
    def _minimizer(d: CascadeDesign, e0, F, betas):
        # Δk ŷ_{S-1} = G_{S-1,M} v + F_{S-1}; Δk ŷ_j = G_j Δk ŷ_{j+1} + F_j; ê = e0 - Δk ŷ_0.
        # 2J = |√Q ê|² + sum_{j>=1} |√R_j Δk ŷ_j|² + |√S v|², minimized by least squares.
        S, M = d.stages, d.M
        A = [None] * S  # Δk ŷ_j = A_j v + c_j
        c = [None] * S
        A[-1], c[-1] = d.G1M, F[-1]
        for j in range(S - 2, -1, -1):
            A[j], c[j] = d.predictors[j].G @ A[j + 1], d.predictors[j].G @ c[j + 1] + F[j]
        sq = np.diag(np.sqrt(d.weights.alpha))
        rows, rhs = [sq @ A[0]], [sq @ (e0 - c[0])]
        for j in range(1, S):
            sr = np.diag(np.sqrt(betas[j - 1]))
            rows.append(sr @ A[j])
            rhs.append(-sr @ c[j])
        rows.append(np.diag(np.sqrt(d.weights.gamma)))
        rhs.append(np.zeros(M))
        return np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]

    @pytest.mark.parametrize(
        ("model", "N", "M", "seed"),
        [(CHAIN3, 5, 2, 0), (CHAIN3, 4, 4, 1), (CHAIN4, 6, 3, 2), (CHAIN4, 3, 1, 3)],
    )
    def test_law_minimizes_the_chain_cost(self, model, N, M, seed):
        rng = np.random.default_rng(seed)
        S = len(model.stages)
        betas = rng.uniform(0.0, 3.0, (S - 1, N))
        d = design_cascade(model, N, M, rng.uniform(0.5, 2, N), betas, rng.uniform(0.5, 5, M))
        e0 = rng.normal(size=N)
        F = rng.normal(size=(S, N))
        # bracket Π_0'Q e0 - sum_j Π_j' P_j F_j, P_0 = Q (docs/multistage.md)
        P = (d.weights.Q, *d.P)
        bracket = d.Pi[0].T @ d.weights.Q @ e0 - sum(d.Pi[j].T @ P[j] @ F[j] for j in range(S))
        v = d.K @ bracket
        np.testing.assert_allclose(v, self._minimizer(d, e0, F, betas), rtol=1e-9, atol=1e-12)
        # the rows the controllers use: v_0 = C_0 e0 - sum_j C_j F_j
        v0 = d.C[0] @ e0 - sum(d.C[j] @ F[j] for j in range(S))
        assert v0 == pytest.approx(v[0], rel=1e-12)

    @pytest.mark.parametrize("model", [CHAIN3, CHAIN4])
    def test_loop_gains_chain_back_to_gamma(self, model):
        # C_j L_j = K1 Π_j' G_{j-1}' P_{j-1} = C_{j-1}: the identity behind the S + 1 loops.
        d = design_cascade(model, 5, 2, 1.0, [[10.0], [5.0], [2.0]][: len(model.stages) - 1], 50.0)
        assert len(d.L) == d.stages - 1
        for j in range(1, d.stages):
            np.testing.assert_allclose(d.C[j] @ d.L[j - 1], d.C[j - 1], rtol=1e-9, atol=1e-14)
        np.testing.assert_array_equal(d.C[0], d.Gamma)
        np.testing.assert_array_equal(d.C[-1], d.K10)

    def test_p_recursion(self):
        d = design_cascade(CHAIN3, 4, 2, 1.0, [[2.0], [3.0]], 10.0)
        G0, G1 = d.predictors[0].G, d.predictors[1].G
        P1 = G0.T @ G0 + 2.0 * np.eye(4)  # P_1 = G0' Q G0 + R_1, Q = I
        np.testing.assert_allclose(d.P[0], P1, rtol=1e-14)
        np.testing.assert_allclose(d.P[1], G1.T @ P1 @ G1 + 3.0 * np.eye(4), rtol=1e-14)
        np.testing.assert_allclose(d.H, d.G1M.T @ d.P[1] @ d.G1M + 10.0 * np.eye(2), rtol=1e-14)

    def test_two_stage_is_the_special_case(self):
        # S = 2: Π_0 = G0, P = (G0'QG0 + R,), C = (K1 G0'Q, K1 P): the paper's (32)-(33).
        d = design_cascade(MODEL, **TABLE1)
        np.testing.assert_array_equal(d.Pi[0], d.G0)
        np.testing.assert_allclose(d.C[0], d.K1 @ d.G0.T, rtol=1e-14)  # Q = I
        np.testing.assert_allclose(d.C[1], d.K1 @ d.P[0], rtol=1e-14)

    def test_intermediate_stage_reads_its_measured_input(self):
        # y1 is measured before u(t) in a three-stage chain, so the outermost stage's
        # future input starts at t + 1 (x_shift = 1); the stage above the innermost keeps
        # the paper's timing (12).
        d = design_cascade(CHAIN3, 4, 2)
        assert [(p.shift, p.x_shift) for p in d.predictors] == [(1, 1), (1, 0), (0, 0)]
        assert d.law.output_last == (0, 0, -1)

    def test_beta_rows_must_match_the_stages(self):
        with pytest.raises(DesignError, match="beta has 3 rows, expected 2"):
            design_cascade(CHAIN3, 4, 2, 1.0, [[1.0], [2.0], [3.0]], 1.0)


class TestDesignCascade:
    def test_returns_a_cascade_design(self):
        d = design_cascade(MODEL, **TABLE1)
        assert isinstance(d, CascadeDesign)
        assert d.model is MODEL
        assert (d.N, d.M) == (5, 2)  # Table 1

    @pytest.mark.parametrize(("N", "M"), [(5, 2), (5, 5), (3, 1), (7, 4)])
    def test_shapes(self, N, M):
        d = design_cascade(MODEL, N, M, 1.0, 10.0, 100.0)
        assert d.K.shape == (M, N)  # docs/conventions.md: K is M x N
        assert d.K1.shape == (N,)
        assert d.G0.shape == d.G1.shape == d.P[-1].shape == (N, N)
        assert d.G1M.shape == (N, M)
        assert d.Gamma.shape == d.K10.shape == (N,)
        assert d.L[0].shape == (N, N)

    def test_paper_G0_G1_by_hand(self):
        d = design_cascade(MODEL, **TABLE1)
        # (20) with (46): impulse response of q^-1 / (1 - 0.995 q^-1) after the one-sample
        # shift of (12): 0, 1, 0.995, 0.995^2, 0.995^3.
        np.testing.assert_allclose(d.G0, _toeplitz([0.0, 1.0, 0.995, 0.995**2, 0.995**3]))
        # (23) with (47): step response of 1 / (1 - 0.8 q^-1): 1, 1.8, 2.44, 2.952, 3.3616.
        np.testing.assert_allclose(d.G1, _toeplitz([1.0, 1.8, 2.44, 2.952, 3.3616]), rtol=1e-14)

    def test_paper_K_from_hand_matrices(self):
        # (32) evaluated from the hand-written G0, G1 of test_paper_G0_G1_by_hand, Table 1.
        d = design_cascade(MODEL, **TABLE1)
        G0 = _toeplitz([0.0, 1.0, 0.995, 0.995**2, 0.995**3])
        G1M = _toeplitz([1.0, 1.8, 2.44, 2.952, 3.3616])[:, :2]
        Q, R, S = np.eye(5), 10.0 * np.eye(5), 100.0 * np.eye(2)
        K = np.linalg.solve(G1M.T @ G0.T @ Q @ G0 @ G1M + G1M.T @ R @ G1M + S, G1M.T)
        np.testing.assert_allclose(d.K, K, rtol=1e-12)
        np.testing.assert_allclose(d.P[-1], G0.T @ Q @ G0 + R, rtol=1e-14)

    def test_predictors_are_the_stage_predictors(self):
        d = design_cascade(SMALL, 4, 2)
        outer = banded_predictor(SMALL.outer.A, SMALL.outer.B, 4, shift=1)  # (12)
        inner = banded_predictor(delta_t(SMALL.inner.A), SMALL.inner.B, 4, shift=0)  # (13)
        np.testing.assert_array_equal(d.G0, outer.G)  # (20)
        np.testing.assert_array_equal(d.G1, inner.G)  # (23)
        np.testing.assert_array_equal(d.K01, outer.Fx)  # A01^-1 B00
        np.testing.assert_array_equal(d.K02, outer.Fw)  # -A01^-1 A00
        np.testing.assert_array_equal(d.K11, inner.Fx)  # A11^-1 B10
        np.testing.assert_array_equal(d.K12, inner.Fw)  # -A11^-1 A10

    @pytest.mark.parametrize(("N", "M"), [(3, 3), (5, 2), (6, 1)])
    def test_truncation_27(self, N, M):
        # (27): column j of G1M is the response of Δk y1(t..t+N-1) to a unit 2D move at
        # t + j alone, i.e. the impulse response of B1 / A'1 (9) delayed by j; moves
        # beyond M are not decision variables.
        d = design_cascade(SMALL, N, M)
        a1p = np.convolve(SMALL.inner.A, [1.0, -1.0])  # (10)
        assert d.G1M.shape == (N, M)
        for j in range(M):
            impulse = np.zeros(N)
            impulse[j] = 1.0
            np.testing.assert_allclose(
                d.G1M[:, j], lfilter(SMALL.inner.B, a1p, impulse), atol=1e-14
            )

    @pytest.mark.parametrize(
        ("model", "N", "M", "seed"),
        [(MODEL, 5, 2, 0), (PLANT, 6, 3, 1), (SMALL, 4, 4, 2), (SMALL, 5, 1, 3)],
    )
    def test_law_32_minimizes_cost_28(self, model, N, M, seed):
        # K [G0'Q (y_r - F0 - H0) - P F1] is the minimizer of (28): compare with an
        # explicit stacked least-squares solve, on random weights and predictions.
        rng = np.random.default_rng(seed)
        alpha = rng.uniform(0.5, 2.0, N)
        beta = rng.uniform(0.0, 3.0, N)
        gamma = rng.uniform(0.5, 5.0, M)
        d = design_cascade(model, N, M, alpha, beta, gamma)
        e0 = rng.normal(size=N)  # y_r - F0 - H0
        F1 = rng.normal(size=N)
        v = d.K @ (d.G0.T @ d.weights.Q @ e0 - d.P[-1] @ F1)  # (32)
        np.testing.assert_allclose(v, _cascade_minimizer(d, e0, F1), rtol=1e-9, atol=1e-12)
        # And no nearby v does better.
        best = _cascade_cost(d, v, e0, F1)
        for _ in range(5):
            assert _cascade_cost(d, v + 1e-3 * rng.normal(size=M), e0, F1) > best

    @pytest.mark.parametrize(("model", "N", "M"), [(MODEL, 5, 2), (SMALL, 4, 3)])
    def test_k_satisfies_normal_equations(self, model, N, M):
        # (G1M' P G1M + S) K = G1M', (32).
        d = design_cascade(model, N, M, 1.0, 10.0, 100.0)
        lhs = (d.G1M.T @ d.P[-1] @ d.G1M + d.weights.S) @ d.K
        np.testing.assert_allclose(lhs, d.G1M.T, rtol=1e-10, atol=1e-13)

    def test_gamma_and_k10_split_law_33(self):
        # The controllers apply (33) as Gamma (y_r - F0 - H0) - K10 F1; that must equal the
        # first row of (32), K [G0'Q (y_r - F0 - H0) - (G0'QG0 + R) F1], built here from Q, R.
        d = design_cascade(PLANT, 5, 2, [1.0, 2.0, 1.0, 0.5, 1.0], 3.0, [10.0, 20.0])
        Q, R = np.diag([1.0, 2.0, 1.0, 0.5, 1.0]), 3.0 * np.eye(5)
        rng = np.random.default_rng(4)
        e0, F1 = rng.normal(size=(2, 5))
        full = d.K @ (d.G0.T @ Q @ e0 - (d.G0.T @ Q @ d.G0 + R) @ F1)  # (32)
        assert d.Gamma @ e0 - d.K10 @ F1 == pytest.approx(full[0], rel=1e-12)

    @pytest.mark.parametrize("model", [MODEL, PLANT, SMALL])
    def test_l_and_the_three_loop_identity(self, model):
        # L = P^-1 G0'Q (39); K10 L = K1 P P^-1 G0'Q = K1 G0'Q = Gamma: the identity that
        # makes (35)-(41) an exact rewriting of (33). With (46), β = 10 of Table 1 is what
        # makes P non-singular (test_l_is_none_when_p_is_singular: β = 0).
        d = design_cascade(model, **TABLE1)
        assert d.L is not None
        np.testing.assert_allclose(d.P[-1] @ d.L[0], d.G0.T @ d.weights.Q, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(d.K10 @ d.L[0], d.Gamma, rtol=1e-9, atol=1e-14)

    def test_l_is_none_when_p_is_singular(self):
        # (46) has b_{0,1} = 0: G0 has a zero last column, so with β = 0
        # P = G0'QG0 is singular and the three-loop form (39)-(40) does not exist.
        d = design_cascade(MODEL, 5, 2, 1.0, 0.0, 100.0)
        np.testing.assert_array_equal(d.G0[:, -1], np.zeros(5))
        assert d.L is None
        # The integrated law (32) still exists.
        assert np.all(np.isfinite(d.K))
        np.testing.assert_allclose(d.Gamma, d.K1 @ d.G0.T, rtol=1e-13)

    def test_l_is_none_with_one_zero_beta_on_the_dead_column(self):
        d = design_cascade(MODEL, 5, 2, 1.0, [1.0, 1.0, 1.0, 1.0, 0.0], 100.0)
        assert d.L is None

    def test_near_singular_p_does_not_warn(self):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            d = design_cascade(MODEL, 5, 2, 1.0, 1e-17, 100.0)
        assert d.L is None
        assert [str(w.message) for w in caught] == []

    def test_near_singular_p_under_error_filter(self):
        # pytest runs with filterwarnings = error: the same design gives L = None.
        assert design_cascade(MODEL, 5, 2, 1.0, 1e-17, 100.0).L is None

    def test_arrays_are_read_only(self):
        d = design_cascade(MODEL, **TABLE1)
        arrays = (d.G0, d.G1, d.G1M, d.K, d.P[-1], d.L[0], d.K01, d.K02, d.K11, d.K12)
        for arr in arrays:
            with pytest.raises(ValueError, match="read-only"):
                arr[0, 0] = 1.0
        for vec in (d.K1, d.Gamma, d.K10):
            with pytest.raises(ValueError, match="read-only"):
                vec[0] = 1.0

    def test_design_is_frozen(self):
        d = design_cascade(MODEL, **TABLE1)
        with pytest.raises(AttributeError):
            d.K = np.zeros((2, 5))

    @pytest.mark.parametrize(
        ("model", "N", "message"),
        [
            # (46): B0 = q^-2, so with N = 1 y0(t+1) does not depend on u(t).
            (MODEL, 1, "the input has no effect on the predicted outputs within N = 1 samples"),
            (
                Cascade.of(SubProcess([1.0], [0.0, 0.0, 0.0, 1.0]), SubProcess([1.0], [1.0])),
                2,
                "no effect on the predicted outputs within N = 2",
            ),
        ],
    )
    def test_rejects_horizon_shorter_than_delay(self, model, N, message):
        with pytest.raises(DesignError, match=re.escape(message)):
            design_cascade(model, N, 1)

    def test_horizon_just_past_the_delay_is_accepted(self):
        # (46) with N = 2: y0(t+2) responds to u(t).
        assert design_cascade(MODEL, 2, 1).K.shape == (1, 2)

    @pytest.mark.parametrize(
        ("model", "message"),
        [
            (MODEL.outer, "model must be a Cascade, got SubProcess"),
            (None, "model must be a Cascade, got NoneType"),
            ((MODEL.outer, MODEL.inner), "model must be a Cascade, got tuple"),
        ],
    )
    def test_rejects_non_cascade(self, model, message):
        with pytest.raises(DesignError, match=message):
            design_cascade(model, 5, 2)

    def test_rejects_bad_weights(self):
        with pytest.raises(DesignError, match=re.escape("M must satisfy 1 <= M <= N = 2")):
            design_cascade(MODEL, 2, 3)


class TestDesignBaseline:
    def test_uses_series_model_48(self):
        d = design_baseline(MODEL, 5, 2, 1.0, 100.0)
        assert isinstance(d, BaselineDesign)
        # (48): 1 - 1.795 q^-1 + 0.796 q^-2 and q^-2 (see test_models.TestSeries).
        np.testing.assert_allclose(d.model.A, [1.0, -1.795, 0.796], rtol=1e-14)
        np.testing.assert_array_equal(d.model.B, [0.0, 0.0, 1.0])
        assert (d.N, d.M) == (5, 2)  # Table 1, Solution 1
        np.testing.assert_array_equal(d.weights.beta, np.zeros(5))  # (49): no β term

    def test_cascade_and_its_series_give_the_same_design(self):
        a = design_baseline(PLANT, 5, 2, 1.0, 100.0)
        b = design_baseline(PLANT.series(), 5, 2, 1.0, 100.0)
        np.testing.assert_array_equal(a.K, b.K)

    def test_dynamic_matrix_by_hand(self):
        # Δt A = (1 - q^-1)(1 - 1.795 q^-1 + 0.796 q^-2) = 1 - 2.795 q^-1 + 2.591 q^-2
        # - 0.796 q^-3; with B = q^-2 and rows at t + i, G is the Toeplitz matrix of the
        # impulse response of q^-1 / Δt A: g0 = 0, g1 = 1, g2 = 2.795,
        # g3 = 2.795^2 - 2.591 = 5.221025 (= step response of (48): 1, 1 + 1.795, ...).
        d = design_baseline(MODEL, 4, 2)
        np.testing.assert_allclose(
            d.predictor.A_fut[:, 0], [1.0, -2.795, 2.591, -0.796], rtol=1e-14
        )
        np.testing.assert_allclose(
            d.predictor.G, _toeplitz([0.0, 1.0, 2.795, 5.221025]), rtol=1e-13
        )

    def test_gain_formula(self):
        # K = (G'QG + S)^-1 G'Q on the first M columns of G, with the hand G above.
        d = design_baseline(MODEL, 4, 2, [1.0, 2.0, 1.0, 0.5], [100.0, 50.0])
        G = _toeplitz([0.0, 1.0, 2.795, 5.221025])[:, :2]
        Q, S = np.diag([1.0, 2.0, 1.0, 0.5]), np.diag([100.0, 50.0])
        np.testing.assert_allclose(d.GM, G, rtol=1e-13)
        np.testing.assert_allclose(d.K, np.linalg.solve(G.T @ Q @ G + S, G.T @ Q), rtol=1e-11)
        np.testing.assert_array_equal(d.K1, d.K[0])
        assert d.K.shape == (2, 4)

    def test_law_minimizes_cost_49(self):
        # v = K e_free minimizes ½|√Q (e_free - GM v)|² + ½|√S v|², (49).
        rng = np.random.default_rng(11)
        d = design_baseline(PLANT, 6, 3, rng.uniform(0.5, 2.0, 6), rng.uniform(1.0, 10.0, 3))
        e_free = rng.normal(size=6)
        sq, ss = np.diag(np.sqrt(d.weights.alpha)), np.diag(np.sqrt(d.weights.gamma))
        lhs = np.vstack([sq @ d.GM, ss])
        rhs = np.concatenate([sq @ e_free, np.zeros(3)])
        expected = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        np.testing.assert_allclose(d.K @ e_free, expected, rtol=1e-9, atol=1e-12)

    def test_accepts_a_three_stage_cascade(self):
        model = Cascade(
            (
                SubProcess([1.0, -0.5], [0.0, 1.0]),
                SubProcess([1.0], [0.0, 2.0]),
                SubProcess([1.0], [3.0]),
            )
        )
        d = design_baseline(model, 4, 2)
        np.testing.assert_allclose(d.model.B, [0.0, 0.0, 6.0])  # q^-1 * 2 q^-1 * 3

    def test_rejects_non_strictly_proper_sub_process(self):
        message = (
            "the baseline's model must be strictly proper (y0 is measured before u is "
            "applied): its lag-0 coefficient is 1, expected 0"
        )
        with pytest.raises(DesignError, match=re.escape(message)):
            design_baseline(MODEL.inner, 5, 2)  # (47): b_{1,0} = 1

    @pytest.mark.parametrize(
        ("model", "message"),
        [
            ("model", "model must be a Cascade or SubProcess, got str"),
            (None, "model must be a Cascade or SubProcess, got NoneType"),
        ],
    )
    def test_rejects_non_model(self, model, message):
        with pytest.raises(DesignError, match=message):
            design_baseline(model, 5, 2)

    def test_rejects_horizon_shorter_than_delay(self):
        # (48): B = q^-2, so y0(t+1) does not depend on u(t).
        message = "the input has no effect on the predicted outputs within N = 1 samples"
        with pytest.raises(DesignError, match=re.escape(message)):
            design_baseline(MODEL, 1, 1)

    def test_rejects_bad_weights(self):
        with pytest.raises(DesignError, match=re.escape("gamma must be > 0")):
            design_baseline(MODEL, 5, 2, 1.0, 0.0)

    def test_arrays_are_read_only(self):
        d = design_baseline(MODEL, 5, 2, 1.0, 100.0)
        for arr in (d.GM, d.K, d.predictor.G, d.predictor.Fw, d.predictor.Fx):
            with pytest.raises(ValueError, match="read-only"):
                arr[0, 0] = 1.0
        with pytest.raises(ValueError, match="read-only"):
            d.K1[0] = 1.0


class TestDesignGuards:
    def test_alpha_only_on_unreachable_samples(self):
        # Model (46)-(47): B0 = q^-2, so y0(t+1) does not depend on any move made at t or
        # later; with alpha = [1, 0, 0, 0, 0] the cost sees only y0(t+1) and the law is zero.
        with pytest.raises(DesignError, match=r"alpha = \[1.0, 0.0, 0.0, 0.0, 0.0\] weights only"):
            design_cascade(MODEL, 5, 2, [1, 0, 0, 0, 0], 10.0, 100.0)
        with pytest.raises(DesignError, match="weights only samples of the horizon"):
            design_baseline(MODEL, 5, 2, [1, 0, 0, 0, 0], 100.0)

    @pytest.mark.parametrize(
        ("make", "match"),
        [
            (lambda: design_cascade(MODEL, 5, 2, 1e308, 10.0, 100.0), "P is not finite"),
            (
                lambda: design_cascade(
                    Cascade.of(SubProcess([1, -1e300], [0, 0, 1]), SubProcess([1, -0.8], [1])),
                    5, 2, 1.0, 10.0, 100.0,
                ),
                "G0 is not finite",
            ),
            (
                lambda: design_baseline(
                    Cascade.of(SubProcess([1, -1e300], [0, 0, 1]), SubProcess([1, -0.8], [1])),
                    5, 2, 1.0, 100.0,
                ),
                "G is not finite",
            ),
            # killers of `make mutate` survivors: G and P finite, the Hessian overflows
            (lambda: design_baseline(MODEL, 5, 2, 1e308, 1.0), "design_baseline: H is not finite"),
            (
                lambda: design_cascade(
                    Cascade.of(SubProcess([1, -0.995], [0, 0, 1]), SubProcess([1, -0.8], [1e200])),
                    5, 2, 1.0, 10.0, 100.0,
                ),  # G1 ~ 1e200: G1' P G1 ~ 1e400 while P = G0' Q G0 + R is finite
                "design_cascade: H is not finite",
            ),
        ],
    )  # fmt: skip
    def test_overflow_is_refused(self, make, match):
        with pytest.raises(DesignError, match=match):
            make()


class TestMutationKillers:
    # Each kills a mutant that survived `make mutate` (docs/mutation.md).
    def test_default_weights_are_ones(self):
        # the signatures' defaults alpha = beta = gamma = 1.0 (design_cascade, design_baseline)
        default, ones = design_cascade(MODEL, 5, 2), design_cascade(MODEL, 5, 2, 1.0, 1.0, 1.0)
        np.testing.assert_array_equal(default.K, ones.K)
        np.testing.assert_array_equal(default.law.outputs[1], ones.law.outputs[1])
        base = design_baseline(MODEL, 5, 2)
        np.testing.assert_array_equal(base.K, design_baseline(MODEL, 5, 2, 1.0, 1.0).K)

    def test_stage_predictors_names_a_non_cascade(self):
        with pytest.raises(DesignError, match="model must be a Cascade, got SubProcess"):
            stage_predictors(MODEL.inner, 5)

    def test_filter_names_the_wrong_type(self):
        with pytest.raises(
            DesignError, match="learning_filter must be a LearningFilter or None, got int"
        ):
            dataclasses.replace(design_cascade(MODEL, 5, 2), learning_filter=3)

    def test_filter_is_kept(self):
        q = LearningFilter(0.7, 3)
        assert design_cascade(MODEL, 5, 2, learning_filter=q).learning_filter is q

    @pytest.mark.parametrize("count", [0, -1, 1.0, True])
    def test_betas_count_is_a_positive_integer(self, count):
        with pytest.raises(DesignError, match="count must be an integer >= 1"):
            Weights(5, 2, 1.0, 1.0, 1.0).betas(count)

    @pytest.mark.parametrize(
        ("change", "match"),
        [
            ({"model": 3}, "model must be a Cascade, got int"),
            ({"weights": None}, "weights must be a Weights, got NoneType"),
            ({"predictors": "outer"}, "the design needs 2 BandedPredictor of N = 5"),
            ({"predictors": "first"}, "the design needs 2 BandedPredictor of N = 5"),
        ],
    )
    def test_a_design_built_by_hand_is_checked(self, change, match):
        # "outer": a list, not a tuple; "first": a tuple of one predictor for two stages
        design = design_cascade(MODEL, 5, 2)
        preds = {"outer": list(design.predictors), "first": design.predictors[:1]}
        change = {k: preds.get(v, v) if k == "predictors" else v for k, v in change.items()}
        with pytest.raises(DesignError, match=match):
            dataclasses.replace(design, **change)

    def test_beta_rows_of_N_numbers_are_kept_for_N_2(self):
        # a row of N = 2 numbers per stage is taken as given (not its first entry repeated)
        w = Weights(2, 1, 1.0, [[1.0, 2.0], [3.0, 4.0]], 1.0)
        np.testing.assert_array_equal(w.betas(2), [[1.0, 2.0], [3.0, 4.0]])

    def test_beta_of_three_dimensions_is_refused_as_such(self):
        with pytest.raises(DesignError, match=r"beta must be .* got shape \(2, 2, 5\)$"):
            Weights(5, 2, 1.0, np.ones((2, 2, 5)), 1.0)

    @pytest.mark.parametrize(("beta", "name"), [("x", "beta"), ([[1.0], ["x"]], r"beta\[1\]")])
    def test_non_numeric_beta_says_what_is_expected(self, beta, name):
        with pytest.raises(DesignError, match=rf"^{name} must be a number, N numbers, or one row"):
            Weights(5, 2, 1.0, beta, 1.0)
