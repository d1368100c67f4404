"""Tests of cascade_ilc.campaign: batch-by-batch campaigns with a store, crash and resume."""

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cascade_ilc import (
    CascadePlant,
    Disturbances,
    LearningStore,
    ScenarioError,
    SignalSpec,
    SimulationError,
    StoreError,
    batch_disturbances,
    load_scenario,
    make_controller,
    paper_scenario,
    resume_campaign,
    run_campaign,
    simulate,
)
from cascade_ilc.scenarios import scenario_from_dict
from cascade_ilc.store import batch_digest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"

THREE_STAGE = """
name = "three-stage"
T = 120
batches = 10
seed = 2
solutions = ["solution1", "solution2", "solution2-loops"]
[[plant.stages]]
A = [1, -0.9]
B = [0, 0.5]
[[plant.stages]]
A = [1, -0.7]
B = [0, 1.0, 0.2]
[[plant.stages]]
A = [1, -0.5]
B = [1]
[[model.stages]]
A = [1, -0.85]
B = [0, 0.55]
[[model.stages]]
A = [1, -0.75]
B = [0, 1.0]
[[model.stages]]
A = [1, -0.45]
B = [0.9]
[design]
N = 6
M = 2
alpha = 1
beta = [[1], [0.5]]
gamma = 5
[reference]
initial = 0
steps = [{ at = 20, value = 10 }]
[disturbance.d0]
sinusoids = [{ amplitude = 0.2, frequency = 0.1 }]
[disturbance.d1]
noise = 0.05
[disturbance.d2]
noise = 0.05
noise_kind = "gaussian"
"""


@pytest.fixture(scope="module")
def three_toml(tmp_path_factory):
    p = tmp_path_factory.mktemp("scen") / "three.toml"
    p.write_text(THREE_STAGE)
    return p


def small_paper(T=60):
    """The paper's scenario (section 5) shortened to T samples (faster tests)."""
    d = paper_scenario().to_dict()
    d["T"] = T
    d["reference"] = {"initial": 200.0, "steps": [{"at": T // 2, "value": 300.0}]}
    return scenario_from_dict(d)


def snapshot(db):
    """Everything a store holds per solution: history (SAE, digests) and memory."""
    out = {}
    with LearningStore(db, create=False) as st:
        st.check()
        for name in st.names:
            h, s = st.history(name), st.state(name)
            extra = None if s.outer_ilc_reference is None else s.outer_ilc_reference.tobytes()
            out[name] = (
                h.k.tolist(),
                h.sae.tolist(),
                h.digest,
                s.memory.y.tobytes(),
                s.memory.u.tobytes(),
                extra,
                st.stopped(name),
            )
    return out


class TestBatchDisturbances:
    SPECS = (
        SignalSpec(offset=1.0, sinusoids=((5.0, 0.05, 0.0),)),
        SignalSpec(noise=2.0),
        SignalSpec(noise=0.5, noise_kind="gaussian"),
    )

    def test_depends_on_seed_and_k_only(self):
        a = batch_disturbances(self.SPECS, 30, 7, 5)
        assert np.array_equal(a, batch_disturbances(self.SPECS, 30, 7, 5))
        assert not np.array_equal(a[1], batch_disturbances(self.SPECS, 30, 7, 6)[1])
        assert not np.array_equal(a[1], batch_disturbances(self.SPECS, 30, 8, 5)[1])
        # the noise of stage 1 in batch 5 is the (5, 1) grandchild of the seed
        rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(5, 1)))
        np.testing.assert_array_equal(a[1], 2.0 * rng.uniform(-1.0, 1.0, 31))

    def test_parts(self):
        d = batch_disturbances(self.SPECS, 30, 0, 1)
        t = np.arange(31)
        np.testing.assert_allclose(d[0], 1.0 + 5.0 * np.sin(0.05 * t), rtol=0, atol=1e-14)
        assert np.all(np.abs(d[1]) <= 2.0) and np.std(d[1]) > 0.5  # uniform on [-2, 2]
        assert not np.array_equal(d[1], d[2] * 4)  # stages draw from their own streams

    def test_explicit_values_row_per_batch(self):
        table = np.arange(3 * 11, dtype=float).reshape(3, 11)
        specs = (SignalSpec(values=table), SignalSpec(values=table[0]))
        np.testing.assert_array_equal(batch_disturbances(specs, 10, 0, 2)[0], table[1])
        np.testing.assert_array_equal(batch_disturbances(specs, 10, 0, 3)[1], table[0])
        with pytest.raises(SimulationError, match=r"d0: values has shape \(3, 11\).*K >= 4"):
            batch_disturbances(specs, 10, 0, 4)

    @pytest.mark.parametrize(
        ("args", "match"),
        [
            ((SPECS[:1], 10, 0, 1), "one per stage"),
            (("ab", 10, 0, 1), "one per stage"),
            ((SPECS, 0, 0, 1), "T must be an integer >= 1, got 0"),
            ((SPECS, 10, -1, 1), "seed must be an integer >= 0, got -1"),
            ((SPECS, 10, 0, 0), "k must be an integer >= 1, got 0"),
            ((SPECS, 10, True, 1), "seed must be an integer >= 0, got True"),
        ],
    )
    def test_bad_arguments(self, args, match):
        with pytest.raises(SimulationError, match=match):
            batch_disturbances(*args)


class TestCampaign:
    def test_same_as_simulate_on_the_same_disturbances(self, tmp_path):
        # The campaign's batches equal simulate() (an independent batch loop) run on the
        # disturbances of batch_disturbances(seed, k) for k = 1..K: exactly step by step;
        # through the compiled engine (batch by batch against all at once) to rounding.
        sc = small_paper()
        K = 4
        d = np.stack([batch_disturbances(sc.disturbances, sc.T, 3, k) for k in range(1, K + 1)])
        dist = Disturbances(list(d.transpose(1, 0, 2)))
        for engine in ("python", "auto"):
            run_campaign(sc, tmp_path / f"{engine}.db", K, seed=3, engine=engine)
            snap = snapshot(tmp_path / f"{engine}.db")
            for key in sc.solutions:
                res = simulate(
                    make_controller(sc, key), CascadePlant(sc.plant), dist, engine=engine
                )
                if engine == "python":
                    assert snap[key][1] == res.sae.tolist()
                    assert snap[key][3] == res.y[:, -1].tobytes()
                np.testing.assert_allclose(snap[key][1], res.sae, rtol=1e-12)
                y = np.frombuffer(snap[key][3]).reshape(res.y[:, -1].shape)
                np.testing.assert_allclose(y, res.y[:, -1], rtol=1e-12, atol=1e-12)

    @pytest.mark.parametrize("S", [2, 3])
    def test_split_run_equals_straight_run(self, tmp_path, three_toml, S):
        sc = small_paper() if S == 2 else load_scenario(three_toml)
        keys = ["solution1", "solution2", "solution2-loops"] + ["solution2-two-stage"] * (S == 3)
        straight = run_campaign(sc, tmp_path / "a.db", 6, solutions=keys)
        run_campaign(sc, tmp_path / "b.db", 2, solutions=keys)
        r = resume_campaign(tmp_path / "b.db", batches=4)
        assert r.ran == 2 and r.batches == 4 and r.completed == dict.fromkeys(keys, 4)
        r = run_campaign(sc, tmp_path / "b.db", 6, solutions=keys)  # continues, too
        assert r.ran == 2 and r.completed == straight.completed == dict.fromkeys(keys, 6)
        assert snapshot(tmp_path / "a.db") == snapshot(tmp_path / "b.db")
        assert resume_campaign(tmp_path / "b.db").ran == 0  # nothing left to do

    def test_integrated_and_loop_forms_agree(self, tmp_path):
        # (35)-(41) is an exact rewriting of (33) (docs/conventions.md): same SAE to rounding.
        sc = small_paper()
        run_campaign(sc, tmp_path / "c.db", 3, solutions=["solution2", "solution2-loops"])
        snap = snapshot(tmp_path / "c.db")
        np.testing.assert_allclose(snap["solution2"][1], snap["solution2-loops"][1], rtol=1e-10)

    def test_on_batch_and_result(self, tmp_path):
        seen = []
        r = run_campaign(
            small_paper(), tmp_path / "c.db", 3, on_batch=lambda k, s: seen.append((k, s))
        )
        assert [k for k, _ in seen] == [1, 2, 3]
        with LearningStore(tmp_path / "c.db") as st:
            assert [s["solution2"] for _, s in seen] == st.history("solution2").sae.tolist()
        assert r.last_sae["solution2"] == seen[-1][1]["solution2"]
        assert r.stopped == {} and r.store == str(tmp_path / "c.db")

    def test_diverging_solution_is_stopped_and_the_other_goes_on(self, tmp_path):
        # With T = 1300 Solution 1's output on the paper's plant passes the divergence
        # limit 1e100 within batch 1 (it grows ~1e33 per 400 samples); Solution 2 tracks.
        sc = small_paper(T=1300)
        r = run_campaign(sc, tmp_path / "c.db", 2)
        assert r.completed == {"solution1": 0, "solution2": 2}
        assert "diverged at batch 1, t = " in r.stopped["solution1"]
        r = resume_campaign(tmp_path / "c.db", batches=3)
        assert r.completed == {"solution1": 0, "solution2": 3} and r.ran == 1
        with LearningStore(tmp_path / "c.db") as st:
            assert st.stopped("solution1")["k"] == 1
            assert not np.any(st.state("solution1").memory.y)  # batch 0 kept

    @pytest.mark.parametrize("learn", [True, False])
    def test_aborted_batch_is_recorded_as_an_event(self, tmp_path, learn):
        # A spike of 1e5 in d0 at batch 3, t = 30 takes y0 beyond its plausible range
        # [-1000, 1000]: the fault policy aborts batch 3 of Solution 2 (Solution 1 leaves
        # the range by itself on this plant, test_diverging_solution_... above).
        T = 60
        d = small_paper(T).to_dict()
        spike = np.zeros((5, T + 1))
        spike[2, 30] = 1e5
        d["disturbance"]["d0"]["values"] = spike.tolist()
        d["faults"] = {"action": "abort", "learn_aborted": learn, "ranges": {"y0": [-1e3, 1e3]}}
        r = run_campaign(scenario_from_dict(d), tmp_path / "c.db", 5, solutions=["solution2"])
        with LearningStore(tmp_path / "c.db", readonly=True) as st:
            events = [(e.name, e.k, e.kind, e.detail["reason"]) for e in st.events()]
        how = "learned from" if learn else "not learned from"
        assert events == [("solution2", 3, "aborted", f"aborted by the fault policy and {how}")]
        if learn:  # recorded as batch 3, and the campaign goes on
            assert r.completed == {"solution2": 5} and r.stopped == {}
        else:  # stopped as before: batch 3 would abort again
            assert r.completed == {"solution2": 2}
            assert (
                r.stopped["solution2"] == "batch 3 aborted by the fault policy and not learned from"
            )

    @pytest.mark.parametrize(
        ("change", "match"),
        [
            ({"seed": 1}, "other seed: 0 in the store, 1 here"),
            ({"solutions": ["solution2"]}, "other solutions"),
            ({"plant_a": -0.84}, "other plant"),
            ({"noise": 3.0}, "other disturbance"),
            ({"N": 6}, "'solution1' was made for another design: N: 5 in the store, 6 here"),
        ],
    )
    def test_refuses_another_campaign(self, tmp_path, change, match):
        run_campaign(small_paper(), tmp_path / "c.db", 1)
        d = small_paper().to_dict()
        if "plant_a" in change:
            d["plant"]["stages"][1]["A"] = [1, change["plant_a"]]
        if "noise" in change:
            d["disturbance"]["d1"]["noise"] = change["noise"]
        if "N" in change:
            d["design"].update(N=6, alpha=1.0, beta=10.0)
            d["baseline"].update(N=6, alpha=1.0)
        sc = scenario_from_dict(d)
        kw = {k: v for k, v in change.items() if k in ("seed", "solutions")}
        with pytest.raises(StoreError, match=match):
            run_campaign(sc, tmp_path / "c.db", 2, **kw)
        assert snapshot(tmp_path / "c.db")["solution2"][0] == [1]  # untouched

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"batches": 0}, "batches must be an integer >= 1, got 0"),
            ({"batches": 2.5}, "batches must be an integer >= 1, got 2.5"),
            ({"batches": 2, "seed": -1}, "seed must be an integer >= 0, got -1"),
            ({"batches": 2, "solutions": "solution2"}, "solutions must be a non-empty list"),
            ({"batches": 2, "solutions": []}, "solutions must be a non-empty list"),
            ({"batches": 2, "solutions": ["solution3"]}, r"solutions\[0\] must be a distinct"),
            ({"batches": 2, "solutions": ["solution2"] * 2}, r"solutions\[1\] must be a distinct"),
            ({"batches": 2, "on_batch": 3}, "on_batch must be callable, got int"),
        ],
    )
    def test_bad_arguments(self, tmp_path, kwargs, match):
        with pytest.raises(ScenarioError, match=match):
            run_campaign(small_paper(), tmp_path / "c.db", **kwargs)

    def test_not_a_scenario(self, tmp_path):
        with pytest.raises(ScenarioError, match="scenario must be a Scenario, got dict"):
            run_campaign({}, tmp_path / "c.db", 2)

    def test_explicit_values_must_cover_the_campaign(self, tmp_path):
        d = small_paper(T=10).to_dict()
        d["disturbance"]["d0"]["values"] = [[0.0] * 11] * 3
        with pytest.raises(ScenarioError, match=r"3 rows .* fewer than the 5 batches"):
            run_campaign(scenario_from_dict(d), tmp_path / "c.db", 5)

    def test_resume_needs_a_campaign(self, tmp_path):
        with pytest.raises(StoreError, match="no store at"):
            resume_campaign(tmp_path / "none.db")
        LearningStore(tmp_path / "e.db").close()
        with pytest.raises(StoreError, match="holds no campaign"):
            resume_campaign(tmp_path / "e.db")
        with LearningStore(tmp_path / "e.db") as st:
            st.set_meta({"campaign": {"scenario": {"T": 0}}})
        with pytest.raises(StoreError, match="the campaign's scenario cannot be read"):
            resume_campaign(tmp_path / "e.db")
        run_campaign(small_paper(), tmp_path / "c.db", 1)
        with pytest.raises(ScenarioError, match="batches must be an integer >= 1"):
            resume_campaign(tmp_path / "c.db", batches=0)


# -- a real crash: SIGKILL in the middle of a batch, then resume -----------------------


def stored_batches(db, name):
    """The store's batch counter of ``name``, read as another process would (-1 if none)."""
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            row = con.execute("SELECT batches FROM controller WHERE name = ?", (name,)).fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return -1
    return -1 if row is None else row[0]


CHILD_BLOCKS_MID_BATCH = """
import sys, time
import cascade_ilc.campaign as campaign
import cascade_ilc.engine._driver as driver
import cascade_ilc.simulation as simulation
from cascade_ilc.scenarios import load_scenario

scenario_file, store, batches, stop_call, stop_t = sys.argv[1:]

class Plant(simulation.CascadePlant):
    calls = 0
    def start_batch(self):
        Plant.calls += 1
        self.t = -1
        super().start_batch()
    def apply(self, u, d):
        self.t += 1
        if Plant.calls == int(stop_call) and self.t == int(stop_t):
            print("in the middle of a batch", flush=True)
            time.sleep(600)
        return super().apply(u, d)

driver.CascadePlant = Plant  # what the step-by-step batches run against
campaign.run_campaign(load_scenario(scenario_file), store, int(batches), engine="python")
"""

K = 10


def scenario_file(S, three_toml):
    return EXAMPLE if S == 2 else three_toml


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, three_toml):
    """Snapshot of an uninterrupted campaign of K batches, per number of stages."""
    out = {}
    for S in (2, 3):
        for engine in ("auto", "python"):
            db = tmp_path_factory.mktemp("ref") / f"ref{S}{engine}.db"
            run_campaign(load_scenario(scenario_file(S, three_toml)), db, K, engine=engine)
            out[S] = out.get(S, {}) | {engine: snapshot(db)}
    return out


def env():
    src = str(Path(__file__).resolve().parents[1] / "src")
    return {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}


class TestKillAndResume:
    @pytest.mark.parametrize("S", [2, 3])
    def test_sigkill_at_a_random_moment(self, tmp_path, three_toml, uninterrupted, S):
        # The CLI runs the campaign; once the store holds 3 batches it is killed at a
        # random moment of the next batch (the moment is drawn, seeded, from the time a
        # batch takes). Every committed batch is there, intact; resume finishes it with
        # bitwise the numbers of the uninterrupted run.
        db = tmp_path / "c.db"
        cmd = [
            sys.executable,
            "-m",
            "cascade_ilc.cli",
            "campaign",
            str(scenario_file(S, three_toml)),
        ]
        proc = subprocess.Popen(
            [*cmd, "--store", str(db), "--batches", str(K)],
            env=env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            deadline = time.monotonic() + 60
            marks = {}
            while (n := stored_batches(db, "solution2")) < 3:
                assert proc.poll() is None, proc.stderr.read().decode()
                assert time.monotonic() < deadline
                marks.setdefault(n, time.monotonic())
                time.sleep(0.002)
            period = max(time.monotonic() - marks.get(2, marks.get(1, time.monotonic())), 0.005)
            time.sleep(random.Random(S).uniform(0, period))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.communicate()
        assert proc.returncode == -signal.SIGKILL
        done = stored_batches(db, "solution2")
        assert 3 <= done < K  # nothing committed is lost; killed before the end
        before = snapshot(db)  # check() passes: nothing half-written
        assert {v[0][-1] for v in before.values()} == {done}  # every solution at batch done
        r = resume_campaign(db)
        assert r.ran == K - done and set(r.completed.values()) == {K}
        assert snapshot(db) == uninterrupted[S]["auto"]
        for key, value in before.items():  # the batches before the crash are those of the
            assert value[1] == uninterrupted[S]["auto"][key][1][:done]  # uninterrupted run

    @pytest.mark.parametrize("S", [2, 3])
    def test_sigkill_while_a_batch_is_half_done(self, tmp_path, three_toml, uninterrupted, S):
        # The child stops inside batch 5 of the last solution (the others have finished
        # their batch 5 in memory, not in the store) at a sample drawn from a seeded
        # generator, and is killed there: the store holds batches 1..4 of every solution.
        sc = load_scenario(scenario_file(S, three_toml))
        n = len(sc.solutions)
        stop_call = 4 * n + n  # start_batch() of batch 5 of the last solution
        stop_t = random.Random(10 + S).randrange(1, sc.T)
        db = tmp_path / "c.db"
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD_BLOCKS_MID_BATCH, str(scenario_file(S, three_toml)),
             str(db), str(K), str(stop_call), str(stop_t)],
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            line = proc.stdout.readline().decode()
            assert line.strip() == "in the middle of a batch", proc.stderr.read().decode()
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.communicate()
        assert proc.returncode == -signal.SIGKILL
        before = snapshot(db)
        assert all(v[0] == [1, 2, 3, 4] for v in before.values())
        r = resume_campaign(db, engine="python")  # as the child ran
        assert r.ran == K - 4
        assert snapshot(db) == uninterrupted[S]["python"]


def test_digest_is_bitwise():
    from cascade_ilc import BatchRecord

    a = BatchRecord(np.zeros((2, 3)), np.zeros(3))
    b = BatchRecord(np.zeros((2, 3)), np.array([0.0, 0.0, 5e-324]))
    assert batch_digest(a) != batch_digest(b) and batch_digest(a) == batch_digest(a)


def test_resume_refuses_a_total_below_what_ran(tmp_path):
    # acceptance review: a smaller --batches must not overwrite the campaign's total
    store = tmp_path / "c.db"
    run_campaign(load_scenario(EXAMPLE), store, batches=3, seed=0, solutions=["solution2"])
    with pytest.raises(StoreError, match="at least the 3 batches already run; got 2"):
        resume_campaign(store, batches=2)
    assert resume_campaign(store).batches == 3  # the total is unchanged
