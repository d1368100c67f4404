"""Tests of cascade_ilc.prediction: the banded matrices (14)-(17) and predictors (18)-(24)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.exceptions import DesignError, ModelError
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.prediction import BandedPredictor, banded_predictor, delta_t
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate

# Small outer model for hand computation: A0 = 1 - 0.5 q^-1 + 0.1 q^-2 (n0 = 2),
# B0 = q^-1 + 0.5 q^-2 + 0.25 q^-3 (m0 = 3, strictly proper).
OUTER_A = np.array([1.0, -0.5, 0.1])
OUTER_B = np.array([0.0, 1.0, 0.5, 0.25])
# Small inner model: A1 = 1 - 0.5 q^-1 (n1 = 1), B1 = 2 + q^-1 (m1 = 1, b_{1,0} != 0).
INNER_A1 = np.array([1.0, -0.5])
INNER_B = np.array([2.0, 1.0])
# A'1 = (1 - q^-1)(1 - 0.5 q^-1) = 1 - 1.5 q^-1 + 0.5 q^-2, (10).
INNER_A1_PRIME = np.array([1.0, -1.5, 0.5])

# Paper's design models (46)-(47).
MODEL_A0 = np.array([1.0, -0.995])
MODEL_B0 = np.array([0.0, 0.0, 1.0])
MODEL_A1 = np.array([1.0, -0.8])
MODEL_B1 = np.array([1.0])

# (a, b, shift) cases used by the structural tests.
CASES = [
    (OUTER_A, OUTER_B, 1),
    (INNER_A1_PRIME, INNER_B, 0),
    (MODEL_A0, MODEL_B0, 1),  # (46): delay 2
    (delta_t(MODEL_A1), MODEL_B1, 0),  # (47) in the form (9)
    (delta_t(np.convolve(MODEL_A0, MODEL_A1)), MODEL_B0, 1),  # baseline, (48)
    (np.array([1.0]), np.array([0.0, 1.0]), 1),  # n = 0, no past x
    (np.array([1.0, 0.3, -0.2, 0.1]), np.array([0.5]), 0),  # m = 0, no past x
]


def _impulse_response(a, b, length):
    impulse = np.zeros(length)
    impulse[0] = 1.0
    return lfilter(b, a, impulse)


class TestDeltaT:
    def test_inner_model_10(self):
        # (1 - q^-1)(1 - 0.5 q^-1) = 1 - 1.5 q^-1 + 0.5 q^-2
        np.testing.assert_allclose(delta_t(INNER_A1), [1.0, -1.5, 0.5], rtol=1e-15)

    def test_paper_inner_model_47(self):
        # (1 - q^-1)(1 - 0.8 q^-1) = 1 - 1.8 q^-1 + 0.8 q^-2
        np.testing.assert_allclose(delta_t(MODEL_A1), [1.0, -1.8, 0.8], rtol=1e-15)

    def test_of_one(self):
        # Δt itself: 1 - q^-1.
        np.testing.assert_array_equal(delta_t(np.array([1.0])), [1.0, -1.0])

    def test_order_grows_by_one_and_stays_monic(self):
        a = np.array([1.0, 0.2, -0.3, 0.05])
        out = delta_t(a)
        assert out.size == a.size + 1  # A'1 has order n1 + 1, (10)
        assert out[0] == 1.0  # monic
        assert out.sum() == pytest.approx(0.0, abs=1e-15)  # root at q = 1
        assert out.dtype == np.float64

    def test_accepts_integer_lists(self):
        np.testing.assert_array_equal(delta_t([1, 2]), [1.0, 1.0, -2.0])  # (1 - q^-1)(1 + 2 q^-1)


class TestBandedPredictor:
    def test_outer_matrices_14_15_by_hand(self):
        # N = 3. Row i is the equation at t + i (docs/conventions.md):
        #   w(t+i) + a1 w(t+i-1) + a2 w(t+i-2) = b1 x(t+i-1) + b2 x(t+i-2) + b3 x(t+i-3),
        # past w = w(t-1), w(t) (n0 = 2 values), future w = w(t+1 .. t+3);
        # past x = x(t-2), x(t-1) (m0 - 1 = 2 values), future x = x(t .. t+2).
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        # (A00 | A01), N x (N + n0) = 3 x 5:
        #   columns w(t-1) w(t) | w(t+1) w(t+2) w(t+3)
        a_full = np.array(
            [
                [0.1, -0.5, 1.0, 0.0, 0.0],
                [0.0, 0.1, -0.5, 1.0, 0.0],
                [0.0, 0.0, 0.1, -0.5, 1.0],
            ]
        )
        # (B00 | B01), N x (N + m0 - 1) = 3 x 5:
        #   columns x(t-2) x(t-1) | x(t) x(t+1) x(t+2)
        b_full = np.array(
            [
                [0.25, 0.5, 1.0, 0.0, 0.0],
                [0.0, 0.25, 0.5, 1.0, 0.0],
                [0.0, 0.0, 0.25, 0.5, 1.0],
            ]
        )
        np.testing.assert_array_equal(np.hstack([p.A_past, p.A_fut]), a_full)
        np.testing.assert_array_equal(np.hstack([p.B_past, p.B_fut]), b_full)
        assert p.A_past.shape == (3, 2)  # n0 past columns
        assert p.B_past.shape == (3, 2)  # m0 - 1 past columns
        assert p.n_w_past == 2
        assert p.n_x_past == 2
        assert p.N == 3
        assert p.shift == 1

    def test_outer_G0_20_by_hand(self):
        # G0 = A01^-1 B01 is lower triangular Toeplitz, first column the impulse response
        # g of (b1 + b2 q^-1 + b3 q^-2) / A0:
        #   g0 = b1 = 1
        #   g1 = b2 - a1 g0 = 0.5 + 0.5 = 1
        #   g2 = b3 - a1 g1 - a2 g0 = 0.25 + 0.5 - 0.1 = 0.65
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        expected = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.65, 1.0, 1.0]])
        np.testing.assert_allclose(p.G, expected, rtol=1e-14, atol=1e-15)

    def test_outer_Fw_Fx_21_by_hand(self):
        # A01^-1 is lower triangular Toeplitz with the impulse response c of 1 / A0:
        #   c0 = 1, c1 = -a1 = 0.5, c2 = -a1 c1 - a2 c0 = 0.25 - 0.1 = 0.15.
        # Fw = -A01^-1 A00 with A00 = [[0.1, -0.5], [0, 0.1], [0, 0]]:
        #   row 1: -[0.1, -0.5]                             = [-0.1, 0.5]
        #   row 2: -(0.5*[0.1, -0.5] + [0, 0.1])            = [-0.05, 0.15]
        #   row 3: -(0.15*[0.1, -0.5] + 0.5*[0, 0.1])       = [-0.015, 0.025]
        # Fx = A01^-1 B00 with B00 = [[0.25, 0.5], [0, 0.25], [0, 0]]:
        #   row 1: [0.25, 0.5]
        #   row 2: 0.5*[0.25, 0.5] + [0, 0.25]              = [0.125, 0.5]
        #   row 3: 0.15*[0.25, 0.5] + 0.5*[0, 0.25]         = [0.0375, 0.2]
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        fw = np.array([[-0.1, 0.5], [-0.05, 0.15], [-0.015, 0.025]])
        fx = np.array([[0.25, 0.5], [0.125, 0.5], [0.0375, 0.2]])
        np.testing.assert_allclose(p.Fw, fw, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(p.Fx, fx, rtol=1e-13, atol=1e-15)

    def test_inner_matrices_16_17_by_hand(self):
        # A'1 = Δt A1 = 1 - 1.5 q^-1 + 0.5 q^-2 (10), B1 = 2 + q^-1, N = 3.
        # Row i is the equation at t + i - 1 (docs/conventions.md):
        #   w(t+i-1) - 1.5 w(t+i-2) + 0.5 w(t+i-3) = 2 x(t+i-1) + x(t+i-2),
        # past w = w(t-2), w(t-1) (n1 + 1 = 2 values), future w = w(t .. t+2);
        # past x = x(t-1) (m1 = 1 value), future x = x(t .. t+2).
        p = banded_predictor(delta_t(INNER_A1), INNER_B, 3, shift=0)
        # (A10 | A11), N x (N + n1 + 1) = 3 x 5:
        #   columns w(t-2) w(t-1) | w(t) w(t+1) w(t+2)
        a_full = np.array(
            [
                [0.5, -1.5, 1.0, 0.0, 0.0],
                [0.0, 0.5, -1.5, 1.0, 0.0],
                [0.0, 0.0, 0.5, -1.5, 1.0],
            ]
        )
        # (B10 | B11), N x (N + m1) = 3 x 4:
        #   columns x(t-1) | x(t) x(t+1) x(t+2)
        b_full = np.array(
            [
                [1.0, 2.0, 0.0, 0.0],
                [0.0, 1.0, 2.0, 0.0],
                [0.0, 0.0, 1.0, 2.0],
            ]
        )
        np.testing.assert_allclose(np.hstack([p.A_past, p.A_fut]), a_full, rtol=1e-15)
        np.testing.assert_array_equal(np.hstack([p.B_past, p.B_fut]), b_full)
        assert p.A_past.shape == (3, 2)  # n1 + 1 past columns
        assert p.B_past.shape == (3, 1)  # m1 past columns
        assert p.shift == 0

    def test_inner_G1_23_by_hand(self):
        # Impulse response of (2 + q^-1) / (1 - 1.5 q^-1 + 0.5 q^-2):
        #   g0 = 2, g1 = 1 + 1.5*2 = 4, g2 = 1.5*4 - 0.5*2 = 5
        # (= step response of (2 + q^-1) / (1 - 0.5 q^-1): 2, 2 + 2, 4 + 1).
        p = banded_predictor(INNER_A1_PRIME, INNER_B, 3, shift=0)
        expected = np.array([[2.0, 0.0, 0.0], [4.0, 2.0, 0.0], [5.0, 4.0, 2.0]])
        np.testing.assert_allclose(p.G, expected, rtol=1e-14)

    def test_inner_Fw_Fx_24_by_hand(self):
        # 1 / A'1 has impulse response c0 = 1, c1 = 1.5, c2 = 1.5*1.5 - 0.5 = 1.75.
        # Fw = -A11^-1 A10 with A10 = [[0.5, -1.5], [0, 0.5], [0, 0]]:
        #   row 1: [-0.5, 1.5]
        #   row 2: -(1.5*[0.5, -1.5] + [0, 0.5])          = [-0.75, 1.75]
        #   row 3: -(1.75*[0.5, -1.5] + 1.5*[0, 0.5])     = [-0.875, 1.875]
        # Fx = A11^-1 B10 with B10 = [[1], [0], [0]]: [[1], [1.5], [1.75]].
        p = banded_predictor(INNER_A1_PRIME, INNER_B, 3, shift=0)
        fw = np.array([[-0.5, 1.5], [-0.75, 1.75], [-0.875, 1.875]])
        np.testing.assert_allclose(p.Fw, fw, rtol=1e-14)
        np.testing.assert_allclose(p.Fx, [[1.0], [1.5], [1.75]], rtol=1e-14)

    def test_paper_outer_model_46(self):
        # B0 = q^-2: with rows at t + i, g0 = b_{0,1} = 0, g1 = b_{0,2} = 1, g2 = 0.995 g1,
        # g3 = 0.995^2: the extra sample of delay leaves a zero diagonal.
        p = banded_predictor(MODEL_A0, MODEL_B0, 4, shift=1)
        g = [0.0, 1.0, 0.995, 0.995**2]
        expected = np.array([[g[i - j] if i >= j else 0.0 for j in range(4)] for i in range(4)])
        np.testing.assert_allclose(p.G, expected, rtol=1e-14)
        # Past x = x(t-1) (m0 - 1 = 1 value): row 1 is w(t+1) - 0.995 w(t) = x(t-1).
        np.testing.assert_array_equal(p.B_past, [[1.0], [0.0], [0.0], [0.0]])
        np.testing.assert_array_equal(p.A_past, [[-0.995], [0.0], [0.0], [0.0]])

    def test_paper_inner_model_47(self):
        # A'1 = 1 - 1.8 q^-1 + 0.8 q^-2, B1 = 1: G1 is the step response of
        # 1 / (1 - 0.8 q^-1): 1, 1.8, 2.44, 2.952, 3.3616 (sums of 0.8^j).
        p = banded_predictor(delta_t(MODEL_A1), MODEL_B1, 5, shift=0)
        np.testing.assert_allclose(p.G[:, 0], [1.0, 1.8, 2.44, 2.952, 3.3616], rtol=1e-14)
        assert p.B_past.shape == (5, 0)  # m1 = 0: no past input

    @pytest.mark.parametrize(("a", "b", "shift"), CASES)
    @pytest.mark.parametrize("N", [1, 4])
    def test_sizes(self, a, b, shift, N):
        # docs/conventions.md: A is N x (N + n), B is N x (N + m - s).
        n, m = a.size - 1, b.size - 1
        p = banded_predictor(a, b, N, shift=shift)
        assert p.A_past.shape == (N, n)
        assert p.A_fut.shape == (N, N)
        assert p.B_past.shape == (N, m - shift)
        assert p.B_fut.shape == (N, N)
        assert p.G.shape == (N, N)
        assert p.Fx.shape == (N, m - shift)
        assert p.Fw.shape == (N, n)

    @pytest.mark.parametrize(("a", "b", "shift"), CASES)
    def test_G_is_the_impulse_response_toeplitz(self, a, b, shift):
        # G[i, j] = h(i - j + shift), h the impulse response of B/A (lfilter from rest).
        N = 6
        p = banded_predictor(a, b, N, shift=shift)
        h = _impulse_response(a, b, N + 1)
        np.testing.assert_allclose(p.G[:, 0], h[shift : shift + N], rtol=1e-12, atol=1e-14)
        expected = np.array(
            [[h[i - j + shift] if i >= j else 0.0 for j in range(N)] for i in range(N)]
        )
        np.testing.assert_allclose(p.G, expected, rtol=1e-12, atol=1e-14)

    @pytest.mark.parametrize(("a", "b", "shift"), CASES)
    def test_A_fut_is_unit_lower_triangular(self, a, b, shift):
        p = banded_predictor(a, b, 5, shift=shift)
        np.testing.assert_array_equal(np.diag(p.A_fut), np.ones(5))
        np.testing.assert_array_equal(np.triu(p.A_fut, 1), np.zeros((5, 5)))
        np.testing.assert_array_equal(np.triu(p.B_fut, 1), np.zeros((5, 5)))

    @pytest.mark.parametrize(("a", "b", "shift"), CASES)
    def test_solution_satisfies_the_stacked_equations(self, a, b, shift):
        # w_fut = G x_fut + Fw w_past + Fx x_past solves
        # A_past w_past + A_fut w_fut = B_past x_past + B_fut x_fut, (12)-(13).
        N = 5
        p = banded_predictor(a, b, N, shift=shift)
        rng = np.random.default_rng(7)
        w_past = rng.normal(size=p.n_w_past)
        x_past = rng.normal(size=p.n_x_past)
        x_fut = rng.normal(size=N)
        w_fut = p.G @ x_fut + p.Fw @ w_past + p.Fx @ x_past
        lhs = p.A_past @ w_past + p.A_fut @ w_fut
        rhs = p.B_past @ x_past + p.B_fut @ x_fut
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-12)

    @pytest.mark.parametrize(("a", "b", "shift"), CASES)
    def test_predicts_a_simulated_trajectory(self, a, b, shift):
        # Timing of docs/conventions.md: with w = (B/A) x simulated from rest, the predictor at t
        # reads w(t+s-n .. t+s-1), x(t+s-m .. t-1), x(t .. t+N-1) and returns
        # w(t+s .. t+s+N-1) exactly.
        N, t = 4, 10
        n, m = a.size - 1, b.size - 1
        x = np.random.default_rng(3).normal(size=30)
        w = lfilter(b, a, x)
        p = banded_predictor(a, b, N, shift=shift)
        s = shift
        predicted = p.G @ x[t : t + N] + p.Fw @ w[t + s - n : t + s] + p.Fx @ x[t + s - m : t]
        np.testing.assert_allclose(predicted, w[t + s : t + s + N], rtol=1e-10, atol=1e-10)

    @settings(max_examples=40, deadline=None)
    @given(
        a_tail=st.lists(st.floats(-0.9, 0.9), min_size=0, max_size=3),
        b=st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=4),
        N=st.integers(1, 6),
        shift=st.sampled_from([0, 1]),
        seed=st.integers(0, 2**16),
    )
    def test_stacked_equations_property(self, a_tail, b, N, shift, seed):
        a = np.array([1.0, *a_tail])
        b = np.array([0.0, *b]) if shift else np.array(b)
        p = banded_predictor(a, b, N, shift=shift)
        rng = np.random.default_rng(seed)
        w_past, x_past, x_fut = (rng.normal(size=k) for k in (p.n_w_past, p.n_x_past, N))
        w_fut = p.G @ x_fut + p.free_response(w_past, x_past)
        lhs = p.A_past @ w_past + p.A_fut @ w_fut
        rhs = p.B_past @ x_past + p.B_fut @ x_fut
        scale = 1.0 + np.abs(p.A_fut).sum() * np.abs(w_fut).max()
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-11 * scale)

    def test_arrays_are_read_only(self):
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        for arr in (p.A_past, p.A_fut, p.B_past, p.B_fut, p.G, p.Fx, p.Fw):
            with pytest.raises(ValueError, match="read-only"):
                arr[0, 0] = 1.0

    def test_returns_a_frozen_banded_predictor(self):
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        assert isinstance(p, BandedPredictor)
        with pytest.raises(AttributeError):
            p.G = np.eye(3)

    @pytest.mark.parametrize(
        ("b", "shift", "message"),
        [
            # shift = 1 is the timing of (12), which needs b_0 = 0.
            (INNER_B, 1, "shift must be 0, or 1 with b_0 = 0; got shift=1, b_0=2.0"),
            (OUTER_B, 2, "shift must be 0, or 1 with b_0 = 0; got shift=2, b_0=0.0"),
            (OUTER_B, -1, "got shift=-1"),
        ],
    )
    def test_rejects_bad_shift(self, b, shift, message):
        with pytest.raises(ValueError, match=message):
            banded_predictor(OUTER_A, b, 3, shift=shift)

    def test_rejects_non_monic_a(self):
        with pytest.raises(ModelError, match="monic"):
            banded_predictor(np.array([2.0, 1.0]), np.array([1.0]), 2, shift=0)

    @pytest.mark.parametrize("N", [0, -1])
    def test_rejects_horizon_below_one(self, N):
        with pytest.raises(DesignError, match="N must be at least 1"):
            banded_predictor(OUTER_A, OUTER_B, N, shift=1)


class TestBandedPredictorFreeResponse:
    def test_by_hand(self):
        # Outer model, N = 3: Fx x_past + Fw w_past with the matrices of
        # test_outer_Fw_Fx_21_by_hand, x_past = [x(t-2), x(t-1)] = [1, 2],
        # w_past = [w(t-1), w(t)] = [4, 2]:
        #   Fx x_past = [0.25 + 1, 0.125 + 1, 0.0375 + 0.4] = [1.25, 1.125, 0.4375]
        #   Fw w_past = [-0.4 + 1, -0.2 + 0.3, -0.06 + 0.05] = [0.6, 0.1, -0.01]
        p = banded_predictor(OUTER_A, OUTER_B, 3, shift=1)
        free = p.free_response(np.array([4.0, 2.0]), np.array([1.0, 2.0]))
        np.testing.assert_allclose(free, [1.85, 1.225, 0.4275], rtol=1e-13)

    def test_zero_past_gives_zero(self):
        p = banded_predictor(INNER_A1_PRIME, INNER_B, 4, shift=0)
        np.testing.assert_array_equal(p.free_response(np.zeros(2), np.zeros(1)), np.zeros(4))

    def test_empty_past_blocks(self):
        # A = 1, B = q^-1: nothing from the past enters, (n = 0, m - s = 0).
        p = banded_predictor(np.array([1.0]), np.array([0.0, 1.0]), 3, shift=1)
        np.testing.assert_array_equal(p.free_response(np.zeros(0), np.zeros(0)), np.zeros(3))
        np.testing.assert_array_equal(p.G, np.eye(3))  # w(t+i) = x(t+i-1)


EXACT_CASES = {
    "paper (46)-(47)": Cascade.of(SubProcess([1, -0.995], [0, 0, 1]), SubProcess([1, -0.8], [1])),
    # n0 = 2, m0 = 3, n1 = 2, m1 = 1, chosen for this test (stable poles, b_{1,0} != 0).
    "n0=2 m0=3 n1=2 m1=1": Cascade.of(
        SubProcess([1, -1.2, 0.35], [0, 0.5, 0.3, -0.1]), SubProcess([1, -0.9, 0.2], [0.8, 0.4])
    ),
}


class TestPredictorsAreExact:
    """(25)-(27) are exact when the plant is the model, there is no disturbance and M = N."""

    @pytest.mark.parametrize("name", list(EXACT_CASES))
    def test_closed_loop_predictions(self, name):

        model = EXACT_CASES[name]
        N = 4
        d = design_cascade(model, N, N, alpha=1.0, beta=1.0, gamma=5.0)
        T, K = 40, 3
        ref = np.where(np.arange(T + 1) < 20, 1.0, 2.0)
        res = simulate(IntegratedController(d, ref), CascadePlant(model), Disturbances.zeros(K, T))
        pad = 10  # every signal is 0 for t < 0, and batch 0 is all zeros (docs/conventions.md)

        def padded(x):
            return np.concatenate([np.zeros((1, T + 1)), x])  # prepend batch 0

        y0, y1, u = (np.pad(padded(x), ((0, 0), (pad, 0))) for x in (res.y0, res.y1, res.u))
        dk = {name: s[1:] - s[:-1] for name, s in (("y0", y0), ("y1", y1), ("u", u))}
        v = np.diff(dk["u"], axis=1, prepend=0.0)  # ΔkΔt u

        def win(sig, k, last, count):
            return sig[k, pad + last - count + 1 : pad + last + 1]

        for k in range(K):
            for t in range(T - N + 1):
                # (27) with M = N, i.e. (26): Δk y1(t..t+N-1) = G1 v(t..t+N-1) + F1 (24)
                f1 = d.K11 @ win(v, k, t - 1, d.inner.n_x_past) + d.K12 @ win(
                    dk["y1"], k, t - 1, d.inner.n_w_past
                )
                dy1_hat = d.G1 @ win(v, k, t + N - 1, N) + f1
                np.testing.assert_allclose(dy1_hat, win(dk["y1"], k, t + N - 1, N), atol=1e-10)
                # (25): y0(t+1..t+N) = G0 Δk ŷ1 + F0 (21) + H0 (22)
                f0 = d.K01 @ win(dk["y1"], k, t - 1, d.outer.n_x_past) + d.K02 @ win(
                    y0[1:], k, t, d.outer.n_w_past
                )
                h0 = -d.K02 @ win(y0[:-1], k, t, d.outer.n_w_past) + win(y0[:-1], k, t + N, N)
                y0_hat = d.G0 @ dy1_hat + f0 + h0
                np.testing.assert_allclose(y0_hat, win(y0[1:], k, t + N, N), rtol=1e-12, atol=1e-10)
