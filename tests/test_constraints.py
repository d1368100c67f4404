"""Tests of cascade_ilc.constraints: bounds on u, Δt u and the intermediate variables.

The per-sample QP is rebuilt here from the design's matrices by code of its own (the
free responses from the predictors' windows, the rows from (34) and (25)-(27)) and
solved by a second solver (quadprog, called directly) and by scipy's SLSQP; the
controller's input must match it. Saturation and anti-windup (applied-input feedback)
are tested here too: they are the actuator's side of the same limits.
"""

import math

import numpy as np
import pytest
import quadprog
from matrix_form import all_moves, form_row
from scipy.optimize import minimize

import cascade_ilc.constraints as constraints_module
from cascade_ilc.constraints import Bounds, Constraints, ConstraintStatus
from cascade_ilc.controllers import BaselineController, IntegratedController, LoopController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.exceptions import DesignError, SimulationError
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, SaturatingPlant, simulate

PAPER = paper_scenario()
TOL = 1e-9


def paper_design(**kw):
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, **kw)


def chain3():
    """A three-stage chain (y0 <- y1 <- y2 <- u), strictly proper outer stages."""
    return Cascade(
        (
            SubProcess([1, -0.9], [0, 0.5, 0.1], "outer"),
            SubProcess([1, -0.7], [0, 0.8], "middle"),
            SubProcess([1, -0.5, 0.06], [1, 0.2], "inner"),
        )
    )


def chain3_plant():
    return Cascade(
        (
            SubProcess([1, -0.88], [0, 0.52, 0.1]),
            SubProcess([1, -0.72], [0, 0.78]),
            SubProcess([1, -0.52, 0.05], [1.05, 0.2]),
        )
    )


def chain3_design(M=2):
    return design_cascade(chain3(), 6, M, alpha=1.0, beta=[[2.0], [1.0]], gamma=20.0)


def step_ref(T, low, high):
    return np.where(np.arange(T + 1) < T // 2, low, high)


def feasible(move, t, v_star, dk, p):
    """Whether the moves ``v_star`` meet every bound of ``move`` at ``t``: plain loops.

    The reference of the generated ``ConstrainedMove.step``: every bounded quantity is its
    part fixed by the previous batch, its form over the stored ``dk`` and ``P v*``.
    """
    for row, terms, c, lo, hi in zip(
        move._P_rows, move._form.rows, move._fixed[t], move._lo_list[t], move._hi_list[t],
        strict=True,
    ):  # fmt: skip
        x = c + form_row(terms, dk, p)  # the quantity when v = 0 ...
        for a, v in zip(row, v_star, strict=True):
            x += a * v  # ... plus (P v*)_q
        if not lo <= x <= hi:
            return False  # also for a NaN
    return True


# -- an independent build of the per-sample QP ----------------------------------------


def at(sig, tau):
    """sig(tau) with the conventions of docs/conventions.md: 0 before t = 0, held beyond T."""
    if tau < 0:
        return 0.0
    return sig[min(tau, sig.size - 1)]


def window(sig, first, count):
    return np.array([at(sig, first + i) for i in range(count)])


class Reference:
    """u(t, k) of the constrained law, from the design's matrices and stored signals."""

    def __init__(self, design, ref, cons):
        self.d, self.ref, self.c = design, ref, cons
        self.cascade = hasattr(design, "Pi")

    def free(self, j, t, cur, prev):
        pred = self.d.predictors[j]
        last = j == len(self.d.predictors) - 1
        s, r = pred.shift, pred.x_shift
        dk_w = cur.y[j] - prev.y[j] if self.cascade else cur.y[0] - prev.y[0]
        w = window(dk_w, t + s - pred.n_w_past, pred.n_w_past)
        nx = pred.n_x_past
        first = t + r - nx
        if last or not self.cascade:
            dku = cur.u - prev.u
            x = np.array([at(dku, first + i) - at(dku, first + i - 1) for i in range(nx)])
        else:
            x = window(cur.y[j + 1] - prev.y[j + 1], first, nx)
        return pred.Fx @ x + pred.Fw @ w

    def problem(self, t, cur, prev):
        d, c = self.d, self.c
        N, M, T = d.N, d.M, self.ref.size - 1
        e = window(self.ref, t + 1, N) - window(prev.y[0], t + 1, N)
        if self.cascade:
            S = d.stages
            P = (d.weights.Q, *d.P)
            frees = [self.free(j, t, cur, prev) for j in range(S)]
            bracket = d.Pi[0].T @ d.weights.Q @ e
            for j in range(S):
                bracket -= d.Pi[j].T @ P[j] @ frees[j]
            v_star = d.K @ bracket  # (32)
            GM = d.G1M
            H = GM.T @ P[-1] @ GM + d.weights.S
        else:
            v_star = d.K @ (e - self.free(0, t, cur, prev))  # minimizer of (49)
            GM = d.GM
            H = GM.T @ d.weights.Q @ GM + d.weights.S
        h = c.horizon or M
        rows, rhs = [], []

        def bound(coef, base, time, b):
            lo = b.lower if b.lower.ndim == 0 else b.lower[min(time, T)]
            hi = b.upper if b.upper.ndim == 0 else b.upper[min(time, T)]
            if time > T:
                return
            if np.isfinite(hi):
                rows.append(coef)
                rhs.append(hi - base)
            if np.isfinite(lo):
                rows.append(-coef)
                rhs.append(base - lo)

        dku_last = at(cur.u, t - 1) - at(prev.u, t - 1)
        for j in range(h):
            if c.u is not None:
                coef = np.array([1.0 if i <= j else 0.0 for i in range(M)])
                bound(coef, at(prev.u, t + j) + dku_last, t + j, c.u)
            if c.rate is not None and j < M:
                base = at(prev.u, t + j) - at(prev.u, t + j - 1)
                bound(np.eye(M)[j], base, t + j, c.rate)
        if c.outputs:
            f = frees[S - 1]
            fs = {S - 1: f}
            for i in range(S - 2, -1, -1):
                f = d.predictors[i].G @ f + frees[i]
                fs[i] = f
            for i, b in c.outputs:
                pred_rows = d.Pi[i] @ GM
                s = d.predictors[i].shift
                for j in range(h):
                    base = at(prev.y[i], t + s + j) + fs[i][j]
                    bound(pred_rows[j], base, t + s + j, b)
        A = np.array(rows).reshape(-1, M)
        return H, v_star, A, np.array(rhs)

    def u(self, t, cur, prev):
        H, v_star, A, b = self.problem(t, cur, prev)
        base = at(cur.u, t - 1) + at(prev.u, t) - at(prev.u, t - 1)
        if np.all(A @ v_star <= b):
            return base + v_star[0], False
        # quadprog: min ½ x'Gx - a'x  s.t.  C'x >= b
        v = quadprog.solve_qp(H, H @ v_star, -A.T, -b)[0]
        Hs = H / np.abs(H).max()  # scaled: SLSQP's line search likes O(1) costs
        slsqp = minimize(
            lambda x: 0.5 * (x - v_star) @ Hs @ (x - v_star),
            np.zeros_like(v_star),
            jac=lambda x: Hs @ (x - v_star),
            constraints=[{"type": "ineq", "fun": lambda x: b - A @ x, "jac": lambda x: -A}],
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        )
        # SLSQP may stop with "positive directional derivative" at the optimum: its
        # point is checked, not its flag.
        assert np.all(A @ slsqp.x - b <= 1e-7 * (1 + np.abs(b)))
        assert np.allclose(slsqp.x, v, rtol=1e-5, atol=1e-6 * (1 + np.abs(v).max()))
        return base + v[0], True


def run_checked(ctrl, plant, dist, cons):
    """Run batches sample by sample; at each sample compare with the independent QP."""
    ref = Reference(ctrl.design, ctrl.reference, cons)
    solved, worst = 0, 0.0
    us = []
    for j in range(dist.batches):
        ctrl.start_batch()
        plant.start_batch()
        row = []
        for t in range(ctrl.T + 1):
            dt = dist.d[:, j, t]
            y = plant.measure(dt)
            u = ctrl.step(y)
            expected, qp = ref.u(t, ctrl.current, ctrl.memory)
            assert ctrl.constraint_status[t] in (ConstraintStatus.FREE, ConstraintStatus.SOLVED)
            assert qp == (ctrl.constraint_status[t] == ConstraintStatus.SOLVED)
            worst = max(worst, abs(u - expected) / (1 + abs(expected)))
            solved += qp
            ctrl.observe_inner(plant.apply(u, dt))
            row.append(u)
        ctrl.end_batch()
        us.append(row)
    return np.array(us), solved, worst


# -- validation -----------------------------------------------------------------------


class TestBounds:
    def test_defaults_are_unbounded(self):
        b = Bounds()
        assert b.lower == -np.inf and b.upper == np.inf

    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"lower": 2.0, "upper": 1.0}, "lower must be <= upper at every sample"),
            ({"lower": np.nan}, "lower must not be NaN"),
            ({"upper": -np.inf}, "bounds must allow some value"),
            ({"lower": np.inf}, "bounds must allow some value"),
            ({"lower": "a"}, "lower must be a number or a sequence"),
            ({"lower": [[1.0]]}, "lower must be a number or a sequence"),
            ({"lower": [0, 0], "upper": [1, 1, 1]}, "same length, got 2 and 3"),
            ({"lower": [0, 2], "upper": [1, 1]}, "lower > upper at index 1"),
        ],
    )
    def test_rejects(self, kw, match):
        with pytest.raises(DesignError, match=match):
            Bounds(**kw)

    def test_per_sample_length_checked_against_T(self):
        c = Constraints(u=Bounds(upper=np.ones(5)))
        with pytest.raises(DesignError, match=r"bounds of u have 5 values.*T \+ 1 = 11"):
            IntegratedController(paper_design(), PAPER.reference[:11], constraints=c)


class TestConstraintsSpec:
    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"u": (0, 1)}, "u must be Bounds or None, got tuple"),
            ({"rate": 1.0}, "rate must be Bounds or None"),
            ({"outputs": {0: Bounds()}}, "stage indices >= 1"),
            ({"outputs": {"y1": Bounds()}}, "stage indices >= 1"),
            ({"outputs": {1: (0, 1)}}, r"outputs\[1\] must be Bounds"),
            ({"outputs": 3}, "outputs must map stage indices to Bounds"),
            ({"outputs": [(1, Bounds()), (1, Bounds())]}, "names a stage twice"),
            ({"horizon": 0}, "horizon must be an integer >= 1"),
            ({"horizon": 2.0}, "horizon must be an integer >= 1"),
            ({"solver": "nope"}, "solver must be one of the installed QP solvers"),
        ],
    )
    def test_rejects(self, kw, match):
        with pytest.raises(DesignError, match=match):
            Constraints(**kw)

    def test_checked_against_the_design(self):
        ref = PAPER.reference[:11]
        msg = r"outputs names stage 2, but the design models process stages \[0, 1\]"
        with pytest.raises(DesignError, match=msg):
            IntegratedController(
                paper_design(), ref, constraints=Constraints(outputs={2: Bounds(upper=1.0)})
            )
        with pytest.raises(DesignError, match="horizon must be <= N = 5"):
            IntegratedController(paper_design(), ref, constraints=Constraints(horizon=6))
        with pytest.raises(DesignError, match="constraints must be Constraints or None"):
            IntegratedController(paper_design(), ref, constraints={"u": (0, 1)})

    def test_solution1_refuses_output_bounds(self):
        b = PAPER.baseline
        d = design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)
        c = Constraints(u=Bounds(0, 1), outputs={1: Bounds(upper=1.0)})
        with pytest.raises(DesignError, match=r"Solution 1 .* has none"):
            BaselineController(d, PAPER.reference, constraints=c)
        ctrl = BaselineController(d, PAPER.reference, constraints=c.keep_outputs())
        assert ctrl.constraints.outputs == () and ctrl.constraints.u is c.u

    def test_outputs_sorted_tuple(self):
        c = Constraints(outputs={2: Bounds(upper=1.0), 1: Bounds(lower=0.0)})
        assert [i for i, _ in c.outputs] == [1, 2]
        assert Constraints().empty and not c.empty

    def test_keep_outputs_keeps_the_named_stages_only(self):
        # what a two-stage design on a three-stage chain can bound: y_{S-1} = y2 only
        y1, y2 = Bounds(lower=0.0), Bounds(upper=1.0)
        c = Constraints(u=Bounds(0, 1), outputs={1: y1, 2: y2}, horizon=2)
        kept = c.keep_outputs((2,))
        assert kept.outputs == ((2, y2),)
        assert (kept.u, kept.horizon, kept.solver) == (c.u, 2, c.solver)
        assert c.keep_outputs().outputs == ()


# -- inactive: the closed form, bit for bit -------------------------------------------


def controllers_s2():
    b = PAPER.baseline
    base = design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)
    return [
        (IntegratedController, paper_design(), {}),
        (LoopController, paper_design(), {}),
        (BaselineController, base, {}),
    ]


class TestInactive:
    @pytest.mark.parametrize("case", range(3))
    def test_loose_bounds_give_the_closed_form_exactly(self, case, monkeypatch):
        cls, design, kw = controllers_s2()[case]
        T = 60
        ref = PAPER.reference[70 : 70 + T + 1]
        plant = CascadePlant(PAPER.model)  # Solution 1 is unstable on the paper's plant
        dist = Disturbances.draw(PAPER.disturbances, 3, T, seed=4)
        calls = []
        real = constraints_module.ConstrainedMove._qp  # every solve goes through it
        monkeypatch.setattr(
            constraints_module.ConstrainedMove,
            "_qp",
            lambda self, *a: calls.append(1) or real(self, *a),
        )
        loose = Constraints(u=Bounds(-1e6, 1e6), rate=Bounds(-1e6, 1e6))
        if cls is not BaselineController:
            loose = Constraints(u=loose.u, rate=loose.rate, outputs={1: Bounds(-1e6, 1e6)})
        # the same step-by-step closed form (unconstrained, simulate would compile it)
        free = simulate(cls(design, ref, **kw), plant, dist, engine="python")
        ctrl = cls(design, ref, constraints=loose, **kw)
        bounded = simulate(ctrl, plant, dist, engine="python")  # the step-by-step path
        assert np.array_equal(bounded.u, free.u)  # bit for bit
        assert np.array_equal(bounded.y, free.y)
        assert not calls  # the solver is skipped when the closed form is feasible
        assert np.all(bounded.constraint_status == ConstraintStatus.FREE)

    def test_flags_keep_their_types(self):
        # replaced is a bool mask and constraint_status int8 codes (their docstrings), with
        # and without constraints, read-only
        design, T = paper_design(), 20
        ref = PAPER.reference[70 : 70 + T + 1]
        dist = Disturbances.draw(PAPER.disturbances, 1, T, seed=4)
        for cons in (None, Constraints(u=Bounds(-1e6, 1e6))):
            ctrl = IntegratedController(design, ref, constraints=cons)
            simulate(ctrl, CascadePlant(PAPER.model), dist, engine="python")
            assert ctrl.replaced.dtype == bool and ctrl.constraint_status.dtype == np.int8
            assert not ctrl.replaced.flags.writeable and not ctrl.constraint_status.flags.writeable

    def test_three_stages_inactive(self):
        d = chain3_design()
        T = 40
        ref = step_ref(T, 1.0, 2.0)
        dist = Disturbances.zeros(2, T, stages=3)
        plant = CascadePlant(chain3_plant())
        free = simulate(IntegratedController(d, ref), plant, dist, engine="python")  # bit for bit
        c = Constraints(u=Bounds(-1e3, 1e3), outputs={1: Bounds(-1e3, 1e3), 2: Bounds(upper=1e3)})
        bounded = simulate(
            IntegratedController(d, ref, constraints=c), plant, dist, engine="python"
        )
        assert np.array_equal(bounded.u, free.u)

    def test_one_sided_and_per_sample_bounds_inactive(self, monkeypatch):
        # sides that are infinite at every sample are not compared, sides infinite at some
        # samples are: loose bounds of both kinds leave the closed form bit for bit, with
        # no solve
        calls = []
        real = constraints_module.ConstrainedMove._qp
        monkeypatch.setattr(
            constraints_module.ConstrainedMove, "_qp", lambda s, *a: calls.append(1) or real(s, *a)
        )
        T = 40
        ref = PAPER.reference[70 : 70 + T + 1]
        dist = Disturbances.draw(PAPER.disturbances, 3, T, seed=5)
        plant = CascadePlant(PAPER.model)
        free = simulate(IntegratedController(paper_design(), ref), plant, dist, engine="python")
        lower = np.where(np.arange(T + 1) % 3 == 0, -np.inf, -1e4)  # -inf at some samples
        cons = Constraints(
            u=Bounds(upper=1e4), rate=Bounds(lower=-1e4), outputs={1: Bounds(lower, 1e4)}
        )
        ctrl = IntegratedController(paper_design(), ref, constraints=cons)
        assert " <= b" in ctrl._bounded.move.check_source  # the generated test is in use
        assert ctrl._bounded.sample is ctrl._bounded.move.sample  # law and check in one
        bounded = simulate(ctrl, plant, dist, engine="python")
        assert np.array_equal(bounded.u, free.u) and not calls
        assert np.all(bounded.constraint_status == ConstraintStatus.FREE)

    def test_empty_constraints_are_no_constraints(self):
        ctrl = IntegratedController(paper_design(), PAPER.reference, constraints=Constraints())
        assert ctrl.constraints is None


# -- active: every bound met, the same QP solved independently ------------------------


class TestActive:
    def test_paper_plant_u_rate_y1(self):
        # Mismatched plant and noise (the paper's): u, Δt u hard; y1 bounded on the
        # prediction. Bounds chosen active in many samples but always feasible.
        T = 80
        ref = PAPER.reference[60 : 60 + T + 1]
        cons = Constraints(u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), horizon=3)
        ctrl = IntegratedController(paper_design(), ref, constraints=cons)
        dist = Disturbances.draw(PAPER.disturbances, 4, T, seed=1)
        us, solved, worst = run_checked(ctrl, CascadePlant(PAPER.plant), dist, cons)
        assert solved > 40  # the test is not vacuous: the QP was needed often
        assert worst < 1e-9
        assert us.max() <= 13.0 + TOL and us.min() >= -3.0 - TOL
        rate = np.diff(np.concatenate([np.zeros((us.shape[0], 1)), us], axis=1), axis=1)
        assert np.abs(rate).max() <= 2.5 + TOL

    def test_model_plant_y1_bound_is_met(self):
        # Plant = model, no disturbance: the first predicted y1(t) is exact, so the
        # measured y1 meets its bound (to 1e-9) at every sample.
        T = 60
        ref = step_ref(T, 100.0, 150.0)
        cons = Constraints(u=Bounds(-1.0, 6.0), outputs={1: Bounds(-2.0, 9.0)})
        ctrl = IntegratedController(paper_design(), ref, constraints=cons)
        dist = Disturbances.zeros(4, T)
        plant = CascadePlant(PAPER.model)
        us, solved, worst = run_checked(ctrl, plant, dist, cons)
        assert solved > 20 and worst < 1e-9
        res = simulate(IntegratedController(paper_design(), ref, constraints=cons), plant, dist)
        assert res.y1.max() <= 9.0 + TOL and res.y1.min() >= -2.0 - TOL
        assert np.array_equal(res.u, us)

    def test_loop_form_equals_integrated_under_constraints(self):
        T = 80
        ref = PAPER.reference[60 : 60 + T + 1]
        cons = Constraints(
            u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), outputs={1: Bounds(upper=35)}
        )
        dist = Disturbances.draw(PAPER.disturbances, 5, T, seed=2)
        plant = CascadePlant(PAPER.plant)
        a = simulate(IntegratedController(paper_design(), ref, constraints=cons), plant, dist)
        b = simulate(LoopController(paper_design(), ref, constraints=cons), plant, dist)
        assert np.any(a.constraint_status == ConstraintStatus.SOLVED)
        assert np.max(np.abs(a.u - b.u)) <= 1e-9 * np.max(np.abs(a.u))

    @pytest.mark.parametrize("M", [1, 2, 3])
    def test_three_stages(self, M):
        d = chain3_design(M)
        T = 50
        ref = step_ref(T, 1.0, 2.5)
        cons = Constraints(
            u=Bounds(-0.005, 0.12),
            rate=Bounds(-0.03, 0.03),
            outputs={1: Bounds(upper=0.7), 2: Bounds(0.0, 0.3)},
            horizon=min(M + 1, d.N),
        )
        ctrl = IntegratedController(d, ref, constraints=cons)
        dist = Disturbances.zeros(3, T, stages=3)
        plant = CascadePlant(chain3())  # plant = model: predicted y1(t+1), y2(t) exact
        us, solved, worst = run_checked(ctrl, plant, dist, cons)
        assert solved > 10 and worst < 1e-9
        res = simulate(IntegratedController(d, ref, constraints=cons), plant, dist)
        assert us.max() <= 0.12 + TOL and us.min() >= -0.005 - TOL
        assert res.y[1].max() <= 0.7 + TOL
        assert res.y[2].max() <= 0.3 + TOL and res.y[2].min() >= 0.0 - TOL

    def test_solution1_u_and_rate(self):
        b = PAPER.baseline
        d = design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)
        T = 60
        ref = step_ref(T, 100.0, 150.0)
        cons = Constraints(u=Bounds(-3.0, 9.0), rate=Bounds(-3.0, 3.0), horizon=2)
        ctrl = BaselineController(d, ref, constraints=cons)
        dist = Disturbances.draw(PAPER.disturbances, 3, T, seed=5)
        us, solved, worst = run_checked(ctrl, CascadePlant(PAPER.model), dist, cons)
        assert solved > 10 and worst < 1e-9
        assert us.max() <= 9.0 + TOL and us.min() >= -3.0 - TOL
        assert np.abs(np.diff(us, axis=1)).max() <= 3.0 + TOL

    def test_time_varying_bounds(self):
        T = 40
        ref = step_ref(T, 100.0, 150.0)
        upper = np.where(np.arange(T + 1) < 25, 3.0, 5.0)
        cons = Constraints(u=Bounds(upper=upper))
        res = simulate(
            IntegratedController(paper_design(), ref, constraints=cons),
            CascadePlant(PAPER.model),
            Disturbances.zeros(3, T),
        )
        assert np.all(res.u <= upper + TOL)
        assert np.any(np.isclose(res.u, upper))  # active somewhere

    def test_quadprog_solver_gives_the_same(self):
        T = 40
        ref = step_ref(T, 100.0, 150.0)
        kw = {"u": Bounds(-1, 6), "rate": Bounds(-2, 2)}
        dist = Disturbances.zeros(3, T)
        plant = CascadePlant(PAPER.plant)
        runs = [
            simulate(
                IntegratedController(paper_design(), ref, constraints=Constraints(**kw, solver=s)),
                plant,
                dist,
            )
            for s in ("daqp", "quadprog")
        ]
        assert np.max(np.abs(runs[0].u - runs[1].u)) < 1e-9


# -- infeasible: documented fallback, never a crash -----------------------------------


class TestInfeasible:
    def test_unreachable_output_bound_is_dropped(self):
        T = 30
        ref = step_ref(T, 100.0, 150.0)
        cons = Constraints(u=Bounds(-10, 30), outputs={1: Bounds(upper=-1e3)})  # unreachable
        res = simulate(
            IntegratedController(paper_design(), ref, constraints=cons),
            CascadePlant(PAPER.plant),
            Disturbances.zeros(2, T),
        )
        assert np.all(np.isfinite(res.u))
        assert np.all(res.constraint_status >= ConstraintStatus.OUTPUTS_DROPPED)
        assert np.all(res.constraint_status <= ConstraintStatus.RATE_DROPPED)
        assert res.u.max() <= 30 + TOL and res.u.min() >= -10 - TOL  # input bounds kept

    def test_rate_too_slow_for_a_jump_of_the_bounds(self):
        # u must jump from [0, 1] to [5, 6] at t = 10 with |Δt u| <= 0.5: the rate
        # bound is given up there, the input bound kept.
        T = 20
        t = np.arange(T + 1)
        lower, upper = np.where(t < 10, 0.0, 5.0), np.where(t < 10, 1.0, 6.0)
        cons = Constraints(u=Bounds(lower, upper), rate=Bounds(-0.5, 0.5), horizon=1)
        res = simulate(
            IntegratedController(paper_design(), np.full(T + 1, 50.0), constraints=cons),
            CascadePlant(PAPER.model),
            Disturbances.zeros(1, T),
        )
        assert res.constraint_status[0, 10] == ConstraintStatus.RATE_DROPPED
        assert np.all(res.u[0] >= lower - TOL) and np.all(res.u[0] <= upper + TOL)

    def test_clipped_when_input_bounds_beyond_M_conflict(self):
        # M = 1, horizon 2: u(t+1) = u(t) in batch 1 (no moves beyond M), but the
        # bounds at t = 9 and t = 10 do not overlap: even the input bounds are
        # infeasible, and the closed-form u(9) is clipped to [0.1, 0.2].
        d = design_cascade(PAPER.model, 5, 1, 1.0, 10.0, 100.0)
        T = 20
        t = np.arange(T + 1)
        lower, upper = np.where(t < 10, 0.1, 5.0), np.where(t < 10, 0.2, 6.0)
        cons = Constraints(u=Bounds(lower, upper), horizon=2)
        ref = np.full(T + 1, 50.0)
        ctrl = IntegratedController(d, ref, constraints=cons)
        check = Reference(d, ref, cons)
        plant = CascadePlant(PAPER.model)
        ctrl.start_batch()
        plant.start_batch()
        for t in range(T + 1):
            u = ctrl.step(plant.measure(np.zeros(2)))
            if t == 9:
                _, v_star, _, _ = check.problem(t, ctrl.current, ctrl.memory)
                free = ctrl.current.u[8] + v_star[0]  # batch 0 is zero: (34)
                assert ctrl.constraint_status[9] == ConstraintStatus.CLIPPED
                assert free > 0.2  # the clipping is needed
                assert abs(u - min(max(free, 0.1), 0.2)) < 1e-12
            ctrl.observe_inner(plant.apply(u, np.zeros(2)))
            assert lower[t] - TOL <= u <= upper[t] + TOL
        assert np.all(ctrl.constraint_status[:9] <= ConstraintStatus.SOLVED)


# -- saturation and anti-windup -------------------------------------------------------


class Recording(SaturatingPlant):
    """A saturating actuator that also keeps what the controller asked for."""

    def start_batch(self):
        super().start_batch()
        self.asked = []

    def apply(self, u, d):
        self.asked.append(u)
        return super().apply(u, d)


def saturated_runs(make, plant_model, S, K=25, T=60, limit=0.3):
    """Campaigns with and without applied-input feedback; the commanded inputs."""
    out = {}
    for feedback in (True, False):
        ctrl = make()
        plant = Recording(CascadePlant(plant_model), upper=limit)
        asked = []
        stored = []
        for _ in range(K):
            res = simulate(
                ctrl, plant, Disturbances.zeros(1, T, stages=S), feedback_applied=feedback
            )
            asked.append(plant.asked)
            stored.append(res.u[0])
        out[feedback] = (ctrl, np.array(asked), np.array(stored))
    return out


class TestSaturation:
    @pytest.mark.parametrize("kind", ["integrated", "loops", "baseline", "three-stage"])
    def test_no_windup_with_applied_feedback(self, kind):
        # The reference needs more input than the actuator gives: y_r = 400 needs
        # u = 0.4 in steady state (gain 200 * 5 = 1000 of (46)-(47); 34 for the chain,
        # y_r = 4 needs 0.118), the actuator stops at 0.3 (0.08): the error never vanishes.
        T = 60
        b = PAPER.baseline
        if kind == "three-stage":
            ref, model, S, limit = step_ref(T, 1.0, 4.0), chain3(), 3, 0.08
            make = lambda: IntegratedController(chain3_design(), ref)  # noqa: E731
        else:
            ref, model, S, limit = step_ref(T, 100.0, 400.0), PAPER.model, 2, 0.3
            if kind == "baseline":
                d = design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)
                make = lambda: BaselineController(d, ref)  # noqa: E731
            else:
                cls = IntegratedController if kind == "integrated" else LoopController
                make = lambda: cls(paper_design(), ref)  # noqa: E731
        runs = saturated_runs(make, model, S, T=T, limit=limit)
        ctrl, asked, stored = runs[True]
        naive, asked_naive, stored_naive = runs[False]
        # With feedback the memory is the applied input: never beyond the limit ...
        assert ctrl.memory.u.max() <= limit
        assert stored.max() <= limit
        # ... and what the controller asks for stays near it: it does not grow with k.
        excess = asked.max(axis=1) - limit
        assert excess[-1] <= 1.1 * excess[5]
        # The naive controller integrates the clipped part along k: it winds up, by
        # about the same amount every batch.
        naive_excess = asked_naive.max(axis=1) - limit
        assert naive.memory.u.max() > 100 * limit
        assert stored_naive[-1].max() > stored_naive[5].max() > limit  # drifting away
        assert np.all(np.diff(naive_excess[5:]) > 0.5 * naive_excess[1] / 2)
        assert naive_excess[-1] > 100 * excess[-1]

    def test_loop_form_equals_integrated_when_saturated(self):
        T = 60
        ref = step_ref(T, 100.0, 400.0)
        dist = Disturbances.draw(PAPER.disturbances, 8, T, seed=3)
        runs = []
        for cls in (IntegratedController, LoopController):
            plant = SaturatingPlant(CascadePlant(PAPER.plant), lower=-5.0, upper=20.0, rate=3.0)
            runs.append(simulate(cls(paper_design(), ref), plant, dist))
        assert np.max(np.abs(runs[0].u - runs[1].u)) <= 1e-9 * np.max(np.abs(runs[0].u))
        assert runs[0].u.max() <= 20.0

    def test_recovers_when_the_limit_is_lifted(self):
        # After 15 saturated batches the actuator is repaired: with feedback the next
        # batch tracks about as well as a fresh controller's first batch; the naive
        # memory's wound-up input drives y0 far beyond the reference.
        T = 60
        ref = step_ref(T, 100.0, 400.0)
        plant = CascadePlant(PAPER.model)
        fresh = simulate(IntegratedController(paper_design(), ref), plant, Disturbances.zeros(1, T))
        after = {}
        for feedback in (True, False):
            ctrl = IntegratedController(paper_design(), ref)
            sat = SaturatingPlant(plant, upper=0.3)
            simulate(ctrl, sat, Disturbances.zeros(15, T), feedback_applied=feedback)
            after[feedback] = simulate(ctrl, plant, Disturbances.zeros(1, T))
        assert after[True].sae[0] < 2 * fresh.sae[0]
        assert after[False].sae[0] > 20 * after[True].sae[0]
        assert after[False].y0.max() > 10 * ref.max()

    def test_report_applied_order_and_value(self):
        ctrl = IntegratedController(paper_design(), PAPER.reference[:5])
        with pytest.raises(Exception, match="report_applied"):
            ctrl.report_applied(0.0)
        ctrl.start_batch()
        with pytest.raises(Exception, match="report_applied"):
            ctrl.report_applied(0.0)
        ctrl.step(0.0)
        with pytest.raises(SimulationError, match=r"applied u\(t=0, k=1\) is nan"):
            ctrl.report_applied(np.nan)
        ctrl.report_applied(0.25)
        assert ctrl.current.u[0] == 0.25
        with pytest.raises(SimulationError, match=r"applied u\(t=0, k=1\) must be a number"):
            ctrl.observe_inner(1.0, applied_u="x")
        assert ctrl.current.u[0] == 0.25 and ctrl.current.y1[0] == 0.0

    def test_saturating_plant_validation(self):
        plant = CascadePlant(PAPER.model)
        with pytest.raises(SimulationError, match="need lower < upper and rate > 0"):
            SaturatingPlant(plant, lower=1.0, upper=0.0)
        with pytest.raises(SimulationError, match="rate > 0"):
            SaturatingPlant(plant, rate=0.0)
        with pytest.raises(SimulationError, match="upper must be a number"):
            SaturatingPlant(plant, upper=np.nan)
        with pytest.raises(SimulationError, match="plant must be a BatchPlant"):
            SaturatingPlant(object())

    def test_saturating_plant_clips_level_then_rate(self):
        sat = SaturatingPlant(CascadePlant(PAPER.model), lower=-1.0, upper=2.0, rate=0.5)
        sat.start_batch()
        got = []
        for u in (5.0, 5.0, 5.0, 5.0, 5.0, -5.0):
            sat.measure(np.zeros(2))
            sat.apply(u, np.zeros(2))
            got.append(sat.applied_input)
        # rate 0.5 per sample from rest, then the level 2.0, then down by 0.5
        assert got == [0.5, 1.0, 1.5, 2.0, 2.0, 1.5]


# -- the [constraints] table of scenario files ----------------------------------------


def paper_dict(**tables):
    data = PAPER.to_dict()
    data["batches"] = 3
    data.update(tables)
    return data


class TestScenarioTable:
    def test_parsed_and_applied(self):
        from cascade_ilc.scenarios import make_controller, run_scenario, scenario_from_dict

        table = {
            "horizon": 3,
            "u": {"lower": -3, "upper": 13.0},
            "rate": {"upper": 2.5, "lower": -2.5},
            "y1": {"upper": 35},
        }
        sc = scenario_from_dict(paper_dict(constraints=table, solutions=["solution1", "solution2"]))
        c = sc.constraints
        assert c.horizon == 3 and float(c.u.upper) == 13.0 and float(c.rate.lower) == -2.5
        assert [i for i, _ in c.outputs] == [1]
        assert make_controller(sc, "solution1").constraints.outputs == ()  # inputs only
        assert make_controller(sc, "solution2").constraints.outputs == c.outputs
        res = run_scenario(sc)["solution2"]
        assert res.u.max() <= 13.0 + TOL and res.u.min() >= -3.0 - TOL
        assert np.any(res.constraint_status == ConstraintStatus.SOLVED)
        again = scenario_from_dict(sc.to_dict())
        assert again.constraints.horizon == 3
        assert np.array_equal(again.constraints.u.upper, c.u.upper)
        assert again.constraints.rate.lower == c.rate.lower

    def test_per_sample_bounds(self):
        from cascade_ilc.scenarios import scenario_from_dict

        upper = [20.0] * 100 + [30.0] * 101
        sc = scenario_from_dict(paper_dict(constraints={"u": {"upper": upper}}))
        assert np.array_equal(sc.constraints.u.upper, upper)

    @pytest.mark.parametrize(
        ("table", "match"),
        [
            ({"y2": {"upper": 1}}, r"unknown key 'constraints.y2'"),
            ({"u": {"upper": "a"}}, r"constraints.u.upper must be a number"),
            ({"u": {"upper": [1, 2]}}, r"constraints.u.upper must be a number or T \+ 1 = 201"),
            ({"u": {"lower": 2, "upper": 1}}, r"constraints.u: lower must be <= upper"),
            ({"u": {"max": 1}}, r"unknown key 'constraints.u.max'"),
            ({"u": 3}, r"constraints.u must be a table"),
            ({"horizon": 0}, r"constraints.horizon must be an integer >= 1"),
            ({"horizon": 9}, r"constraints: horizon must be <= N = 5"),
            ({"solver": "nope"}, r"constraints: solver must be one of the installed"),
        ],
    )
    def test_bad_tables(self, table, match):
        from cascade_ilc.exceptions import ScenarioError
        from cascade_ilc.scenarios import scenario_from_dict

        with pytest.raises(ScenarioError, match=match):
            scenario_from_dict(paper_dict(constraints=table))


class TestObservedStages:
    def test_two_stage_design_on_a_three_stage_chain(self):
        # Designed on Cascade.observed((0, 2)): y1 is not modelled, y2 is the design's
        # inner stage. A bound on y2 applies and is met (plant = model, the first
        # predicted sample y2(t) exact); a bound on y1 is refused.
        from cascade_ilc.faults import FaultPolicy

        chain = chain3()
        d = design_cascade(chain.observed((0, 2)), 6, 2, alpha=1.0, beta=2.0, gamma=20.0)
        T = 50
        ref = step_ref(T, 1.0, 2.5)
        with pytest.raises(DesignError, match=r"outputs names stage 1.*process stages \[0, 2\]"):
            IntegratedController(
                d, ref, observed=(0, 2), constraints=Constraints(outputs={1: Bounds(upper=1)})
            )
        cons = Constraints(u=Bounds(upper=0.12), outputs={2: Bounds(upper=0.3)})
        ctrl = IntegratedController(
            d, ref, observed=(0, 2), constraints=cons, faults=FaultPolicy("predict")
        )
        res = simulate(ctrl, CascadePlant(chain), Disturbances.zeros(3, T, stages=3))
        assert np.any(res.constraint_status == ConstraintStatus.SOLVED)
        assert res.u.max() <= 0.12 + TOL and res.y[2].max() <= 0.3 + TOL
        # y1 is not in the design: a lost y1 is held
        ctrl.start_batch()
        ctrl.step([1.0, 2.0])
        ctrl.observe_inner(0.1)
        ctrl.step([1.5, np.nan])
        assert ctrl.current.y[1, 1] == 2.0 and ctrl.replaced[1, 1]


def test_loop_form_equals_integrated_three_stages_constrained_and_saturated():
    # S + 1 = 4 loops; c(t) takes up both the QP's and the actuator's changes.
    T = 50
    ref = step_ref(T, 1.0, 4.0)
    cons = Constraints(rate=Bounds(-0.02, 0.02), outputs={2: Bounds(upper=0.3)})
    runs = []
    for cls in (IntegratedController, LoopController):
        plant = SaturatingPlant(CascadePlant(chain3_plant()), upper=0.1)
        runs.append(
            simulate(
                cls(chain3_design(), ref, constraints=cons),
                plant,
                Disturbances.zeros(6, T, stages=3),
            )
        )
    assert np.any(runs[0].constraint_status == ConstraintStatus.SOLVED)
    assert runs[0].u.max() <= 0.1
    assert np.max(np.abs(runs[0].u - runs[1].u)) <= 1e-9 * np.max(np.abs(runs[0].u))


# -- property: any bounds, any model: finite inputs that meet the hard bounds ---------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    M=st.integers(1, 3),
    width=st.floats(0.01, 50.0),
    rate=st.one_of(st.none(), st.floats(0.001, 10.0)),
    y1_upper=st.one_of(st.none(), st.floats(-100.0, 100.0)),
    horizon=st.integers(1, 4),
)
def test_any_bounds_never_crash(seed, M, width, rate, y1_upper, horizon):
    rng = np.random.default_rng(seed)
    a0 = np.poly(rng.uniform(-0.9, 0.9, size=rng.integers(1, 3)))
    b0 = np.concatenate([[0.0], rng.uniform(0.1, 1.0, size=rng.integers(1, 3))])
    a1 = np.atleast_1d(np.poly(rng.uniform(-0.9, 0.9, size=rng.integers(0, 3))))
    b1 = rng.uniform(0.2, 1.0, size=rng.integers(1, 3))
    model = Cascade.of(SubProcess(a0, b0), SubProcess(a1, b1))
    d = design_cascade(model, 5, M, alpha=1.0, beta=rng.uniform(0, 5), gamma=rng.uniform(0.1, 10))
    lo = rng.uniform(-width, 0.0)
    cons = Constraints(
        u=Bounds(lo, lo + width),
        rate=None if rate is None else Bounds(-rate, rate),
        outputs={} if y1_upper is None else {1: Bounds(upper=y1_upper)},
        horizon=horizon,
    )
    T = 30
    ref = rng.uniform(-20, 20) * (np.arange(T + 1) >= 10)
    dist = Disturbances.draw(PAPER.disturbances, 2, T, seed=seed)
    res = simulate(IntegratedController(d, ref, constraints=cons), CascadePlant(model), dist)
    assert np.all(np.isfinite(res.u))
    assert np.all(res.u >= lo - TOL * (1 + width)) and np.all(
        res.u <= lo + width + TOL * (1 + width)
    )
    if rate is not None:
        du = np.diff(np.concatenate([np.zeros((2, 1)), res.u], axis=1), axis=1)
        kept = res.constraint_status <= ConstraintStatus.OUTPUTS_DROPPED
        assert np.all(np.abs(du[kept]) <= rate + TOL * (1 + rate))


def test_loop_form_with_recorded_batch0_under_saturation():
    # c(t) starts from what (38) cannot explain of batch 0, then takes up the clipping.
    from cascade_ilc.controllers import BatchRecord

    T = 40
    ref = step_ref(T, 100.0, 400.0)
    rng = np.random.default_rng(0)
    batch0 = BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1))
    runs = []
    for cls in (IntegratedController, LoopController):
        plant = SaturatingPlant(CascadePlant(PAPER.plant), lower=-1.0, upper=0.35)
        ctrl = cls(paper_design(), ref, initial_batch=batch0)
        runs.append(simulate(ctrl, plant, Disturbances.zeros(6, T)))
    assert runs[0].u.max() <= 0.35
    assert np.max(np.abs(runs[0].u - runs[1].u)) <= 1e-9 * np.max(np.abs(runs[0].u))


class TestQuantityForms:
    """ConstrainedMove on its own: N = M = 1 and one input bound, checked by hand."""

    def test_one_move_is_a_clip(self):
        from cascade_ilc.constraints import ConstrainedMove
        from cascade_ilc.law import StepLaw

        model = Cascade.of(SubProcess([1, -0.5], [0, 1]), SubProcess([1, -0.8], [1]))
        d = design_cascade(model, 1, 1)
        T, pad = 3, 4
        move = ConstrainedMove(Constraints(u=Bounds(-1.0, 1.0)), d, T, (0, 1), u_row=2)
        prev = np.zeros((3, pad + T + 1))
        prev[2, pad:] = [0.2, 0.4, 0.6, 0.8]  # u(., k-1)
        e = np.array([0.0, 1.0, 2.0, 3.0, 3.0])  # y_r - y0(., k-1), held beyond T
        move.load(prev, pad)
        step = StepLaw.of(d.law, (0, 1), 2)
        first = step.previous_batch(e, T)
        rng = np.random.default_rng(0)
        for scale in (0.01, 50.0):
            dk = (scale * rng.normal(size=prev.shape)).tolist()
            for t in range(T + 1):
                p = pad + t
                v = first[t] + step.first(dk, p)  # the closed-form move
                # the bounded quantity, by (34): u(t) = u(t, k-1) + Δk u(t-1) + v
                u = prev[2, p] + dk[2][p - 1] + v
                assert feasible(move, t, [v], dk, p) == (-1.0 <= u <= 1.0)
                if not -1.0 <= u <= 1.0:
                    # one variable, H > 0: the QP's answer is the clip of u to [-1, 1]
                    got, status = move.project(t, [v], dk, p)
                    assert status == ConstraintStatus.SOLVED
                    clipped = min(max(u, -1.0), 1.0)
                    assert got[0] == pytest.approx(v + clipped - u, rel=1e-9, abs=1e-9)


class TestWholeBatch:
    """ConstrainedMove.acting: the bound checks over a whole closed-form batch at once."""

    def sample_by_sample(self, move, step, cur, prev, ref, pad):
        """The loops of feasible() at every t, fed as the controller feeds the step."""
        T, N, S = ref.size - 1, step.law.N, cur.shape[0] - 1
        padded = np.zeros((2, cur.shape[0], pad + T + 1))
        padded[0, :, pad:], padded[1, :, pad:] = cur, prev
        dk = (padded[0] - padded[1]).tolist()
        e = np.concatenate([ref - prev[0], np.full(N, ref[-1] - prev[0, -1])])
        previous = step.previous_batch(e, T, every=True)
        move.load(padded[1], pad)
        out = []
        for t in range(T + 1):
            p = pad + t
            first = dk[S][p] - dk[S][p - 1]  # ΔkΔt u(t, k): the applied closed-form move
            v_star = all_moves(step, first, previous[t], dk, p)
            out.append(not feasible(move, t, v_star, dk, p))
        return np.array(out)

    @pytest.mark.parametrize("S", [2, 3])
    @pytest.mark.parametrize("scale", [0.05, 0.3, 3.0])
    def test_equals_the_loops_sample_by_sample(self, S, scale):
        from cascade_ilc.constraints import ConstrainedMove
        from cascade_ilc.law import StepLaw

        d = design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0) if S == 2 else chain3_design()
        T = 30
        outputs = {1: Bounds(-0.5, 0.5)} if S == 2 else {1: Bounds(upper=0.5), 2: Bounds(-0.5)}
        cons = Constraints(u=Bounds(-1.0, 1.0), rate=Bounds(-0.5, 0.5), outputs=outputs, horizon=3)
        move = ConstrainedMove(cons, d, T, tuple(range(S)), u_row=S)
        step = StepLaw.of(d.law, tuple(range(S)), S)
        rng = np.random.default_rng(S)
        prev = rng.normal(scale=0.2, size=(S + 1, T + 1))
        cur = prev + rng.normal(scale=scale, size=prev.shape)
        ref = rng.normal(size=T + 1)
        want = self.sample_by_sample(move, step, cur, prev, ref, pad=12)
        got = move.acting(cur, prev, ref)
        np.testing.assert_array_equal(got, want)
        if scale == 0.3:
            assert want.any() and not want.all()  # both outcomes were checked
        # a margin only adds samples; a huge one marks every sample with a finite bound
        wide = move.acting(cur, prev, ref, margin=1e-3)
        assert np.all(wide >= got)
        assert move.acting(cur, prev, ref, margin=10.0).all()

    def test_solution1_and_not_finite(self):
        from cascade_ilc.constraints import ConstrainedMove
        from cascade_ilc.law import StepLaw

        b = PAPER.baseline
        d = design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)
        T = 20
        cons = Constraints(u=Bounds(-1.0, 1.0), rate=Bounds(upper=0.3))
        move = ConstrainedMove(cons, d, T, (0,), u_row=2)
        step = StepLaw.of(d.law, (0,), 2)
        rng = np.random.default_rng(7)
        prev = rng.normal(scale=0.3, size=(3, T + 1))
        cur = prev + rng.normal(scale=0.2, size=prev.shape)
        ref = rng.normal(size=T + 1)
        want = self.sample_by_sample(move, step, cur, prev, ref, pad=8)
        np.testing.assert_array_equal(move.acting(cur, prev, ref), want)
        assert want.any() and not want.all()
        cur[2, 5] = np.nan  # u(5) not finite: its rate and level are, as in step(), broken
        assert move.acting(cur, prev, ref)[5]


class TestWorkspace:
    """DAQP behind a controller's QP (``constraints._Workspace``) against a fresh solve.

    The reference is :func:`daqp.solve` called afresh with an empty active set (``sense``
    all zeros): the call every QP of a constrained step made before the workspace. Each
    way of reaching DAQP is checked: ``"c"`` (its C API through ctypes, DAQP 0.11.0),
    ``"model"`` (``daqp.Model``) and ``"solve"`` (a fresh ``daqp.solve``, older DAQP).
    """

    C_API = pytest.mark.skipif(
        constraints_module._daqp_c() is None, reason="not a DAQP whose C structs are mirrored"
    )
    PATHS = (pytest.param("c", marks=C_API), "model", "solve")

    @staticmethod
    def problems(seed, count=25):
        """Random small QPs as the constrained step poses them: ``H`` and ``A`` fixed."""
        rng = np.random.default_rng(seed)
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 9))
        B = rng.normal(size=(n, n))
        H = B @ B.T + 0.1 * np.eye(n)  # positive definite
        A = rng.normal(size=(m, n))
        out = []
        for _ in range(count):
            at = A @ rng.normal(size=n)  # a feasible point's rows
            lo = at - rng.uniform(0.0, 1.0, size=m)
            hi = at + rng.uniform(0.0, 1.0, size=m)
            lo[rng.random(m) < 0.3] = -np.inf  # one-sided and free rows
            hi[rng.random(m) < 0.3] = np.inf
            if m > n and rng.random() < 0.3:  # narrow ranges, each around its own point:
                lo = rng.normal(size=m)  # more rows than moves, so mostly infeasible
                hi = lo + 0.01
            out.append((10 * rng.normal(size=n), lo, hi))
        return H, A, out

    @staticmethod
    def cold(H, A, f, lo, hi):
        import daqp

        sense = np.zeros(A.shape[0], dtype=np.intc)
        x, _, flag, _ = daqp.solve(
            H, np.array(f), A, hi, lo, sense, primal_tol=constraints_module.TOLERANCE
        )
        return x if flag > 0 else None

    @C_API
    def test_the_installed_daqp_is_called_directly(self):
        # a DAQP whose structs are mirrored (0.11.0, this repository's environment) is
        # called through its C API, unasked
        ws = constraints_module._Workspace(np.eye(2), np.eye(2))
        assert ws.path == "c"
        np.testing.assert_allclose(ws.solve([-2.0, 0.0], [1.0, 1.0], [-1.0, -1.0]), [1.0, 0.0])

    @pytest.mark.parametrize("path", PATHS)
    @pytest.mark.parametrize("seed", range(12))
    def test_same_as_a_cold_solve_on_random_qps(self, seed, path):
        H, A, problems = self.problems(seed)
        ws = constraints_module._Workspace(H, A, path)
        outcomes = set()
        for f, lo, hi in problems:  # lower <= upper (a ConstrainedMove's rows always are)
            want = self.cold(H, A, f, lo, hi)
            got = ws.solve(f.tolist(), hi.tolist(), lo.tolist())
            assert (got is None) == (want is None)
            if want is not None:
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
            outcomes.add(want is None)
        assert outcomes == {True, False} or A.shape[0] <= A.shape[1]  # m > n: both seen

    @pytest.mark.parametrize("path", PATHS)
    def test_a_solve_does_not_depend_on_the_ones_before(self, path):
        # cold starts: the same problems solved in reverse order give the same moves, bit
        # for bit, whatever the workspace solved before (a warm start would carry its
        # active set over)
        H, A, problems = self.problems(4, count=40)  # 8 rows, 3 moves: both outcomes
        forward = constraints_module._Workspace(H, A, path)
        backward = constraints_module._Workspace(H, A, path)
        one = [forward.solve(f.tolist(), hi.tolist(), lo.tolist()) for f, lo, hi in problems]
        other = [
            backward.solve(f.tolist(), hi.tolist(), lo.tolist()) for f, lo, hi in problems[::-1]
        ][::-1]
        assert one == other
        assert any(v is None for v in one) and any(v is not None for v in one)

    @pytest.mark.parametrize("path", PATHS)
    def test_infeasible_and_degenerate_bounds(self, path):
        # lower == upper on every row (an equality): the QP's answer is A^-1 b exactly
        H, A = np.array([[2.0, 0.5], [0.5, 1.0]]), np.array([[1.0, 0.0], [1.0, 1.0]])
        ws = constraints_module._Workspace(H, A, path)
        v = ws.solve([1.0, -3.0], [0.5, 2.0], [0.5, 2.0])
        np.testing.assert_allclose(v, [0.5, 1.5], rtol=1e-12)  # v0 = 0.5, v0 + v1 = 2
        # lower > upper: None (DAQP itself answers [0.5, 1.5] here, as if the row were
        # an equality at its upper bound)
        assert ws.solve([1.0, -3.0], [0.5, 2.0], [0.6, 2.0]) is None
        # v0 >= 1 and v0 + v1 <= -5: feasible (v1 <= -6)
        assert ws.solve([0.0, 0.0], [np.inf, -5.0], [1.0, -np.inf]) is not None
        # the same row twice with disjoint ranges: infeasible, reported, no exception
        twice = constraints_module._Workspace(H, np.vstack([A[:1], A[:1]]), path)
        assert twice.solve([0.0, 0.0], [1.0, 3.0], [0.0, 2.0]) is None

    @pytest.mark.parametrize("path", PATHS)
    def test_hessian_not_positive_definite_is_no_solution(self, path):
        # H indefinite: DAQP's setup fails (its Cholesky factor), every solve says None
        ws = constraints_module._Workspace(np.diag([1.0, -1.0]), np.eye(2), path)
        assert ws.solve([0.0, 0.0], [1.0, 1.0], [-1.0, -1.0]) is None

    def test_other_daqp_versions_fall_back(self, monkeypatch):
        # the C structs mirrored are DAQP 0.11.0's: another version goes through
        # daqp.Model, and a DAQP without it (before 0.11) through daqp.solve
        from importlib import metadata

        import daqp

        constraints_module._daqp_c.cache_clear()
        monkeypatch.setattr(metadata, "version", lambda name: "0.12.0")
        try:
            assert constraints_module._daqp_c() is None
            assert constraints_module._Workspace(np.eye(2), np.eye(2)).path == "model"
            monkeypatch.delattr(daqp, "Model")
            assert constraints_module._Workspace(np.eye(2), np.eye(2)).path == "solve"
        finally:
            monkeypatch.undo()
            constraints_module._daqp_c.cache_clear()
        installed = metadata.version("daqp") in constraints_module.DAQP_C_VERSIONS
        assert (constraints_module._daqp_c() is not None) == installed  # as before

    @C_API
    @pytest.mark.parametrize("path", ["model", "solve"])
    def test_controllers_equal_on_every_path(self, path, monkeypatch):
        # a constrained run whose QPs go through the fallback equals the one through
        # the C API to 1e-9, status for status: active u, rate and y1 bounds (SOLVED),
        # and an unreachable y1 bound in later samples (OUTPUTS_DROPPED)
        import daqp

        T = 60
        ref = PAPER.reference[60 : 60 + T + 1]
        upper = np.where(np.arange(T + 1) < 45, 35.0, -1e3)  # unreachable from t = 45
        cons = Constraints(
            u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), outputs={1: Bounds(upper=upper)}
        )
        dist = Disturbances.draw(PAPER.disturbances, 3, T, seed=2)

        def run():
            ctrl = IntegratedController(paper_design(), ref, constraints=cons)
            res = simulate(ctrl, CascadePlant(PAPER.plant), dist, engine="python")
            return res, ctrl._bounded.move._workspace.path

        direct, used = run()
        assert used == "c"
        monkeypatch.setattr(constraints_module, "_daqp_c", lambda: None)
        if path == "solve":
            monkeypatch.delattr(daqp, "Model")
        other, used = run()
        assert used == path
        status = direct.constraint_status
        assert np.any(status == ConstraintStatus.SOLVED)
        assert np.any(status == ConstraintStatus.OUTPUTS_DROPPED)
        np.testing.assert_array_equal(other.constraint_status, status)
        assert np.max(np.abs(other.u - direct.u)) <= 1e-9 * np.max(np.abs(direct.u))

    def test_equal_input_bounds_pin_u(self):
        # Bounds(c, c) on u (a degenerate box): with horizon M, u(t..t+M-1) = c fixes every
        # move, so u(t) = c at every sample (the QP's equality rows, solved)
        T = 30
        ref = step_ref(T, 100.0, 150.0)
        cons = Constraints(u=Bounds(4.0, 4.0))
        res = simulate(
            IntegratedController(paper_design(), ref, constraints=cons),
            CascadePlant(PAPER.plant),
            Disturbances.zeros(3, T),
            engine="python",
        )
        np.testing.assert_allclose(res.u, 4.0, rtol=TOL)
        assert np.all(res.constraint_status <= ConstraintStatus.SOLVED)
        assert np.any(res.constraint_status == ConstraintStatus.SOLVED)


class TestGeneratedStep:
    """ConstrainedMove.step (a controller's sample) against plain loops and project()."""

    @pytest.mark.parametrize("S", [2, 3])
    def test_step_equals_the_loops_then_project(self, S):
        # the generated step against feasible() above and v* of matrix_form.all_moves
        from types import SimpleNamespace

        from cascade_ilc.law import StepLaw

        d = design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0) if S == 2 else chain3_design()
        T, pad = 12, 12
        outputs = {1: Bounds(-0.5, 0.5)} if S == 2 else {1: Bounds(upper=0.5), 2: Bounds(-0.5)}
        cons = Constraints(u=Bounds(-1.0, 1.0), rate=Bounds(upper=0.5), outputs=outputs)
        move = constraints_module.ConstrainedMove(cons, d, T, tuple(range(S)), u_row=S)
        step = StepLaw.of(d.law, tuple(range(S)), S)
        rng = np.random.default_rng(S)
        prev = rng.normal(scale=0.3, size=(S + 1, pad + T + 1))
        previous = step.previous_batch(rng.normal(size=T + 1 + d.N), T, every=True)
        move.load(prev, pad, previous)
        statuses = set()
        for t in range(T + 1):
            p = pad + t
            cur = prev + rng.normal(scale=0.05, size=prev.shape)
            mem = SimpleNamespace(
                pad=pad, dk=(cur - prev).tolist(), cl=cur.tolist(), pl=prev.tolist()
            )
            u0 = cur[S, p - 1] + prev[S, p] - prev[S, p - 1]  # (34) without the move
            u_free = u0 + float(rng.normal(scale=0.3))
            move.status[t] = -1
            got = move.step(t, u_free, mem, S)
            v_star = all_moves(step, u_free - u0, previous[t], mem.dk, p)
            if feasible(move, t, v_star, mem.dk, p):  # the closed form, bit for bit
                assert got == u_free and move.status[t] == -1
                statuses.add(ConstraintStatus.FREE)
                continue
            v, status = move.project(t, v_star, mem.dk, p)
            assert move.status[t] == status
            statuses.add(status)
            if status == ConstraintStatus.CLIPPED:
                assert got == move.clip(t, u_free)
            else:  # v* added up in another order than the step's: equal to rounding
                want = u_free if v is None else u0 + v[0]
                assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
        assert {ConstraintStatus.FREE, ConstraintStatus.SOLVED} <= statuses

    @pytest.mark.parametrize("S", [2, 3])
    def test_generated_solve_equals_project(self, S):
        # ConstrainedMove._solve (project() on DAQP's C API, generated) against project()
        # itself, bit for bit: random moves and increments around tight and unreachable
        # bounds give every status, the closed form rounding-only broken included
        d = design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0) if S == 2 else chain3_design()
        T, pad = 30, 12
        t = np.arange(T + 1)
        far = np.where(t % 7 == 3, -50.0, 0.4)  # unreachable at some samples: dropped
        outputs = {1: Bounds(upper=far)} if S == 2 else {1: Bounds(upper=far), 2: Bounds(-0.5)}
        lower = np.select([t % 9 == 4, t % 9 == 5], [-3.0, 2.0], -1.0)  # u from <= -2 to
        upper = np.select([t % 9 == 4, t % 9 == 5], [-2.0, 3.0], 1.0)  # >= 2 in one sample:
        cons = Constraints(  # the rate bound dropped, or u clipped
            u=Bounds(lower, upper), rate=Bounds(-0.5, 0.5), outputs=outputs, horizon=3
        )
        move = constraints_module.ConstrainedMove(cons, d, T, tuple(range(S)), u_row=S)
        if constraints_module._daqp_c() is not None:  # the generated one, else project()
            assert move._solve.__name__ == "solve" and "def solve(" in move.check_source
        rng = np.random.default_rng(S)
        prev = rng.normal(scale=0.3, size=(S + 1, pad + T + 1))
        move.load(prev, pad)
        statuses = set()
        for t in range(T + 1):
            for scale in (0.05, 1.0, 5.0):
                cur = prev + rng.normal(scale=0.05, size=prev.shape)
                dk = (cur - prev).tolist()
                v_star = rng.normal(scale=scale, size=d.law.M).tolist()
                want = move.project(t, v_star, dk, pad + t)
                assert move._solve(t, v_star, dk, pad + t) == want
                statuses.add(want[1])
                if want[1] == ConstraintStatus.SOLVED:  # the moves found, at their bound:
                    v_star = [a + 1e-12 for a in want[0]]  # broken by rounding at most
                    want = move.project(t, v_star, dk, pad + t)
                    assert move._solve(t, v_star, dk, pad + t) == want
                    statuses.add(want[1])
        assert statuses == set(ConstraintStatus), statuses
        inf = [math.inf] + [0.0] * (d.law.M - 1)  # not finite: project() decides (CLIPPED)
        got = move._solve(0, inf, dk, pad)
        assert got == move.project(0, inf, dk, pad) == (None, ConstraintStatus.CLIPPED)

    def test_generated_solve_only_for_daqp(self):
        # another solver (qpsolvers) keeps project() itself, and no DAQP workspace
        cons = Constraints(u=Bounds(-1.0, 1.0), solver="quadprog")
        move = constraints_module.ConstrainedMove(cons, paper_design(), 10)
        assert move._solve == move.project and move._workspace is None
        assert "def solve(" not in move.check_source

    def test_copies_run_on_their_own(self):
        # deepcopy (ensembles) and pickle give a controller whose generated step and
        # solver workspace are its own: the same inputs, statuses kept apart
        import copy
        import pickle

        T = 40
        ref = step_ref(T, 100.0, 150.0)
        cons = Constraints(
            u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), outputs={1: Bounds(upper=35.0)}
        )
        dist = Disturbances.zeros(3, T)
        plant = CascadePlant(PAPER.plant)
        first = IntegratedController(paper_design(), ref, constraints=cons)
        simulate(first, plant, dist, engine="python")  # a workspace set up, statuses set
        copies = [copy.deepcopy(first), pickle.loads(pickle.dumps(first))]
        want = simulate(first, plant, dist, engine="python")
        assert np.any(want.constraint_status == ConstraintStatus.SOLVED)
        for other in copies:
            assert other._bounded.apply is not first._bounded.apply
            got = simulate(other, plant, dist, engine="python")
            np.testing.assert_array_equal(got.u, want.u)
            np.testing.assert_array_equal(got.constraint_status, want.constraint_status)
        first.start_batch()  # resets the original's statuses only
        assert np.any(copies[0].constraint_status != 0)


class TestOneCall:
    """ConstrainedMove.sample: BatchController._law and ConstrainedMove.step in one call."""

    @pytest.mark.parametrize("S", [2, 3])
    def test_sample_equals_law_then_step(self, S):
        from types import SimpleNamespace

        from cascade_ilc.law import StepLaw

        d = design_cascade(PAPER.model, 5, 2, 1.0, 10.0, 100.0) if S == 2 else chain3_design()
        T, pad = 12, 12
        outputs = {1: Bounds(-0.5, 0.5)} if S == 2 else {1: Bounds(upper=0.5), 2: Bounds(-0.5)}
        cons = Constraints(u=Bounds(-1.0, 1.0), rate=Bounds(upper=0.5), outputs=outputs)
        move = constraints_module.ConstrainedMove(cons, d, T, tuple(range(S)), u_row=S)
        twin = constraints_module.ConstrainedMove(cons, d, T, tuple(range(S)), u_row=S)
        step = StepLaw.of(d.law, tuple(range(S)), S)
        rng = np.random.default_rng(S)
        prev = rng.normal(scale=0.3, size=(S + 1, pad + T + 1))
        e = rng.normal(size=T + 1 + d.N)
        first = step.previous_batch(e, T)  # what the controller adds (BatchController._law)
        for m in (move, twin):
            m.load(prev, pad, step.previous_batch(e, T, every=True), first)
        statuses = set()
        for t in range(T + 1):
            p = pad + t
            cur = prev + rng.normal(scale=0.05, size=prev.shape)
            mem = SimpleNamespace(
                pad=pad, dk=(cur - prev).tolist(), cl=cur.tolist(), pl=prev.tolist()
            )
            cu, pu = mem.cl[S], mem.pl[S]
            # BatchController._law, term for term: the closed form the controller applies
            u_free = cu[p - 1] + pu[p] - pu[p - 1] + (first[t] + step.first(mem.dk, p))
            move.status[t] = twin.status[t] = -1
            got = move.sample(t, mem)
            want = twin.step(t, u_free, mem, S)  # the two calls of a controller with its own law
            assert move.status[t] == twin.status[t]
            if move.status[t] == -1:  # every bound met: the closed form, bit for bit
                assert got == u_free
            else:  # v*_0 = u_free - u0 (step) or the law's own (sample): equal to rounding
                assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
            statuses.add(int(move.status[t]))
        assert {-1, ConstraintStatus.SOLVED} <= statuses  # both outcomes were checked

    @pytest.mark.parametrize("S", [2, 3])
    def test_controller_one_call_equals_two(self, S):
        # the bench's active bounds (bench/bench_constraints.py), run with the fused call
        # and with the two calls a controller of its own law makes (sample switched off)
        T = 60
        if S == 2:
            d, plant, ref = paper_design(), CascadePlant(PAPER.plant), step_ref(T, 200.0, 300.0)
            dist = Disturbances.draw(PAPER.disturbances, 4, T, seed=3)
            cons = Constraints(
                u=Bounds(-3.0, 13.0), rate=Bounds(-2.5, 2.5), outputs={1: Bounds(upper=35.0)}
            )
        else:
            d, plant, ref = chain3_design(), CascadePlant(chain3_plant()), step_ref(T, 1.0, 2.5)
            dist = Disturbances.zeros(4, T, stages=3)
            cons = Constraints(
                u=Bounds(-0.005, 0.12),
                rate=Bounds(-0.03, 0.03),
                outputs={1: Bounds(upper=0.7), 2: Bounds(0.0, 0.3)},
            )
        one = IntegratedController(d, ref, constraints=cons)
        two = IntegratedController(d, ref, constraints=cons)
        assert one._bounded.sample is not None
        two._bounded.sample = None
        a = simulate(one, plant, dist, engine="python")
        b = simulate(two, plant, dist, engine="python")
        assert np.any(a.constraint_status == ConstraintStatus.SOLVED)
        assert np.any(a.constraint_status == ConstraintStatus.FREE)
        np.testing.assert_array_equal(a.constraint_status, b.constraint_status)
        np.testing.assert_allclose(a.u, b.u, rtol=TOL, atol=TOL)

    def test_own_law_keeps_two_calls(self):
        # LoopController computes its law itself (the three loops): the move cannot
        cons = Constraints(u=Bounds(-3.0, 13.0))
        assert LoopController(paper_design(), np.ones(5), constraints=cons)._bounded.sample is None
        assert IntegratedController(paper_design(), np.ones(5), constraints=cons)._bounded.sample

    def test_copies_keep_the_one_call(self):
        import copy
        import pickle

        cons = Constraints(u=Bounds(-3.0, 13.0))
        ctrl = IntegratedController(paper_design(), np.ones(5), constraints=cons)
        for other in (copy.deepcopy(ctrl), pickle.loads(pickle.dumps(ctrl))):
            assert other._bounded.sample is other._bounded.move.sample
            assert other._bounded.sample is not ctrl._bounded.sample

    def test_overflowing_input_is_refused(self):
        # as test_controllers.py's unconstrained case: huge measurements make the fused
        # closed form overflow; the step is refused, the controller as if never given y(t)
        import pickle

        ref, cons = PAPER.reference[:6], Constraints(u=Bounds(-1e300, 1e300))
        clean = IntegratedController(paper_design(), ref, constraints=cons)
        faulty = IntegratedController(paper_design(), ref, constraints=cons)
        clean.start_batch()
        faulty.start_batch()
        for t, y in enumerate([1.7e308, -1.7e308, 1.7e308, -1.7e308]):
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
        assert pickle.dumps(faulty) == pickle.dumps(clean)


def test_one_move_and_no_finite_bound_steps_as_unconstrained():
    # M = 1 and Bounds() (no finite side, the documented "no bound"): the generated
    # sample unpacks a one-element row of the bound table (a review found it took the
    # whole row); the moves are those of the unconstrained controller, bit for bit
    design = design_cascade(PAPER.model, 5, 1, 1.0, 10.0, 100.0)
    ref = PAPER.reference
    dist = Disturbances.draw(PAPER.disturbances, 2, ref.size - 1, 3)
    free = simulate(IntegratedController(design, ref), PAPER.plant, dist, engine="python")
    ctrl = IntegratedController(design, ref, constraints=Constraints(u=Bounds()))
    bounded = simulate(ctrl, PAPER.plant, dist, engine="python")
    np.testing.assert_array_equal(bounded.u, free.u)
    assert np.all(bounded.constraint_status == ConstraintStatus.FREE)
