"""Tests of cascade_ilc.law: the collapsed law gives the moves of the matrix form (33).

The matrix form is computed here from the design's own pieces, independently of
:func:`cascade_ilc.law.collapse`: the predictors' free responses (21), (24), the
weights ``P_j`` and the gain ``K`` of (32) give the ``M`` moves
``v = K [Π_0'Q e - sum_j Π_j' P_j F_j]`` (docs/multistage.md; for two stages this is
(32)-(33)), and for the baseline ``v = K (e - F)``. The step-by-step controllers,
driven with arbitrary measurements, give the applied input (34).
"""

import numpy as np
import pytest
from matrix_form import all_moves, form_row

from cascade_ilc.controllers import BaselineController, BatchRecord, IntegratedController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.exceptions import DesignError
from cascade_ilc.law import CollapsedLaw
from cascade_ilc.models import Cascade, SubProcess

PAPER = Cascade.of(SubProcess([1, -0.995], [0, 0, 1], "(46)"), SubProcess([1, -0.8], [1], "(47)"))
HIGH = Cascade.of(  # higher orders on both stages, inner B with lags
    SubProcess([1, -1.2, 0.5, -0.1], [0, 0.4, 0.3, -0.2]),
    SubProcess([1, -0.6, 0.08], [0.9, 0.5, 0.1]),
)
CHAIN3 = Cascade(
    (
        SubProcess([1, -0.9], [0, 0.5, 0.2]),
        SubProcess([1, -1.1, 0.3], [0, 1.0]),
        SubProcess([1, -0.7], [1.0, 0.4]),
    )
)
CHAIN3B = Cascade(  # first-order outer stage with a pure lag, second-order middle
    (
        SubProcess([1, 0.2], [0, 0, 0.8]),
        SubProcess([1, -0.5, 0.06], [0, 0.3, 0.3]),
        SubProcess([1, -0.9, 0.2], [0.5]),
    )
)
CASCADES = {
    # name: (model, N, M, alpha, beta, gamma)
    "paper, Table 1": (PAPER, 5, 2, 1.0, 10.0, 100.0),
    "paper, M = N": (PAPER, 4, 4, 1.0, 2.0, 3.0),
    "N = 1": (HIGH, 1, 1, 2.0, 0.5, 0.1),  # (the paper's model has a delay of 2)
    "high orders, per-index weights": (
        HIGH,
        6,
        3,
        [0.5, 1, 1, 2, 3, 1],
        [1, 0, 2, 0.5, 1, 1],
        [1, 10, 100],
    ),
    "three stages": (CHAIN3, 5, 2, 1.0, 1.0, 10.0),
    "three stages, beta per stage": (
        CHAIN3B,
        7,
        4,
        [0, 1, 1, 1, 2, 2, 3],
        [[1, 2, 3, 4, 5, 6, 7], [0.5]],
        [5, 1, 1, 2],
    ),
}
BASELINES = {
    "paper series model (48)": (PAPER, 5, 2, 1.0, 100.0),
    "high orders, M = N": (HIGH, 4, 4, [1, 2, 3, 4], [1, 2, 3, 4]),
    "three-stage series, N = 3, M = 1": (CHAIN3, 3, 1, 1.0, 0.5),
    "high orders, N = 1": (HIGH, 1, 1, 1.0, 0.5),
    "a SubProcess": (SubProcess([1, -1.5, 0.7], [0, 0.2, 0.1, 0.05]), 6, 2, 1.0, [1, 3]),
}


def cascade_design(name):
    model, N, M, alpha, beta, gamma = CASCADES[name]
    return design_cascade(model, N, M, alpha, beta, gamma)


def baseline_design(name):
    model, N, M, alpha, gamma = BASELINES[name]
    return design_baseline(model, N, M, alpha, gamma)


class Histories:
    """Arbitrary signals of batches k-1 and k, zero before t = 0 (docs/conventions.md)."""

    def __init__(self, rows, T, seed):
        rng = np.random.default_rng(seed)
        scale = 10.0 ** rng.uniform(-1, 2, size=(rows, 1))
        self.prev = rng.normal(size=(rows, T + 1)) * scale
        self.cur = rng.normal(size=(rows, T + 1)) * scale
        self.yr = rng.normal(size=T + 1) * 50
        self.T = T

    def win(self, sig, last, count):
        """``sig(last-count+1 .. last)``, zero before 0, held at T beyond T."""
        idx = np.arange(last - count + 1, last + 1)
        out = sig[np.clip(idx, 0, self.T)]
        return np.where(idx < 0, 0.0, out)

    def dk(self, row, last, count):
        return self.win(self.cur[row], last, count) - self.win(self.prev[row], last, count)

    def dkdt(self, row, last, count):
        return np.diff(self.dk(row, last, count + 1))

    def error(self, t, N):
        idx = np.arange(t + 1, t + N + 1)
        return self.win(self.yr, t + N, N) - self.prev[0][np.minimum(idx, self.T)]


def matrix_moves(design, h, t):
    """``v`` of (32)-(33) from the predictors, ``P_j`` and ``K`` (docs/multistage.md)."""
    preds = design.predictors
    S = len(preds)
    P = (design.weights.Q, *design.P)  # P_0 = Q
    bracket = design.Pi[0].T @ design.weights.Q @ h.error(t, design.N)
    for j, pred in enumerate(preds):
        w = h.dk(j, t + pred.shift - 1, pred.n_w_past)
        last_x = t + pred.x_shift - 1
        x = h.dkdt(S, last_x, pred.n_x_past) if j == S - 1 else h.dk(j + 1, last_x, pred.n_x_past)
        bracket -= design.Pi[j].T @ P[j] @ pred.free_response(w, x)
    return design.K @ bracket


def baseline_matrix_moves(design, h, t):
    pred = design.predictor
    free = pred.free_response(h.dk(0, t, pred.n_w_past), h.dkdt(1, t - 1, pred.n_x_past))
    return design.K @ (h.error(t, design.N) - free)


def regressors(law: CollapsedLaw, h, t, u_row):
    """The regressors of :class:`CollapsedLaw` at ``t``, from the histories."""
    outputs = tuple(
        h.dk(i, t + last, c.shape[1])
        for i, (c, last) in enumerate(zip(law.outputs, law.output_last, strict=True))
    )
    return h.error(t, law.N), outputs, h.dkdt(u_row, t - 1, law.moves.shape[1])


def collapsed_moves(law: CollapsedLaw, h, t, u_row):
    return law.moves_at(*regressors(law, h, t, u_row))


def size(law: CollapsedLaw, h, t, u_row):
    """``sum |coefficient x regressor|``: the magnitude the sum is rounded at."""
    e, outputs, moves = regressors(law, h, t, u_row)
    total = np.abs(law.error) @ np.abs(e) + np.abs(law.moves) @ np.abs(moves)
    for c, w in zip(law.outputs, outputs, strict=True):
        total = total + np.abs(c) @ np.abs(w)
    return float(np.max(total))


def close(a, b, scale=0.0, rel=1e-12):
    """Equal to ``rel`` times the larger of the values and the terms summed."""
    scale = max(np.max(np.abs(a)), np.max(np.abs(b)), scale, 1e-300)
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * scale)


class TestMovesEqualMatrixForm:
    @pytest.mark.parametrize("name", list(CASCADES))
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_cascade(self, name, seed):
        design = cascade_design(name)
        S = design.stages
        T = 3 * design.N + 8  # reaches the start (zeros) and the end (held) of a batch
        h = Histories(S + 1, T, seed)
        for t in range(T + 1):
            v = collapsed_moves(design.law, h, t, S)
            close(v, matrix_moves(design, h, t), size(design.law, h, t, S))

    @pytest.mark.parametrize("name", list(BASELINES))
    @pytest.mark.parametrize("seed", [0, 1])
    def test_baseline(self, name, seed):
        design = baseline_design(name)
        T = 3 * design.N + 8
        h = Histories(2, T, seed)
        for t in range(T + 1):
            v = collapsed_moves(design.law, h, t, 1)
            close(v, baseline_matrix_moves(design, h, t), size(design.law, h, t, 1))

    @pytest.mark.parametrize("name", list(CASCADES))
    def test_law_reads_only_the_past(self, name):
        # What is not yet known at (t, k) is NaN: the collapsed law must not read it
        # (y_{S-1}(t) and u(t) come after the law, docs/conventions.md).
        design = cascade_design(name)
        S = design.stages
        T = 2 * design.N + 6
        h = Histories(S + 1, T, 5)
        for t in range(T + 1):
            h2 = Histories(S + 1, T, 5)
            h2.cur[: S - 1, t + 1 :] = np.nan
            h2.cur[S - 1 :, t:] = np.nan
            assert np.all(np.isfinite(collapsed_moves(design.law, h2, t, S)))
            close(collapsed_moves(design.law, h2, t, S), collapsed_moves(design.law, h, t, S))


class TestAppliedInputEqualsControllers:
    """The first move through (34) against the step-by-step controllers' ``u``."""

    @staticmethod
    def drive(ctrl, S, T, batches, seed, law, u_row, inner):
        rng = np.random.default_rng(seed)
        prev = np.zeros((S + 1, T + 1))  # batch 0 is all zeros (docs/conventions.md)
        for _ in range(batches):
            h = Histories(S + 1, T, 0)
            h.prev, h.cur = prev, np.zeros((S + 1, T + 1))
            h.yr = ctrl.reference
            ctrl.start_batch()
            for t in range(T + 1):
                y = rng.normal(size=S - 1) * 30  # arbitrary measurements
                h.cur[: S - 1, t] = y
                v = collapsed_moves(law, h, t, u_row)
                u_prev = h.cur[S, t - 1] if t else 0.0
                u_last = h.prev[S, t - 1] if t else 0.0
                expected = u_prev + h.prev[S, t] - u_last + v[0]  # (34)
                u = ctrl.step(y[0] if S == 2 else y)
                close(u, expected, size(law, h, t, u_row))
                h.cur[S, t] = u
                if inner:
                    h.cur[S - 1, t] = rng.normal() * 30
                    ctrl.observe_inner(h.cur[S - 1, t])
            ctrl.end_batch()
            prev = h.cur

    @pytest.mark.parametrize("name", list(CASCADES))
    def test_integrated(self, name):
        design = cascade_design(name)
        S, T = design.stages, 2 * design.N + 5
        ref = np.linspace(0, 100, T + 1)
        self.drive(IntegratedController(design, ref), S, T, 3, 7, design.law, S, True)

    @pytest.mark.parametrize("name", list(BASELINES))
    def test_baseline(self, name):
        # the baseline reads y0 only; rows 0 (y0) and 1 (u) of a two-stage record
        design = baseline_design(name)
        T = 2 * design.N + 5
        ref = np.linspace(0, 100, T + 1)
        ctrl = BaselineController(design, ref)
        h_rows = 2  # y0 and u: the baseline's law reads nothing else
        rng = np.random.default_rng(3)
        prev = np.zeros((h_rows, T + 1))
        for _ in range(3):
            h = Histories(h_rows, T, 0)
            h.prev, h.cur, h.yr = prev, np.zeros((h_rows, T + 1)), ref
            ctrl.start_batch()
            for t in range(T + 1):
                h.cur[0, t] = rng.normal() * 30
                v = collapsed_moves(design.law, h, t, 1)
                expected = (h.cur[1, t - 1] if t else 0.0) + h.prev[1, t]
                expected += -(h.prev[1, t - 1] if t else 0.0) + v[0]  # (34)
                scale = size(design.law, h, t, 1)
                h.cur[1, t] = ctrl.step(h.cur[0, t])
                close(h.cur[1, t], expected, scale)
            ctrl.end_batch()
            prev = h.cur

    def test_recorded_initial_batch(self):
        # batch 0 handed in: the law reads its increments like any previous batch
        design = cascade_design("high orders, per-index weights")
        T = 20
        rng = np.random.default_rng(11)
        y, u = rng.normal(size=(2, T + 1)) * 5, rng.normal(size=T + 1)
        ctrl = IntegratedController(design, np.full(T + 1, 3.0), BatchRecord(y, u))
        h = Histories(3, T, 0)
        h.prev, h.cur, h.yr = np.vstack([y, u]), np.zeros((3, T + 1)), ctrl.reference
        ctrl.start_batch()
        for t in range(T + 1):
            h.cur[0, t] = rng.normal()
            v = collapsed_moves(design.law, h, t, 2)
            expected = (h.cur[2, t - 1] if t else 0.0) + h.prev[2, t]
            expected += -(h.prev[2, t - 1] if t else 0.0) + v[0]
            scale = size(design.law, h, t, 2)
            h.cur[2, t] = ctrl.step(h.cur[0, t])
            close(h.cur[2, t], expected, scale)
            h.cur[1, t] = rng.normal()
            ctrl.observe_inner(h.cur[1, t])


class TestHandComputed:
    def test_first_order_two_stage_N1(self):
        # A0 = 1 - 0.9 q^-1, B0 = 0.5 q^-1; A1 = 1 + 0.7 q^-1, B1 = 2; N = M = 1,
        # alpha = 1, beta = 3, gamma = 4. By hand from (12)-(13) with N = 1:
        # G0 = b = 0.5, F0 = 0.9 Δk y0(t); G1 = g = 2, and A'1 = (1 - q^-1) A1 =
        # [1, -0.3, -0.7] (10) gives F1 = 0.7 Δk y1(t-2) + 0.3 Δk y1(t-1).
        # H = g^2 b^2 alpha + g^2 beta + gamma = 1 + 12 + 4 = 17, K = g / H = 2/17, and
        # v = K [b alpha (e - F0) - (b^2 alpha + beta) F1], (32)-(33).
        law = hand_law()
        np.testing.assert_allclose(law.hessian, [[17.0]], rtol=1e-14)
        np.testing.assert_allclose(law.error, [[1 / 17]], rtol=1e-14)  # K b alpha
        np.testing.assert_allclose(law.outputs[0], [[-0.9 / 17]], rtol=1e-14)  # K b alpha a
        # -K (b^2 alpha + beta) [0.7, 0.3] = -(6.5 / 17) [0.7, 0.3]
        np.testing.assert_allclose(law.outputs[1], [[-4.55 / 17, -1.95 / 17]], rtol=1e-14)
        assert law.moves.shape == (1, 0)  # B1 has no lag: no past moves
        assert law.output_last == (0, -1)  # y0(t) measured before u(t); y1 up to t - 1
        assert (law.N, law.M, law.window) == (1, 1, 2)

    def test_baseline_first_order_N1(self):
        # Series model A = 1 - 0.5 q^-1, B = 2 q^-1, N = M = 1, alpha = 1, gamma = 1.
        # Δt A = [1, -1.5, 0.5]: the equation at t + 1 gives
        # Δk y0(t+1) = 1.5 Δk y0(t) - 0.5 Δk y0(t-1) + 2 ΔkΔt u(t), so G = 2,
        # F = [-0.5, 1.5] on Δk y0(t-1..t); H = G^2 + gamma = 5, K = G / H = 0.4, and
        # v = K (e - F): error 0.4, outputs -0.4 [-0.5, 1.5] = [0.2, -0.6].
        law = design_baseline(SubProcess([1, -0.5], [0, 2.0]), 1, 1, 1.0, 1.0).law
        np.testing.assert_allclose(law.hessian, [[5.0]], rtol=1e-14)
        np.testing.assert_allclose(law.error, [[0.4]], rtol=1e-14)
        np.testing.assert_allclose(law.outputs[0], [[0.2, -0.6]], rtol=1e-14)
        assert law.moves.shape == (1, 0) and law.output_last == (0,)


class TestWindowForm:
    def test_hand_computed(self):
        # Two forms over rows 0 (window t-1..t) and 2 (window t-2..t-1, and one more
        # coefficient on t-1 from a second block, which is merged into the same span).
        from cascade_ilc.law import WindowForm

        form = WindowForm.of(
            2,
            [
                (0, 0, np.array([[1.0, 2.0], [0.0, 0.0]])),
                (2, -1, np.array([[3.0, 4.0], [5.0, 0.0]])),
                (2, -1, np.array([[0.0], [1.0]])),
            ],
        )
        # row 0: 1*dk0[p-1] + 2*dk0[p] + 3*dk2[p-2] + 4*dk2[p-1]; row 1: 5*dk2[p-2] + 1*dk2[p-1]
        dk = [[0.0, 10.0, 20.0], [0.0] * 3, [7.0, 8.0, 9.0]]
        p = 2
        assert [form_row(r, dk, p) for r in form.rows] == [10 + 40 + 21 + 32, 35 + 8]
        assert form.rows[1] == ((2, -2, (5.0, 1.0)),)  # the zero y0 term is dropped

    def test_difference(self):
        # c0 ΔkΔt u(t-2) + c1 ΔkΔt u(t-1) = -c0 Δk u(t-3) + (c0 - c1) Δk u(t-2) + c1 Δk u(t-1)
        from cascade_ilc.law import _as_difference

        np.testing.assert_array_equal(_as_difference(np.array([[2.0, 5.0]])), [[-2.0, -3.0, 5.0]])


class TestStepLaw:
    @pytest.mark.parametrize("name", ["paper, Table 1", "three stages"])
    def test_equals_moves_at(self, name):
        # The float evaluation equals CollapsedLaw.moves_at on the same regressors.
        from cascade_ilc.law import StepLaw

        model, N, M, alpha, beta, gamma = CASCADES[name]
        law = design_cascade(model, N, M, alpha, beta, gamma).law
        S = len(model.stages)
        step = StepLaw.of(law, tuple(range(S)), S)
        rng = np.random.default_rng(3)
        pad, T = 8, 12
        dk = rng.normal(size=(S + 1, pad + T + 1))
        e = rng.normal(size=T + 1 + N)
        previous = step.previous_batch(e, T, every=True)
        first = step.previous_batch(e, T)
        for t in (0, 5, T):
            p = pad + t
            outs = tuple(
                dk[i, p + o - c.shape[1] + 1 : p + o + 1]
                for i, (c, o) in enumerate(zip(law.outputs, law.output_last, strict=True))
            )
            q = law.moves.shape[1]
            moves = np.diff(dk[S, p - q - 1 : p])  # ΔkΔt u(t-q..t-1)
            want = law.moves_at(e[t + 1 : t + 1 + N], outs, moves)
            got0 = first[t] + step.first(dk.tolist(), p)  # as BatchController._law adds it
            assert got0 == pytest.approx(want[0], rel=1e-12, abs=1e-12)
            got = all_moves(step, got0, previous[t], dk.tolist(), p)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
            # the generated first row adds in the order of the loops: bit for bit
            assert step.first(dk.tolist(), p) == form_row(step.form.rows[0], dk.tolist(), p)

    def test_kernel_arrays(self):
        # The first rows as the engine lays them out: zero-padded, oldest first.
        from cascade_ilc.law import StepLaw

        law = design_cascade(PAPER, 5, 2, 1.0, 10.0, 100.0).law
        step = StepLaw.of(law, (0, 1), 2)
        assert step.rows.tolist() == [0, 1] and step.last.tolist() == list(law.output_last)
        for i, c in enumerate(law.outputs):
            np.testing.assert_array_equal(step.coef[i, : c.shape[1]], c[0])
            assert not step.coef[i, c.shape[1] :].any()
        np.testing.assert_array_equal(step.error, law.error[0])
        np.testing.assert_array_equal(step.moves, law.moves[0])
        # depth: the deepest window (p_i - o_i samples back) or ΔkΔt u's q + 1
        reach = [int(w - o) for w, o in zip(step.width, step.last, strict=True)]
        assert step.depth == max(law.moves.shape[1] + 1, *reach)


def hand_law():
    """The law of TestHandComputed.test_first_order_two_stage_N1 (its values worked there)."""
    model = Cascade.of(SubProcess([1, -0.9], [0, 0.5]), SubProcess([1, 0.7], [2.0]))
    return design_cascade(model, 1, 1, 1.0, 3.0, 4.0).law


class TestMovesAtByHand:
    # Killers of mutants that survived `make mutate` (docs/mutation.md).
    def test_value(self):
        # v = E e + Y0 w0 + Y1 w1 (+ U: empty), with E = 1/17, Y0 = -0.9/17,
        # Y1 = [-4.55, -1.95]/17 (hand-computed in TestHandComputed): e = 2, w0 = 1,
        # w1 = [1, 2] give (2 - 0.9 - 4.55 - 3.9) / 17 = -7.35 / 17.
        windows = (np.array([1.0]), np.array([1.0, 2.0]))
        v = hand_law().moves_at(np.array([2.0]), windows, np.zeros(0))
        np.testing.assert_allclose(v, [-7.35 / 17], rtol=1e-14)

    def test_one_window_per_output_block(self):
        # the law reads two stages: a missing window must not be dropped silently
        with pytest.raises(ValueError, match="zip"):
            hand_law().moves_at(np.array([2.0]), (np.array([1.0]),), np.zeros(0))


class TestConstruction:
    # Killers of mutants that survived `make mutate`: each check of __post_init__ names
    # the argument and raises DesignError.
    def parts(self, **change):
        law = hand_law()
        parts = {
            "error": law.error,
            "outputs": law.outputs,
            "output_last": law.output_last,
            "moves": law.moves,
            "hessian": law.hessian,
        }
        return {**parts, **change}

    def test_accepts_its_own_parts(self):
        law = CollapsedLaw(**self.parts())
        assert (law.M, law.N, law.output_last) == (1, 1, (0, -1))  # as designed

    def test_error_must_be_finite(self):
        with pytest.raises(DesignError, match="error must be finite"):
            CollapsedLaw(**self.parts(error=np.array([[np.nan]])))

    def test_output_blocks_have_M_rows(self):
        # M = 1 (the rows of error): a two-row block does not fit
        match = r"outputs\[1\] must be a matrix of shape \(1, 'any'\)"
        with pytest.raises(DesignError, match=match):
            CollapsedLaw(**self.parts(outputs=(np.ones((1, 1)), np.ones((2, 2)))))

    def test_moves_have_M_rows(self):
        with pytest.raises(DesignError, match=r"moves must be a matrix of shape \(1, 'any'\)"):
            CollapsedLaw(**self.parts(moves=np.zeros((2, 0))))

    def test_hessian_is_M_by_M(self):
        with pytest.raises(DesignError, match=r"hessian must be a matrix of shape \(1, 1\)"):
            CollapsedLaw(**self.parts(hessian=np.eye(2)))

    @pytest.mark.parametrize("last", [(0, 1), (0,), (0, True), (0, -1.0)])
    def test_output_last_is_0_or_minus_1_per_block(self, last):
        with pytest.raises(DesignError, match="output_last must hold 0 or -1 for each of the 2"):
            CollapsedLaw(**self.parts(output_last=last))

    def test_outputs_must_be_a_tuple(self):
        with pytest.raises(DesignError, match="outputs and output_last must be tuples"):
            CollapsedLaw(**self.parts(outputs=np.ones((2, 1, 1))))
