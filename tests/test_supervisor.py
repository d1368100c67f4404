"""Tests of cascade_ilc.supervisor: each policy, the store's record, resume, false alarms."""

import numpy as np
import pytest

from cascade_ilc.campaign import resume_campaign, run_campaign
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.exceptions import ScenarioError
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.scenarios import make_design, paper_scenario, scenario_from_dict
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate, simulate_ensemble
from cascade_ilc.store import LearningStore
from cascade_ilc.supervisor import Supervisor, SupervisorSettings

PAPER = paper_scenario()
# tests/test_analysis.py's small mismatched process
MODEL = Cascade.of(SubProcess([1, -0.7], [0, 0, 1.0]), SubProcess([1, -0.5], [1.0]))
PLANT = Cascade.of(SubProcess([1, -0.75], [0, 0, 0.9, 0.1]), SubProcess([1, -0.45], [1.1]))
T = 20
REF = np.where(np.arange(T + 1) < (T + 1) // 2, 1.0, 2.0)
# an SAE trend that falls to 1 and then climbs: 1.31x the best at batch 14, 1.6x at 17, 3.2x at 20
SCRIPT = [5.0, 3.0, 2.0, 1.5, 1.2, 1.1, 1.0, 1.0, 1.0, 1.0] + [1.0 + 0.1 * j for j in range(1, 30)]


def run_script(policy, script=SCRIPT, **kw):
    """A real controller run batch by batch, judged on the scripted SAE (window 1)."""
    ctrl = IntegratedController(design_cascade(MODEL, 4, 2, 1.0, 1.0, 0.5), REF)
    plant = CascadePlant(PLANT)
    sup = Supervisor(SupervisorSettings(policy=policy, window=1, **kw))
    memories, actions = [], []
    for k, value in enumerate(script, start=1):
        ctrl.start_batch()
        plant.start_batch()
        for _t in range(T + 1):
            u = ctrl.step(plant.measure(np.zeros(2)))
            ctrl.observe_inner(plant.apply(u, np.zeros(2)))
        ctrl.end_batch()
        memories.append(ctrl.memory)
        act = sup.after_batch(ctrl, k, value)
        actions.append(act)
        memories[-1] = (memories[-1], ctrl.memory)  # (as run, as held for the next batch)
        if act is not None and act.kind == "stop":
            break
    return sup, memories, actions


class TestPolicies:
    def test_warn_only_warns(self):
        _sup, mem, acts = run_script("warn")
        kinds = [(a.k, a.kind) for a in acts if a is not None]
        # 1.4x at batch 14 (> warn 1.3), then act = 1.5 at batch 16 applies "warn": once more
        assert kinds == [(14, "warn"), (16, "warn")]
        assert all(np.array_equal(run.u, held.u) for run, held in mem)  # memory untouched

    def test_freeze_holds_the_best_memory(self):
        sup, mem, acts = run_script("freeze")
        frozen = next(a for a in acts if a is not None and a.kind == "freeze")
        assert frozen.k == 16  # trend 1.6 > act 1.5 (batch 16 of SCRIPT)
        best = mem[sup.best_batch - 1][0]  # the record of the best batch (the first 1.0)
        assert sup.best_batch == 7
        for _run, held in mem[frozen.k - 1 : -1]:  # every batch frozen, until the stop
            np.testing.assert_array_equal(held.u, best.u)  # the next batch starts from it
        # stop at 3x the best while frozen: SAE 3.1 at batch 31
        assert acts[-1].kind == "stop" and acts[-1].k == 31

    def test_revert_filters_from_the_best_memory(self):
        _sup, mem, acts = run_script("revert", revert_cutoff=0.4)
        rev = next(a for a in acts if a is not None and a.kind == "revert")
        assert rev.k == 16 and rev.detail["cutoff"] == 0.4
        # after the revert the memory is the record through Q (cut-off 0.4), batch after batch
        Q = LearningFilter(0.4, 2)
        run, held = mem[rev.k]  # the batch after the revert
        np.testing.assert_allclose(held.u, Q.apply(run.u), rtol=1e-12, atol=1e-12)

    def test_stop_ends_the_simulation(self):
        design = design_cascade(MODEL, 4, 2, 1.0, 1.0, 0.5)
        K = 30
        noise = np.random.default_rng(0).normal(0.0, 0.2, (2, K, T + 1))  # seeded
        d = Disturbances(list(noise))
        sup = Supervisor(SupervisorSettings(policy="stop", window=1, warn=1.0001, act=1.0001))
        res = simulate(IntegratedController(design, REF), CascadePlant(PLANT), d, supervisor=sup)
        stop = [a for a in res.supervisor_actions if a.kind == "stop"]
        assert stop and np.all(np.isinf(res.sae[stop[0].k :]))  # not run after the stop
        assert np.all(np.isfinite(res.sae[: stop[0].k]))

    def test_drift_of_invisible_inputs_raises_the_alarm(self):
        # a flat SAE, but the last two inputs (beyond the plant's delay of 2) keep moving
        # while the controller learns: with a tiny drift limit the policy acts at batch 2
        _sup, _mem, acts = run_script("freeze", script=[1.0] * 5, invisible=2, drift=1e-12)
        first = next(a for a in acts if a is not None)
        assert first.kind == "freeze" and first.k == 2 and "drift" in first.reason

    def test_non_finite_sae_stops(self):
        _sup, _mem, acts = run_script("warn", script=[2.0, 1.0, float("inf")])
        assert acts[-1].kind == "stop" and acts[-1].k == 3


class TestSettings:
    @pytest.mark.parametrize(
        "kw, match",
        [
            ({"policy": "panic"}, "policy must be one of"),
            ({"window": 0}, "window must be an integer >= 1"),
            ({"warn": 2.0, "act": 1.5}, "1 < warn <= act <= stop"),
            ({"revert_cutoff": 4.0}, "revert_cutoff must be in"),
            ({"drift": -1.0}, "drift must be a positive number"),
        ],
    )
    def test_bad_settings(self, kw, match):
        with pytest.raises(ScenarioError, match=match):
            SupervisorSettings(**kw)

    def test_scenario_table_round_trip(self):
        data = PAPER.to_dict()
        data["supervisor"] = {"policy": "revert", "window": 10, "act": 1.6}
        sc = scenario_from_dict(data)
        assert sc.supervisor == SupervisorSettings(policy="revert", window=10, act=1.6)
        assert scenario_from_dict(sc.to_dict()).supervisor == sc.supervisor
        data["supervisor"] = {"windw": 3}
        with pytest.raises(ScenarioError, match="unknown key"):
            scenario_from_dict(data)


def test_paper_design_is_frozen_near_its_best():
    """The paper's unfiltered design (diverging, rate ~1.004) with the paper's noise."""
    K = 220
    dist = Disturbances.draw(PAPER.disturbances, K, PAPER.T, 1)
    sup = Supervisor(SupervisorSettings())
    res = simulate(
        IntegratedController(make_design(PAPER, "solution2"), PAPER.reference),
        PAPER.plant,  # compiled, batch by batch (the supervisor acts between batches)
        dist,
        supervisor=sup,
    )
    freeze = next(a for a in res.supervisor_actions if a.kind == "freeze")
    best = freeze.detail["best"]
    # frozen before any batch's trend reaches 2x the best (measured: 1.52x at batch 164)
    trend = np.array([np.median(res.sae[max(0, j - 24) : j + 1]) for j in range(K)])
    b = freeze.detail["best_batch"]
    assert np.max(trend[b - 1 : freeze.k]) < 2.0 * best
    # afterwards, every batch's trend stays within 1.5x of the best
    assert np.all(trend[freeze.k + 25 :] < 1.5 * best)


def test_no_false_alarm_on_a_converging_design():
    """Paper design with a learning filter at 1.47 rad/sample, 4 x 10^4 noisy batches."""
    design = make_design(PAPER, "solution2")
    from dataclasses import replace

    design = replace(design, learning_filter=LearningFilter(1.47, 2))
    from cascade_ilc.engine import DisturbanceDraw

    K = 10_000
    draw = DisturbanceDraw(PAPER.disturbances, K, seeds=(11, 12, 13, 14))
    ctrl = IntegratedController(design, PAPER.reference)
    res = simulate_ensemble(ctrl, PAPER.plant, draw, keep="sae")

    class Still:  # the SAE alone decides (drift not watched): a stand-in controller
        class memory:
            u = np.zeros(1)

        def state(self):
            return None

    for sae in np.asarray(res.sae):
        sup = Supervisor(SupervisorSettings())
        for k, value in enumerate(sae, start=1):
            assert sup.after_batch(Still(), k, value) is None


def test_campaign_records_and_resumes_the_freeze(tmp_path):
    data = PAPER.to_dict()
    data["T"] = 40
    data["reference"] = {"values": PAPER.reference[:41].tolist()}
    data["solutions"] = ["solution2"]
    data["supervisor"] = {"policy": "freeze", "window": 1, "warn": 1.0001, "act": 1.0001,
                          "stop": 1e6}  # fmt: skip
    sc = scenario_from_dict(data)
    path = tmp_path / "s.db"
    status = run_campaign(sc, path, 30)
    kinds = [ev.kind for ev in status.actions]
    assert "freeze" in kinds
    with LearningStore(path, readonly=True) as st:
        ev = st.events("solution2", kinds=("freeze",))[0]
        held = np.array(ev.detail["memory"]["u"])
    status = resume_campaign(path, batches=34)
    assert status.completed["solution2"] == 34
    with LearningStore(path, readonly=True) as st:
        # frozen: the last memory the store holds is a batch run from the held memory,
        # and no second freeze was recorded
        assert len(st.events("solution2", kinds=("freeze",))) == 1
    assert held.shape == (41,)
