"""Tests of cascade_ilc.faults: bad measurements, replaced samples, aborted batches."""

import pickle

import numpy as np
import pytest

from cascade_ilc.controllers import BaselineController, IntegratedController, LoopController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.exceptions import CallOrderError, SimulationError
from cascade_ilc.faults import BatchAborted, FaultPolicy, OneStepModel, one_step_models
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.simulation import (
    CascadePlant,
    Disturbances,
    FaultyPlant,
    SaturatingPlant,
    SimulationResult,
    simulate,
)

PAPER = paper_scenario()
T = 40
REF = np.where(np.arange(T + 1) < 20, 100.0, 150.0)


def paper_design():
    w = PAPER.design
    return design_cascade(PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma)


def baseline_design():
    b = PAPER.baseline
    return design_baseline(PAPER.model, b.N, b.M, b.alpha, b.gamma)


def chain3():
    return Cascade(
        (
            SubProcess([1, -0.9], [0, 0.5, 0.1]),
            SubProcess([1, -0.7], [0, 0.8]),
            SubProcess([1, -0.5, 0.06], [1, 0.2]),
        )
    )


def chain3_design():
    return design_cascade(chain3(), 6, 2, alpha=1.0, beta=[[2.0], [1.0]], gamma=20.0)


CASES = {
    "integrated": (lambda **kw: IntegratedController(paper_design(), REF, **kw), PAPER.model, 2),
    "loops": (lambda **kw: LoopController(paper_design(), REF, **kw), PAPER.model, 2),
    "baseline": (lambda **kw: BaselineController(baseline_design(), REF, **kw), PAPER.model, 2),
    "three-stage": (
        lambda **kw: IntegratedController(chain3_design(), REF / 100, **kw),
        chain3(),
        3,
    ),
}


def campaign(make, model, S, glitches, K=3, **kw):
    ctrl = make(**kw)
    plant = FaultyPlant(CascadePlant(model), glitches)
    return ctrl, simulate(ctrl, plant, Disturbances.zeros(K, T, stages=S))


# -- the policy object ----------------------------------------------------------------


class TestPolicy:
    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"action": "ignore"}, "action must be one of 'raise', 'predict', 'hold', 'abort'"),
            ({"ranges": {0: (1.0, 0.0)}}, r"ranges\[0\] must be \(lower, upper\) with lower <"),
            ({"ranges": {0: (0.0, np.nan)}}, r"ranges\[0\] must be \(lower, upper\)"),
            ({"ranges": {0: 5.0}}, r"ranges\[0\] must be \(lower, upper\)"),
            ({"ranges": {-1: (0, 1)}}, "ranges keys must be stage indices >= 0"),
            ({"ranges": {"y0": (0, 1)}}, "ranges keys must be stage indices >= 0"),
            ({"ranges": 3}, "ranges must map stage indices to"),
            ({"ranges": [(0, 0, 1), (0, 1, 2)]}, "names a stage twice"),
            ({"max_run": -1}, "max_run must be an integer >= 0 or None"),
            ({"max_run": 1.5}, "max_run must be an integer >= 0 or None"),
            ({"learn_aborted": 1}, "learn_aborted must be True or False"),
        ],
    )
    def test_rejects(self, kw, match):
        with pytest.raises(SimulationError, match=match):
            FaultPolicy(**kw)

    def test_plausible(self):
        p = FaultPolicy(ranges={1: (0.0, 10.0)})
        assert p.plausible(0, 1e9) and not p.plausible(0, np.nan)
        assert p.plausible(1, 10.0) and not p.plausible(1, 10.5) and not p.plausible(1, -np.inf)
        assert p.ranges == ((1, 0.0, 10.0),)

    def test_stage_out_of_range_refused_by_controller(self):
        with pytest.raises(SimulationError, match=r"ranges names stage 2.*stages 0..1"):
            IntegratedController(paper_design(), REF, faults=FaultPolicy(ranges={2: (0, 1)}))
        with pytest.raises(SimulationError, match="faults must be a FaultPolicy or None"):
            IntegratedController(paper_design(), REF, faults="hold")

    def test_one_step_models(self):
        models = one_step_models(paper_design(), 2)
        # (8): A0 = [1, -0.995], B0 = [0, 0, 1], x = y1; (9): A'1 = Δt A1, x = ΔkΔt u
        assert models[0].x_row == 1 and not models[0].integrated
        assert np.allclose(models[1].a, [1, -1.8, 0.8]) and models[1].integrated
        base = one_step_models(baseline_design(), 3)
        assert base[1] is None and base[2] is None and base[0].x_row == 3
        # by hand: Δk ŷ = -(a1 w(t-1) + a2 w(t-2)) + b0 x(t) + b1 x(t-1)
        m = OneStepModel([1.0, -0.5, 0.25], [2.0, 3.0], 1, False)
        assert m.increment(np.array([4.0, 8.0]), np.array([1.0, 10.0])) == (
            -(-0.5 * 8.0 + 0.25 * 4.0) + 2.0 * 10.0 + 3.0 * 1.0
        )


# -- default and "raise" --------------------------------------------------------------


class TestRaise:
    def test_default_raises_and_keeps_memory(self):
        ctrl = IntegratedController(paper_design(), REF)
        ctrl.start_batch()
        ctrl.step(1.0)
        ctrl.observe_inner(1.0)
        before = pickle.dumps(ctrl)
        with pytest.raises(SimulationError, match=r"y0\(t=1, k=1\) is nan"):
            ctrl.step(np.nan)
        assert pickle.dumps(ctrl) == before

    def test_raise_policy_on_out_of_range(self):
        ctrl = IntegratedController(
            paper_design(), REF, faults=FaultPolicy("raise", ranges={0: (-10.0, 500.0)})
        )
        ctrl.start_batch()
        before = pickle.dumps(ctrl)
        with pytest.raises(SimulationError, match=r"y0\(t=0, k=1\) is 900.0, outside its"):
            ctrl.step(900.0)
        assert pickle.dumps(ctrl) == before
        ctrl.step(1.0)
        with pytest.raises(SimulationError, match=r"y1\(t=0, k=1\) is inf, not finite"):
            ctrl.observe_inner(np.inf)
        ctrl.observe_inner(2.0)

    def test_non_numbers_raise_whatever_the_policy(self):
        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy("hold"))
        ctrl.start_batch()
        with pytest.raises(SimulationError, match=r"y0\(t=0, k=1\) must be a number"):
            ctrl.step("1.0")


# -- replacement: the model's prediction, or the last value ---------------------------


class TestReplace:
    @pytest.mark.parametrize("kind", list(CASES))
    def test_predict_is_exact_on_a_model_plant(self, kind):
        # Plant = design model, no disturbance: A Δk y = B Δk x holds exactly, so the
        # one-step prediction of a lost sample is the true value; the run is the clean
        # run, and every replaced sample is flagged.
        make, model, S = CASES[kind]
        glitches = {(1, 12, 0): np.nan, (2, 30, S - 1): np.inf}
        if kind == "baseline":
            glitches = {(1, 12, 0): np.nan, (2, 30, 0): -np.inf}
        _, clean = campaign(make, model, S, {})
        ctrl, res = campaign(make, model, S, glitches, faults=FaultPolicy("predict"))
        assert np.allclose(res.y, clean.y, rtol=1e-9, atol=1e-9 * np.abs(clean.y).max())
        assert np.allclose(res.u, clean.u, rtol=1e-9, atol=1e-9 * np.abs(clean.u).max())
        want = np.zeros_like(res.replaced)
        for c, t, i in glitches:
            want[i, c, t] = True
        assert np.array_equal(res.replaced, want)
        assert np.all(np.isfinite(ctrl.memory.y)) and np.all(np.isfinite(res.y))

    def test_predict_uses_the_previous_batch_and_the_model(self):
        # By hand at t = 3 of batch 2: ŷ0 = y0(3, 1) + Δk ŷ0(3), (8) with A0 = [1, -0.995],
        # B0 = [0, 0, 1]: Δk ŷ0(3) = 0.995 Δk y0(2) + Δk y1(1).
        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy("predict"))
        plant = CascadePlant(PAPER.plant)  # not the model: the prediction is not exact
        simulate(ctrl, plant, Disturbances.zeros(1, T))
        prev = ctrl.memory
        ctrl.start_batch()
        plant.start_batch()
        for _t in range(3):
            u = ctrl.step(plant.measure(np.zeros(2)) + 1.0)
            ctrl.observe_inner(plant.apply(u, np.zeros(2)) - 0.5)
        cur = ctrl.current
        dk = lambda sig, t: cur.y[sig][t] - prev.y[sig][t]  # noqa: E731
        expected = prev.y0[3] + 0.995 * dk(0, 2) + dk(1, 1)
        ctrl.step(np.nan)
        assert ctrl.current.y0[3] == pytest.approx(expected, rel=1e-14)
        assert ctrl.replaced[0, 3] and ctrl.replaced.sum() == 1

    @pytest.mark.parametrize("action", ["predict", "hold"])
    def test_a_replacement_reads_a_few_stored_values(self, action, monkeypatch):
        # O(1) a replaced sample: not the current batch's array, which SignalMemory.cur
        # brings up to date from the lists as a whole (all T + 1 samples) when read
        from cascade_ilc.memory import SignalMemory

        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy(action))
        ctrl.start_batch()
        for t in range(5):
            ctrl.step(float(t))
            ctrl.observe_inner(0.5 * t)
        reads = []
        whole = property(lambda mem: reads.append(1) or mem._cur)
        monkeypatch.setattr(SignalMemory, "cur", whole)
        ctrl.step(np.nan)
        monkeypatch.undo()
        assert reads == [] and ctrl.replaced[0, 5]

    def test_hold(self):
        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy("hold"))
        ctrl.start_batch()
        ctrl.step(5.0)
        ctrl.observe_inner(2.0)
        ctrl.step(7.0)
        ctrl.observe_inner(np.nan)
        ctrl.step(-np.inf)
        assert ctrl.current.y1[1] == 2.0 and ctrl.current.y0[2] == 7.0
        assert ctrl.replaced[1, 1] and ctrl.replaced[0, 2] and ctrl.replaced.sum() == 2

    def test_hold_at_t0_uses_the_previous_batch(self):
        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy("hold"))
        simulate(ctrl, CascadePlant(PAPER.plant), Disturbances.zeros(1, T))
        y00 = ctrl.memory.y0[0]
        ctrl.start_batch()
        ctrl.step(np.nan)
        assert ctrl.current.y0[0] == y00

    def test_hold_equals_giving_the_held_value(self):
        # A replaced sample is stored and used exactly as if it had been measured.
        held = IntegratedController(paper_design(), REF, faults=FaultPolicy("hold"))
        given = IntegratedController(paper_design(), REF)
        for c in (held, given):
            c.start_batch()
        for t in range(T + 1):
            y0 = 100.0 * np.sin(0.1 * t)
            u = held.step(np.nan if t in (7, 8, 9) else y0)
            assert u == given.step(100.0 * np.sin(0.1 * 6) if t in (7, 8, 9) else y0)
            held.observe_inner(0.3 * y0)
            given.observe_inner(0.3 * y0)
        assert np.array_equal(held.end_batch().y, given.end_batch().y)

    def test_out_of_range_replaced(self):
        policy = FaultPolicy("predict", ranges={1: (-50.0, 80.0)})
        glitches = {(0, 5, 1): 1e4, (0, 6, 1): -1e4}
        _ctrl, res = campaign(CASES["integrated"][0], PAPER.model, 2, glitches, K=1, faults=policy)
        assert res.replaced[1, 0, 5] and res.replaced[1, 0, 6] and res.replaced.sum() == 2
        assert -50.0 <= res.y1[0, 5] <= 80.0

    def test_run_of_bad_samples_in_three_stage_chain(self):
        # y1 (measured with y0 before u) lost for 10 samples, y2 (after u) for 4.
        make, model, S = CASES["three-stage"]
        glitches = {(1, t, 1): np.nan for t in range(10, 20)}
        glitches.update({(1, t, 2): np.nan for t in range(25, 29)})
        _, clean = campaign(make, model, S, {})
        ctrl, res = campaign(make, model, S, glitches, faults=FaultPolicy("predict"))
        assert res.replaced.sum() == 14
        assert np.allclose(res.y, clean.y, atol=1e-9 * np.abs(clean.y).max())
        assert np.all(np.isfinite(ctrl.memory.y))

    def test_predict_holds_what_the_design_has_no_model_of(self):
        # Solution 1 models y0 only (48): a lost y1 is held.
        ctrl = BaselineController(baseline_design(), REF, faults=FaultPolicy("predict"))
        ctrl.start_batch()
        ctrl.step(1.0)
        ctrl.observe_inner(3.0)
        ctrl.step(2.0)
        ctrl.observe_inner(np.nan)
        assert ctrl.current.y1[1] == 3.0 and ctrl.replaced[1, 1]


# -- aborted batches ------------------------------------------------------------------


def run_batch(ctrl, plant, upto=None):
    ctrl.start_batch()
    plant.start_batch()
    for _t in range(T + 1 if upto is None else upto):
        u = ctrl.step(plant.measure(np.zeros(2)))
        ctrl.observe_inner(plant.apply(u, np.zeros(2)))


class TestAbort:
    @pytest.mark.parametrize("kind", ["integrated", "loops", "baseline"])
    def test_aborted_batch_is_not_learned(self, kind):
        # Three batches with an aborted one in the middle give what two batches give:
        # the next batch learns from the last complete one, and k does not advance.
        make = CASES[kind][0]
        plant = CascadePlant(PAPER.plant)
        a, b = make(), make()
        run_batch(a, plant)
        run_batch(b, plant)
        a.end_batch()
        b.end_batch()
        memory = a.memory
        run_batch(a, plant, upto=17)
        assert a.abort_batch() == 17
        assert a.k == 2 and a.aborted == 1
        assert np.array_equal(a.memory.u, memory.u) and np.array_equal(a.memory.y, memory.y)
        assert a.current.u[16] != 0.0 and a.current.u[17] == 0.0  # readable until start
        run_batch(a, plant)
        run_batch(b, plant)
        assert np.array_equal(a.end_batch().u, b.end_batch().u)
        assert a.k == b.k == 3

    def test_abort_mid_sample_keeps_complete_samples(self):
        ctrl = IntegratedController(paper_design(), REF)
        ctrl.start_batch()
        ctrl.step(1.0)
        ctrl.observe_inner(1.0)
        ctrl.step(2.0)  # y1(1) never measured: sample 1 is incomplete
        assert ctrl.abort_batch(learn=True) == 1
        assert ctrl.k == 2 and ctrl.aborted == 0
        assert ctrl.memory.y0[0] == 1.0 and ctrl.memory.y0[1] == 0.0

    def test_learn_aborted_splices(self):
        plant = CascadePlant(PAPER.plant)
        ctrl = IntegratedController(paper_design(), REF)
        run_batch(ctrl, plant)
        old = ctrl.end_batch()
        run_batch(ctrl, plant, upto=15)
        part = ctrl.current
        assert ctrl.abort_batch(learn=True) == 15
        mem = ctrl.memory
        assert ctrl.k == 3
        assert np.array_equal(mem.u[:15], part.u[:15]) and np.array_equal(mem.u[15:], old.u[15:])
        assert np.array_equal(mem.y[:, :15], part.y[:, :15])

    def test_learned_abort_keeps_loops_equal_to_integrated(self):
        plant = CascadePlant(PAPER.plant)
        runs = []
        for cls in (IntegratedController, LoopController):
            ctrl = cls(paper_design(), REF)
            run_batch(ctrl, plant)
            ctrl.end_batch()
            run_batch(ctrl, plant, upto=22)
            ctrl.abort_batch(learn=True)
            run_batch(ctrl, plant)
            runs.append(ctrl.end_batch().u)
        assert np.max(np.abs(runs[0] - runs[1])) <= 1e-9 * np.max(np.abs(runs[0]))

    def test_learned_abort_with_a_learning_filter(self):
        # the spliced record is filtered like any memory, and the loop form stays equal
        from cascade_ilc.learning_filter import LearningFilter

        w = PAPER.design
        filt = LearningFilter(0.8, 2)
        design = design_cascade(
            PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=filt
        )
        plant = CascadePlant(PAPER.plant)
        runs = []
        for cls in (IntegratedController, LoopController):
            ctrl = cls(design, REF)
            run_batch(ctrl, plant)
            ctrl.end_batch()
            run_batch(ctrl, plant, upto=22)
            part, before = ctrl.current, ctrl.memory
            ctrl.abort_batch(learn=True)
            spliced = np.concatenate([part.u[:22], before.u[22:]])
            np.testing.assert_allclose(ctrl.memory.u, filt.apply(spliced), rtol=1e-12, atol=1e-12)
            run_batch(ctrl, plant)
            runs.append(ctrl.end_batch().u)
        assert np.max(np.abs(runs[0] - runs[1])) <= 1e-9 * np.max(np.abs(runs[0]))

    def test_abort_call_order(self):
        ctrl = IntegratedController(paper_design(), REF)
        with pytest.raises(CallOrderError, match="abort_batch"):
            ctrl.abort_batch()
        ctrl.start_batch()
        with pytest.raises(SimulationError, match="learn must be True or False"):
            ctrl.abort_batch(learn=1)
        assert ctrl.abort_batch(learn=True) == 0  # nothing to learn from
        assert ctrl.k == 1 and ctrl.aborted == 1

    @pytest.mark.parametrize("learn", [False, True])
    def test_abort_policy(self, learn):
        policy = FaultPolicy("abort", learn_aborted=learn)
        ctrl = IntegratedController(paper_design(), REF, faults=policy)
        plant = CascadePlant(PAPER.plant)
        run_batch(ctrl, plant)
        ctrl.end_batch()
        ctrl.start_batch()
        ctrl.step(1.0)
        ctrl.observe_inner(1.0)
        with pytest.raises(BatchAborted, match=r"batch 2 aborted .* y0\(t=1\) is nan") as exc:
            ctrl.step(np.nan)
        assert exc.value.samples == 1 and exc.value.learned is learn
        assert ctrl.k == (3 if learn else 2)
        ctrl.start_batch()  # ready for the next batch

    def test_max_run_aborts(self):
        policy = FaultPolicy("hold", max_run=3)
        glitches = {(1, t, 0): np.nan for t in range(10, 20)}
        make = CASES["integrated"][0]
        ctrl, res = campaign(make, PAPER.model, 2, glitches, K=3, faults=policy)
        assert list(res.aborted) == [False, True, False]
        assert res.replaced[0, 1, 10:13].all() and not res.replaced[0, 1, 13:].any()
        assert np.all(np.isnan(res.y[:, 1, 13:])) and np.all(np.isfinite(res.y[:, 1, :13]))
        assert np.isnan(res.sae[1]) and np.isfinite(res.sae[[0, 2]]).all()
        assert ctrl.k == 3 and ctrl.aborted == 1  # two learned batches
        # the third row is the second learned batch: as in a clean two-batch run
        _, clean = campaign(make, PAPER.model, 2, {}, K=2)
        assert np.array_equal(res.u[2], clean.u[1])


# -- simulate: flags, aborts, applied input -------------------------------------------


class TestSimulate:
    def test_aborts_option(self):
        make = CASES["loops"][0]
        plant = CascadePlant(PAPER.plant)
        dist = Disturbances.draw(PAPER.disturbances, 4, T, seed=7)
        res = simulate(make(), plant, dist, aborts={1: 12})
        assert list(res.aborted) == [False, True, False, False]
        assert np.isnan(res.u[1, 12:]).all() and np.isfinite(res.u[1, :12]).all()
        # rows 2 and 3 learn from rows 0 and 2: a run without row 1 (same noise rows)
        kept = Disturbances(dist.d[:, [0, 2, 3]])
        ref = simulate(make(), plant, kept)
        assert np.array_equal(res.u[[0, 2, 3]], ref.u)
        learned = simulate(make(), plant, dist, aborts={1: 12}, learn_aborted=True)
        assert learned.aborted[1] and not np.array_equal(learned.u[2], res.u[2])

    def test_aborts_validation(self):
        make = CASES["integrated"][0]
        plant = CascadePlant(PAPER.plant)
        dist = Disturbances.zeros(2, T)
        with pytest.raises(SimulationError, match=r"aborts row must be an integer in 0..1"):
            simulate(make(), plant, dist, aborts={2: 3})
        with pytest.raises(SimulationError, match=r"aborts sample must be an integer in 0..40"):
            simulate(make(), plant, dist, aborts={0: 41})
        with pytest.raises(SimulationError, match="aborts must map"):
            simulate(make(), plant, dist, aborts=[1])
        with pytest.raises(SimulationError, match="feedback_applied must be True or False"):
            simulate(make(), plant, dist, feedback_applied=None)

    def test_nan_without_policy_is_divergence_as_before(self):
        _ctrl, res = campaign(CASES["integrated"][0], PAPER.model, 2, {(0, 4, 0): np.nan})
        assert res.diverged_at == (1, 4)

    def test_result_flags_validation(self):
        z = np.zeros((2, 1, 3))
        kw = {"label": "", "reference": np.zeros(3), "y": z, "u": z[0], "d": z}
        res = SimulationResult(**kw)
        assert res.replaced.shape == (2, 1, 3) and not res.replaced.any()
        assert res.aborted.shape == (1,) and res.constraint_status.shape == (1, 3)
        with pytest.raises(SimulationError, match=r"replaced must be an array of bool"):
            SimulationResult(**kw, replaced=np.zeros((2, 1, 2), dtype=bool))
        with pytest.raises(SimulationError, match=r"aborted must be an array of bool"):
            SimulationResult(**kw, aborted=[0])

    def test_faulty_plant_validation(self):
        plant = CascadePlant(PAPER.model)
        with pytest.raises(SimulationError, match=r"glitches keys must be \(cycle, t, stage\)"):
            FaultyPlant(plant, {(0, 1, 2): 0.0})
        with pytest.raises(SimulationError, match="glitches must map"):
            FaultyPlant(plant, [(0, 1, 0)])
        with pytest.raises(SimulationError, match="plant must be a BatchPlant"):
            FaultyPlant(None, {})

    def test_faults_with_saturation(self):
        # A glitch and a clipping actuator together: the memory holds the applied
        # input and the replaced value, never a NaN.
        ctrl = IntegratedController(paper_design(), REF, faults=FaultPolicy("predict"))
        plant = FaultyPlant(
            SaturatingPlant(CascadePlant(PAPER.plant), upper=0.3), {(0, 5, 1): np.nan}
        )
        res = simulate(ctrl, plant, Disturbances.zeros(2, T))
        assert res.u.max() <= 0.3 and res.replaced[1, 0, 5]
        assert np.all(np.isfinite(res.y)) and np.all(np.isfinite(ctrl.memory.y))


class TestScenarioTable:
    def paper_dict(self, **tables):
        data = PAPER.to_dict()
        data["batches"] = 2
        data.update(tables)
        return data

    def test_parsed_and_applied(self):
        from cascade_ilc.scenarios import make_controller, scenario_from_dict

        table = {"action": "predict", "max_run": 4, "ranges": {"y1": [-100, 100]}}
        sc = scenario_from_dict(self.paper_dict(faults=table))
        f = sc.faults
        assert f.action == "predict" and f.max_run == 4 and f.ranges == ((1, -100.0, 100.0),)
        assert not f.learn_aborted
        for key in sc.solutions:
            assert make_controller(sc, key).faults is f
        again = scenario_from_dict(sc.to_dict())
        assert again.faults.ranges == f.ranges and again.faults.max_run == 4

    @pytest.mark.parametrize(
        ("table", "match"),
        [
            ({"action": "ignore"}, r"faults: action must be one of"),
            ({"action": 1}, r"faults.action must be a string"),
            ({"ranges": {"y2": [0, 1]}}, r"unknown key 'faults.ranges.y2'"),
            ({"ranges": {"y0": [1]}}, r"faults.ranges.y0 must be \[lower, upper\]"),
            ({"ranges": {"y0": [1, 0]}}, r"faults: ranges\[0\] must be \(lower, upper\)"),
            ({"learn_aborted": 1}, r"faults.learn_aborted must be true or false"),
            ({"max_run": -1}, r"faults.max_run must be an integer >= 0"),
            ({"when": 1}, r"unknown key 'faults.when'"),
        ],
    )
    def test_bad_tables(self, table, match):
        from cascade_ilc.exceptions import ScenarioError
        from cascade_ilc.scenarios import scenario_from_dict

        with pytest.raises(ScenarioError, match=match):
            scenario_from_dict(self.paper_dict(faults=table))

    def test_scenario_type_checked(self):
        import dataclasses

        from cascade_ilc.exceptions import ScenarioError

        with pytest.raises(ScenarioError, match="faults must be a FaultPolicy or None"):
            dataclasses.replace(PAPER, faults="hold")
        with pytest.raises(ScenarioError, match="constraints must be a Constraints or None"):
            dataclasses.replace(PAPER, constraints={"u": 1})


class TestFaultScreen:
    """The screening part on its own, on a hand-filled memory."""

    @staticmethod
    def memory():
        from cascade_ilc.memory import SignalMemory

        mem = SignalMemory(3, 4, 2)  # y0, y1, u; T = 4
        mem.prev[0, 2:] = [1.0, 2.0, 3.0, 4.0, 5.0]
        mem.reload()
        mem.clear()
        mem.set(0, 0, 1.5)
        return mem

    def test_hold_and_max_run(self):
        from cascade_ilc.faults import FaultScreen, PolicyAbort

        screen = FaultScreen(FaultPolicy("hold", max_run=1), (None, None), 2, 4)
        mem = self.memory()
        values, runs = screen.screen([float("nan")], 0, 1, 1, mem)
        assert values == [1.5] and runs == [1]  # held: y0(0, k) = 1.5, the first bad sample
        screen.flag(runs, 0, 1)
        assert screen.replaced[0].tolist() == [False, True, False, False, False]
        with pytest.raises(PolicyAbort, match=r"y0\(t=2\) is inf, not finite \(2 samples in a row"):
            screen.screen([float("inf")], 0, 2, 1, mem)  # a second one in a row > max_run
        screen.clear()
        assert not screen.replaced.any() and not screen.runs.any()

    def test_hold_at_t0_and_good_values(self):
        from cascade_ilc.faults import FaultScreen

        screen = FaultScreen(FaultPolicy("hold", ranges={1: (0.0, 1.0)}), (None, None), 2, 4)
        mem = self.memory()
        assert screen.screen([0.5], 1, 0, 1, mem) == ([0.5], [0])
        # out of range at t = 0: held at the previous batch's y1(0, k-1) = 0 (memory())
        assert screen.screen([3.0], 1, 0, 1, mem) == ([0.0], [1])

    def test_predict(self):
        # One-step model y0: Δk ŷ0(t) = 0.5 Δk y0(t-1) + 2 Δk y1(t-1):
        # at t = 1 with Δk y0(0) = 1.5 - 1 = 0.5 and Δk y1(0) = 0 - 0: ŷ0(1) = 2 + 0.25.
        from cascade_ilc.faults import FaultScreen

        model = OneStepModel(np.array([1.0, -0.5]), np.array([0.0, 2.0]), 1, False)
        screen = FaultScreen(FaultPolicy("predict"), (model, None), 2, 4)
        assert screen.screen([float("nan")], 0, 1, 1, self.memory()) == ([2.25], [1])
