"""Tests of cascade_ilc.store and of the controllers' learning state (state / restore)."""

import itertools
import json
import sqlite3

import numpy as np
import pytest

from cascade_ilc import (
    BaselineController,
    BatchRecord,
    Bounds,
    CallOrderError,
    Cascade,
    CascadePlant,
    Constraints,
    Disturbances,
    FaultPolicy,
    IntegratedController,
    LearningState,
    LearningStore,
    LoopController,
    SaturatingPlant,
    SignalSpec,
    SimulationError,
    StoreError,
    SubProcess,
    design_baseline,
    design_cascade,
)
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.simulation import _Run
from cascade_ilc.store import (
    APPLICATION_ID,
    _profile,
    _tokens,
    batch_digest,
    describe_design,
    design_differences,
    error_bins,
    fingerprint,
)

T = 40
REF = np.where(np.arange(T + 1) < 20, 1.0, 2.0)


def two_stage(a0=-0.9, b1=1.0):
    return Cascade.of(SubProcess([1, a0], [0, 0.5]), SubProcess([1, -0.6], [b1]))


def three_stage():
    return Cascade(
        (
            SubProcess([1, -0.9], [0, 0.5]),
            SubProcess([1, -0.7], [0, 1.0, 0.2]),
            SubProcess([1, -0.5], [1.0]),
        )
    )


PLANT2 = Cascade.of(SubProcess([1, -0.85], [0, 0.55, 0.05]), SubProcess([1, -0.55], [1.1]))
PLANT3 = Cascade(
    (
        SubProcess([1, -0.88], [0, 0.52]),
        SubProcess([1, -0.72], [0, 1.0, 0.25]),
        SubProcess([1, -0.48], [1.05]),
    )
)


def controller(kind, S=2, N=5, M=2, beta=1.0, reference=REF, initial_batch=None, **machine):
    model = two_stage() if S == 2 else three_stage()
    if kind == "baseline":
        d = design_baseline(model, N, M, 1.0, 2.0)
        return BaselineController(d, reference, initial_batch, stages=S, **machine)
    d = design_cascade(model, N, M, 1.0, beta, 2.0)
    cls = IntegratedController if kind == "integrated" else LoopController
    return cls(d, reference, initial_batch, **machine)


def disturbances(S, K, seed=4):
    specs = [SignalSpec(sinusoids=((0.1, 0.2, 0.0),))] + [SignalSpec(noise=0.05)] * (S - 1)
    return Disturbances.draw(specs, K, T, seed=seed).d


def run(ctrl, S, d, batches, plant=None):
    """Run the given batch columns of d; return the records."""
    plant = plant or CascadePlant(PLANT2 if S == 2 else PLANT3)
    y, u = np.empty((S, T + 1)), np.empty(T + 1)
    out = []
    for j in batches:
        assert _Run(ctrl, plant, True, False).batch(d[:, j], y, u, None) == (None, False)
        out.append(ctrl.memory)
    return out


KINDS = [(k, S) for k in ("integrated", "loops", "baseline") for S in (2, 3)]


# -- LearningState / state() / restore() --------------------------------------------


class TestStateRestore:
    @pytest.mark.parametrize(("kind", "S"), KINDS)
    def test_restored_controller_continues_bitwise(self, kind, S):
        # A controller restored from the state after batch 3 gives exactly the batches
        # 4..6 of the controller that ran all six.
        d = disturbances(S, 6)
        a = controller(kind, S)
        first = run(a, S, d, range(3))
        state = a.state()
        assert state.k == 4 and np.array_equal(state.memory.y, first[-1].y)
        rest_a = run(a, S, d, range(3, 6))
        b = controller(kind, S)
        b.restore(state)
        assert b.k == 4
        rest_b = run(b, S, d, range(3, 6))
        for ra, rb in zip(rest_a, rest_b, strict=True):
            assert np.array_equal(ra.y, rb.y) and np.array_equal(ra.u, rb.u)

    def test_loop_form_state_carries_the_outer_ilc_reference(self):
        d = disturbances(2, 2)
        a = controller("loops")
        run(a, 2, d, range(2))
        state = a.state()
        # y_r0(t, 2) of (41) is the sum of the errors of batches 0 and 1: not zero
        assert state.outer_ilc_reference.shape == (T + 1, 5)
        assert np.any(state.outer_ilc_reference != 0)
        np.testing.assert_array_equal(state.outer_ilc_reference, a.outer_ilc_reference)
        assert controller("integrated").state().outer_ilc_reference is None

    def test_loop_form_with_recorded_batch_zero(self):
        # The feed-forward c(t) computed from a recorded batch 0 is part of the state,
        # so a controller built without batch 0 continues exactly after restore().
        rng = np.random.default_rng(0)
        batch0 = BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1))
        d = disturbances(2, 4)
        a = controller("loops", initial_batch=batch0)
        run(a, 2, d, range(2))
        state = a.state()
        assert np.any(state.feedforward != 0)
        rest_a = run(a, 2, d, range(2, 4))
        b = controller("loops")
        b.restore(state)
        rest_b = run(b, 2, d, range(2, 4))
        assert all(np.array_equal(x.u, z.u) for x, z in zip(rest_a, rest_b, strict=True))

    @pytest.mark.parametrize("kind", ["integrated", "loops"])
    def test_with_constraints_and_a_saturating_actuator(self, kind):
        # Active input bounds and an actuator that clips harder than the controller
        # knows: the loop form's feed-forward c(t) then changes every batch (applied-
        # input feedback) and must travel with the state for the continuation to be exact.
        d = disturbances(2, 6)
        bounds = Constraints(u=Bounds(-0.5, 0.5))

        def plant():
            return SaturatingPlant(CascadePlant(PLANT2), lower=-0.4, upper=0.45)

        a = controller(kind, constraints=bounds)
        run(a, 2, d, range(3), plant())
        state = a.state()
        rest_a = run(a, 2, d, range(3, 6), plant())
        assert np.max(np.concatenate([r.u for r in rest_a])) == 0.45  # the actuator clips
        b = controller(kind, constraints=bounds)
        b.restore(state)
        rest_b = run(b, 2, d, range(3, 6), plant())
        assert all(np.array_equal(x.u, z.u) for x, z in zip(rest_a, rest_b, strict=True))
        if kind == "loops":
            assert np.any(state.feedforward != 0)

    def test_state_only_between_batches(self):
        c = controller("integrated")
        c.start_batch()
        with pytest.raises(CallOrderError, match="in progress: state"):
            c.state()
        with pytest.raises(CallOrderError, match="in progress: restore"):
            c.restore(controller("integrated").state())

    @pytest.mark.parametrize(
        ("make", "match"),
        [
            (lambda c: "state", "state must be a LearningState, got str"),
            (
                lambda c: LearningState(2, BatchRecord(np.zeros((2, 11)), np.zeros(11))),
                "state holds a batch of 2 stages and T = 10; this controller has 2 stages "
                "and T = 40",
            ),
            (
                lambda c: LearningState(2, BatchRecord(np.zeros((3, T + 1)), np.zeros(T + 1))),
                "state holds a batch of 3 stages",
            ),
            (
                lambda c: LearningState(2, c.memory, outer_ilc_reference=np.zeros((T + 1, 5))),
                r"state.outer_ilc_reference: the integrated law \(33\) needs none, got shape",
            ),
        ],
    )
    def test_restore_refuses(self, make, match):
        c = controller("integrated")
        with pytest.raises(SimulationError, match=match):
            c.restore(make(c))
        assert c.k == 1  # untouched

    def test_loop_form_needs_its_reference(self):
        c = controller("loops")
        with pytest.raises(SimulationError, match=r"outer_ilc_reference: the loop form .* needs"):
            c.restore(LearningState(3, c.memory))
        wrong = LearningState(
            3, c.memory, outer_ilc_reference=np.zeros((T + 1, 4)), feedforward=np.zeros(T + 1)
        )
        with pytest.raises(SimulationError, match=r"needs shape \(41, 5\), got shape \(41, 4\)"):
            c.restore(wrong)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"k": 0}, "k must be an integer >= 1"),
            ({"k": True}, "k must be an integer >= 1"),
            ({"k": 2.0}, "k must be an integer >= 1"),
            ({"memory": np.zeros((2, 5))}, "memory must be a BatchRecord, got ndarray"),
            ({"outer_ilc_reference": np.zeros(5)}, r"shape \(T \+ 1 = 5, N\), got shape \(5,\)"),
            ({"outer_ilc_reference": np.full((5, 2), np.nan)}, "must be finite"),
            ({"outer_ilc_reference": "x"}, "outer_ilc_reference must be a table"),
            ({"feedforward": np.zeros(4)}, r"feedforward must have shape \(5,\)"),
        ],
    )
    def test_learning_state_validation(self, kwargs, match):
        args = {"k": 1, "memory": BatchRecord(np.zeros((2, 5)), np.zeros(5)), **kwargs}
        with pytest.raises(SimulationError, match=match):
            LearningState(**args)


# -- the store -----------------------------------------------------------------------


@pytest.fixture
def path(tmp_path):
    return tmp_path / "learn.db"


class TestStore:
    @pytest.mark.parametrize(("kind", "S"), KINDS)
    def test_save_reopen_continue(self, path, kind, S):
        # Batches 1..3 saved, the store closed; a fresh controller attached to the
        # reopened store continues with batches 4..5 exactly as an uninterrupted one.
        d = disturbances(S, 5)
        ref = controller(kind, S)
        full = run(ref, S, d, range(5))
        with LearningStore(path) as st:
            c = controller(kind, S)
            assert st.attach("c", c) == 0
            for j in range(3):
                run(c, S, d, [j])
                st.save()
        with LearningStore(path, create=False) as st:
            c = controller(kind, S)
            assert st.attach("c", c) == 3 and c.k == 4
            for j in range(3, 5):
                run(c, S, d, [j])
                st.save(["c"])
            h = st.history("c")
            st.check()
        assert h.k.tolist() == [1, 2, 3, 4, 5] and len(h) == 5
        assert list(h.digest) == [batch_digest(r) for r in full]
        # SAE (50) recomputed from the uninterrupted run's outputs
        expected = [np.abs(REF[1:] - r.y0[1:]).sum() for r in full]
        assert h.sae.tolist() == expected
        assert np.array_equal(c.memory.u, full[-1].u)

    def test_wal_and_identity(self, path):
        with LearningStore(path) as st:
            st.attach("c", controller("integrated"))
        con = sqlite3.connect(path)
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert con.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        con.close()

    @pytest.mark.parametrize("sync", ["FULL", "NORMAL"])
    def test_synchronous(self, path, sync):
        with LearningStore(path, synchronous=sync) as st:
            value = st._db.execute("PRAGMA synchronous").fetchone()[0]
        assert value == {"FULL": 2, "NORMAL": 1}[sync]  # SQLite's codes

    def test_memory_of_a_fresh_entry_is_batch_zero(self, path):
        rng = np.random.default_rng(1)
        batch0 = BatchRecord(rng.normal(size=(2, T + 1)), rng.normal(size=T + 1))
        with LearningStore(path) as st:
            st.attach("c", controller("integrated", initial_batch=batch0))
            assert st.batches("c") == 0 and len(st.history("c")) == 0
            assert np.array_equal(st.state("c").memory.y, batch0.y)
            assert np.isnan(st.last_sae("c"))
            st.check()

    def test_names_design_meta(self, path):
        c = controller("loops")
        with LearningStore(path) as st:
            st.attach("b", c)
            st.attach("a", controller("baseline"))
            st.set_meta({"campaign": {"x": [1, 2.5]}, "other": "y"})
            assert st.names == ("b", "a")
            assert st.design("b") == describe_design(c)
            assert st.meta("campaign") == {"x": [1, 2.5]} and st.meta("none", 7) == 7
            with pytest.raises(StoreError, match="values must be JSON"):
                st.set_meta({"bad": float("nan")})
            with pytest.raises(StoreError, match="values must be a mapping with str keys"):
                st.set_meta({1: 2})

    def test_transaction_rolls_back(self, path):
        with LearningStore(path) as st:
            with pytest.raises(RuntimeError), st.transaction():
                st.attach("c", controller("integrated"))
                st.set_meta({"x": 1})
                raise RuntimeError("boom")
            assert st.names == () and st.meta("x") is None

    def test_a_failed_save_writes_nothing(self, path):
        # save() of two entries where the second has no new batch: the first's batch
        # is not recorded either (one transaction).
        d = disturbances(2, 1)
        with LearningStore(path) as st:
            a, b = controller("integrated"), controller("loops")
            st.attach("a", a)
            st.attach("b", b)
            run(a, 2, d, [0])
            with pytest.raises(StoreError, match="'b': the controller has completed batch 0"):
                st.save(["a", "b"])
            assert st.batches("a") == 0 and len(st.history("a")) == 0
            st.save(["a"])
            assert st.batches("a") == 1

    def test_skipped_batch_refused(self, path):
        d = disturbances(2, 2)
        with LearningStore(path) as st:
            c = controller("integrated")
            st.attach("c", c)
            run(c, 2, d, [0, 1])
            with pytest.raises(
                StoreError, match="completed batch 2, the store holds batches up to 0"
            ):
                st.save()

    def test_two_writers_detected(self, path):
        # Two processes (here two connections) driving the same entry: the second
        # save of batch 1 is refused instead of corrupting the history.
        d = disturbances(2, 1)
        with LearningStore(path) as s1, LearningStore(path) as s2:
            c1, c2 = controller("integrated"), controller("integrated")
            s1.attach("c", c1)
            s2.attach("c", c2)
            run(c1, 2, d, [0])
            run(c2, 2, d, [0])
            s1.save()
            with pytest.raises(StoreError, match="another process is writing this store"):
                s2.save()

    def test_save_errors(self, path):
        with LearningStore(path) as st:
            c = controller("integrated")
            with pytest.raises(StoreError, match="'c' is not attached"):
                st.save(["c"])
            st.attach("c", c)
            c.start_batch()
            with pytest.raises(StoreError, match="save 'c': batch 1 is in progress"):
                st.save()
            with pytest.raises(StoreError, match="attach 'd': batch 1 is in progress"):
                st.attach("d", c)

    def test_stopped(self, path):
        with LearningStore(path) as st:
            c = controller("integrated")
            st.attach("c", c)
            assert st.stopped("c") is None
            st.save([], stopped={"c": "diverged"})
            assert st.stopped("c") == {"k": 1, "reason": "diverged"}


class TestEvents:
    def test_recorded_in_order_and_polled(self, path):
        with LearningStore(path) as st:
            st.attach("a", controller("integrated"))
            st.attach("b", controller("loop"))
            first = st.record_event("a", 3, "aborted", {"reason": "NaN at t=4"})
            with st.transaction():  # joins the caller's transaction, e.g. a save
                st.record_event("b", 3, "freeze", {"reason": "SAE x2 the best", "best": 1})
            st.record_event("a", 4, "timing", {"p50": 0.001, "misses": 0})
            assert [e.kind for e in st.events()] == ["aborted", "freeze", "timing"]
            assert [e.k for e in st.events("a")] == [3, 4]
            assert st.events(kinds=["freeze"])[0].detail == {"reason": "SAE x2 the best", "best": 1}
            assert [e.kind for e in st.events(after=first)] == ["freeze", "timing"]
            st.check()  # events are not part of the history's consistency

    def test_a_rolled_back_transaction_leaves_no_event(self, path):
        with LearningStore(path) as st:
            st.attach("a", controller("integrated"))
            with pytest.raises(RuntimeError), st.transaction():
                st.record_event("a", 1, "warn", {"reason": "x"})
                raise RuntimeError
            assert st.events() == ()

    @pytest.mark.parametrize(
        ("args", "match"),
        [
            (("zz", 1, "warn", {}), "'zz'"),
            (("a", -1, "warn", {}), "k must be a batch number >= 0, got -1"),
            (("a", True, "warn", {}), "k must be a batch number"),
            (("a", 1, "explode", {}), "kind must be one of aborted, .*got 'explode'"),
            (("a", 1, "warn", {"x": float("nan")}), "detail must be JSON"),
            (("a", 1, "warn", {1: 2}), "detail must be a mapping with str keys"),
        ],
    )
    def test_bad_events(self, path, args, match):
        with LearningStore(path) as st:
            st.attach("a", controller("integrated"))
            with pytest.raises(StoreError, match=match):
                st.record_event(*args)

    def test_version_1_store_is_upgraded(self, path):
        with LearningStore(path) as st:
            st.attach("a", controller("integrated"))
        con = sqlite3.connect(path)
        con.execute("DROP TABLE events")
        con.execute("ALTER TABLE history DROP COLUMN error")  # added by version 3
        con.execute("PRAGMA user_version = 1")
        con.close()
        with LearningStore(path, readonly=True) as st:  # read-only: nothing upgraded
            assert st.events() == ()
        with LearningStore(path) as st:
            st.record_event("a", 0, "note", {"reason": "upgraded"})
        con = sqlite3.connect(path)
        assert con.execute("PRAGMA user_version").fetchone()[0] == 3
        con.close()


#: The schema of version 2 (git show aabc70a:src/cascade_ilc/store.py), as written then.
V2_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE controller (
    name TEXT PRIMARY KEY,
    form TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    design TEXT NOT NULL,
    stages INTEGER NOT NULL,
    T INTEGER NOT NULL,
    N INTEGER NOT NULL,
    first INTEGER NOT NULL,
    batches INTEGER NOT NULL,
    y BLOB NOT NULL,
    u BLOB NOT NULL,
    yr0 BLOB,
    feedforward BLOB,
    digest TEXT NOT NULL,
    stopped TEXT
);
CREATE TABLE history (
    name TEXT NOT NULL,
    k INTEGER NOT NULL,
    sae REAL NOT NULL,
    digest TEXT NOT NULL,
    PRIMARY KEY (name, k)
) WITHOUT ROWID;
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    k INTEGER NOT NULL,
    kind TEXT NOT NULL,
    detail TEXT NOT NULL
);
"""


class TestErrorProfiles:
    def test_bins_of_300_samples(self):
        edges = error_bins(300)
        # 128 bins, edges[j] = floor(300 j / 128): 300 = 2 * 128 + 44, so 44 bins of 3
        # samples and 84 of 2; by hand: floor(300/128) = 2, floor(600/128) = 4,
        # floor(900/128) = 7, floor(300 * 127/128) = floor(297.66) = 297.
        assert edges.size == 129 and edges[0] == 0 and edges[-1] == 300
        assert list(edges[:4]) == [0, 2, 4, 7] and edges[-2] == 297
        sizes = np.diff(edges)
        assert (sizes == 2).sum() == 84 and (sizes == 3).sum() == 44
        # e(t) = t: a bin's mean is the middle of its samples, (first + last) / 2:
        # [0, 1] -> 0.5, [2, 3] -> 2.5, [4, 5, 6] -> 5, [297, 298, 299] -> 298.
        means = np.frombuffer(_profile(np.arange(300.0)), "<f4")
        assert means.size == 128 and list(means[:3]) == [0.5, 2.5, 5.0] and means[-1] == 298.0
        # fewer samples than ERROR_BINS: one bin per sample, the error itself.
        assert list(error_bins(41)) == list(range(42))
        assert np.array_equal(np.frombuffer(_profile(REF), "<f4"), REF.astype(np.float32))
        with pytest.raises(StoreError, match="samples must be an integer >= 1, got 0"):
            error_bins(0)

    def test_round_trip_of_a_long_batch(self, path):
        # T + 1 = 300 samples: the profile is the hand-made bin mean of y_r - y_0.
        T300 = 299
        ref = np.where(np.arange(T300 + 1) < 150, 1.0, 2.0)
        c = controller("integrated", reference=ref)
        specs = [SignalSpec(sinusoids=((0.1, 0.2, 0.0),)), SignalSpec(noise=0.05)]
        d = Disturbances.draw(specs, 3, T300, seed=4).d
        y, u = np.empty((2, T300 + 1)), np.empty(T300 + 1)
        errors = []
        with LearningStore(path) as st:
            st.attach("c", c)
            for j in range(3):
                _Run(c, CascadePlant(PLANT2), True, False).batch(d[:, j], y, u, None)
                st.save()
                errors.append(ref - st.state("c").memory.y[0])  # the batch as saved
        edges = [int(np.floor(j * 300 / 128)) for j in range(129)]  # floor(j (T+1) / B)
        hand = np.array([[e[a:b].mean() for a, b in itertools.pairwise(edges)] for e in errors])
        with LearningStore(path, readonly=True) as st:
            got = st.errors("c")
            assert list(got.k) == [1, 2, 3] and got.profiles.shape == (3, 128)
            assert list(got.edges) == edges and got.profiles.dtype == np.float32
            assert np.array_equal(got.profiles, hand.astype(np.float32))
            assert list(st.errors("c", after=1).k) == [2, 3]
            assert list(st.errors("c", after=1, limit=1).k) == [2]
            assert len(st.errors("c", after=3)) == 0
            with pytest.raises(StoreError, match="limit must be an integer >= 1 or None, got 0"):
                st.errors("c", limit=0)
            with pytest.raises(ValueError, match="read-only"):
                got.profiles[0, 0] = 1.0

    def _version_2_store(self, path, tmp_path):
        """A store written with the version-2 schema, holding 2 batches of entry 'c'."""
        new = tmp_path / "new.db"
        c = controller("integrated")
        d = disturbances(2, 3)
        with LearningStore(new) as st:
            st.attach("c", c)
            for j in range(2):
                run(c, 2, d, [j])
                st.save()
            st.record_event("c", 1, "note", {"reason": "old"})
        con = sqlite3.connect(path, isolation_level=None)
        con.execute("PRAGMA journal_mode=WAL")
        con.executescript(V2_SCHEMA)
        con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        con.execute("PRAGMA user_version = 2")
        con.execute("ATTACH ? AS new", (str(new),))
        for table in ("meta", "controller", "events"):
            con.execute(f"INSERT INTO {table} SELECT * FROM new.{table}")
        con.execute("INSERT INTO history SELECT name, k, sae, digest FROM new.history")
        con.execute("DETACH new")
        con.close()
        return c, d, new

    def test_version_2_store_read_only(self, path, tmp_path):
        self._version_2_store(path, tmp_path)
        before = path.read_bytes()
        with LearningStore(path, readonly=True) as st:  # read as it is: no profiles
            st.check()
            assert len(st.history("c")) == 2 and len(st.events()) == 1
            got = st.errors("c")
            assert len(got) == 0 and got.profiles.shape == (0, 41) and got.edges.size == 42
        assert path.read_bytes() == before  # nothing upgraded

    def test_version_2_store_is_upgraded(self, path, tmp_path):
        c, d, new = self._version_2_store(path, tmp_path)
        with LearningStore(path) as st:
            st.attach("c", c)
            assert len(st.errors("c")) == 0  # the old rows keep NULL
            run(c, 2, d, [2])
            st.save()
            st.check()
            assert list(st.errors("c").k) == [3] and list(st.history("c").k) == [1, 2, 3]
        con = sqlite3.connect(path)
        assert con.execute("PRAGMA user_version").fetchone()[0] == 3
        upgraded = con.execute("SELECT sql FROM sqlite_master WHERE name = 'history'").fetchone()
        con.close()
        con = sqlite3.connect(new)  # the statement of a store made at version 3
        fresh = con.execute("SELECT sql FROM sqlite_master WHERE name = 'history'").fetchone()
        con.close()
        assert _tokens(upgraded[0]) == _tokens(fresh[0])
        with LearningStore(path, readonly=True) as st:
            st.check()
            assert list(st.errors("c").k) == [3]


class TestReadOnly:
    def test_reads_while_a_writer_runs_and_never_writes(self, path):
        writer = LearningStore(path)
        c = controller("integrated")
        writer.attach("c", c)
        d = disturbances(2, 2)
        run(c, 2, d, [0])
        writer.save()
        before = path.read_bytes()
        with LearningStore(path, readonly=True) as ro:
            assert ro.names == ("c",) and len(ro.history("c")) == 1
            with pytest.raises(StoreError, match="opened read-only"):
                ro.set_meta({"x": 1})
            with pytest.raises(StoreError, match="opened read-only"):
                ro.record_event("c", 1, "note", {})
            run(c, 2, d, [1])  # the writer goes on while the reader is open
            writer.save()
            assert len(ro.history("c")) == 2
        writer.close()
        assert path.read_bytes() != before  # the writer's batches landed

    def test_polling_with_data_version_and_history_after(self, path):
        writer = LearningStore(path)
        c = controller("integrated")
        writer.attach("c", c)
        d = disturbances(2, 3)
        with LearningStore(path, readonly=True) as ro:
            v0 = ro.data_version
            assert ro.data_version == v0  # nothing committed: the same number
            for j in range(3):
                run(c, 2, d, [j])
                writer.save()
            assert ro.data_version != v0  # another connection committed
            assert ro.history("c", after=1).k.tolist() == [2, 3]
            np.testing.assert_array_equal(ro.history("c", after=1).sae, ro.history("c").sae[1:])
            assert len(ro.history("c", after=3)) == 0
        writer.close()

    def test_missing_file_is_not_created(self, tmp_path):
        with pytest.raises(StoreError, match="no store at"):
            LearningStore(tmp_path / "none.db", readonly=True)
        assert not (tmp_path / "none.db").exists()


# -- another design ------------------------------------------------------------------


def _cascade_ctrl(**over):
    model = over.pop("model", two_stage())
    kw = {"N": 5, "M": 2, "alpha": 1.0, "beta": 1.0, "gamma": 2.0, **over}
    ref = kw.pop("reference", REF)
    cls = kw.pop("cls", IntegratedController)
    machine = {k: kw.pop(k) for k in ("constraints", "faults") if k in kw}
    return cls(design_cascade(model, **kw), ref, **machine)


OTHER_DESIGNS = [
    ({"N": 6}, "N: 5 in the store, 6 here"),
    ({"M": 1}, "M: 2 in the store, 1 here"),
    ({"alpha": [1, 1, 1, 1, 2]}, r"alpha: \[1.0, 1.0, 1.0, 1.0, 1.0\] in the store, "),
    ({"beta": 3.0}, "beta: "),
    ({"gamma": [2.0, 2.5]}, r"gamma: \[2.0, 2.0\] in the store, \[2.0, 2.5\] here"),
    ({"model": two_stage(a0=-0.8)}, r"model stage 0 A: \[1.0, -0.9\] in the store, \[1.0, -0.8\]"),
    ({"model": two_stage(b1=2.0)}, r"model stage 1 B: \[1.0\] in the store, \[2.0\] here"),
    ({"model": three_stage()}, "stages: 2 in the store, 3 here"),
    ({"reference": REF[:-1]}, "reference: T = 40 in the store, 39 here"),
    ({"reference": REF + (np.arange(T + 1) >= 38)},
     r"reference\(t=38\): 2 in the store, 3 here \(and 2 more samples\)"),
    ({"cls": LoopController}, "form: 'IntegratedController' in the store, 'LoopController' here"),
    ({"constraints": Constraints(u=Bounds(0, 5))}, "constraints: None in the store, "),
    ({"faults": FaultPolicy()}, "faults: None in the store, "),
    ({"learning_filter": LearningFilter(1.0, 2)}, "learning_filter: None in the store, "),
]  # fmt: skip


class TestAnotherDesign:
    @pytest.mark.parametrize(("over", "match"), OTHER_DESIGNS)
    def test_refused_naming_the_difference(self, path, over, match):
        with LearningStore(path) as st:
            st.attach("c", _cascade_ctrl())
        with LearningStore(path) as st:
            with pytest.raises(StoreError, match="'c' was made for another design: .*" + match):
                st.attach("c", _cascade_ctrl(**over))
            assert st.design("c") == describe_design(_cascade_ctrl())  # unchanged

    def test_names_are_not_the_design(self):
        a = _cascade_ctrl()
        model = Cascade.of(SubProcess([1, -0.9], [0, 0.5], "x"), SubProcess([1, -0.6], [1], "y"))
        b = _cascade_ctrl(model=model)
        assert fingerprint(describe_design(a)) == fingerprint(describe_design(b))

    def test_differences_empty_for_equal(self):
        d = describe_design(_cascade_ctrl())
        assert design_differences(d, d) == []
        assert describe_design(controller("baseline"))["model"][0]["B"] == [0.0, 0.5]

    def test_describe_refuses_non_controller(self):
        with pytest.raises(StoreError, match="controller must be a BatchController, got str"):
            describe_design("x")


# -- files that are not stores, damage -----------------------------------------------


class TestBadFiles:
    def test_not_sqlite(self, tmp_path):
        p = tmp_path / "x.db"
        p.write_bytes(b"this is not a database at all, just some text" * 20)
        with pytest.raises(StoreError, match="cannot use as a store: file is not a database"):
            LearningStore(p)

    def test_other_sqlite_file(self, tmp_path):
        p = tmp_path / "x.db"
        con = sqlite3.connect(p)
        con.execute("CREATE TABLE t (x)")
        con.commit()
        con.close()
        with pytest.raises(StoreError, match="not a cascade-ilc learning store"):
            LearningStore(p)

    def test_other_schema_version(self, path):
        LearningStore(path).close()
        con = sqlite3.connect(path)
        con.execute("PRAGMA user_version = 7")
        con.close()
        with pytest.raises(StoreError, match=r"schema version 7; .* reads version 3"):
            LearningStore(path)

    @pytest.mark.parametrize(
        ("value", "match"),
        [
            ("", "got an empty string"),
            ("   ", "got an empty string"),
            (3, "path must be a file name, got 3"),
            (None, "path must be a file name, got None"),
        ],
    )
    def test_bad_path(self, value, match):
        with pytest.raises(StoreError, match=match):
            LearningStore(value)

    def test_directory_missing_closed(self, tmp_path):
        with pytest.raises(StoreError, match="is a directory"):
            LearningStore(tmp_path)
        with pytest.raises(StoreError, match="no store at"):
            LearningStore(tmp_path / "none.db", create=False)
        assert not (tmp_path / "none.db").exists()
        st = LearningStore(tmp_path / "a.db")
        st.close()
        with pytest.raises(StoreError, match="is closed"):
            st.names  # noqa: B018

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"synchronous": "OFF"}, "synchronous must be 'FULL' or 'NORMAL', got 'OFF'"),
            ({"create": 1}, "create must be True or False, got 1"),
            ({"timeout": -1}, "timeout must be a number of seconds >= 0, got -1"),
            ({"timeout": float("nan")}, "timeout must be a number"),
        ],
    )
    def test_bad_options(self, path, kwargs, match):
        with pytest.raises(StoreError, match=match):
            LearningStore(path, **kwargs)

    def test_unknown_entry(self, path):
        with LearningStore(path) as st:
            with pytest.raises(StoreError, match=r"holds no controller named 'x' .*none"):
                st.history("x")
            with pytest.raises(StoreError, match="name must be a non-empty string, got ''"):
                st.attach("", controller("integrated"))

    def _store_with_batches(self, path, n=2):
        d = disturbances(2, n)
        with LearningStore(path) as st:
            c = controller("integrated")
            st.attach("c", c)
            for j in range(n):
                run(c, 2, d, [j])
                st.save()

    @pytest.mark.parametrize(
        ("sql", "match"),
        [
            ("UPDATE controller SET y = zeroblob(16)", r"y does not hold \(2, 41\) float64"),
            ("UPDATE controller SET u = zeroblob(328)", "memory does not match its digest"),
            ("DELETE FROM history WHERE k = 1", r"holds 1 batches \(2..2\), expected batches 1..2"),
            ("DELETE FROM history", r"holds 0 batches \(None..None\), expected batches 1..2"),
            ("UPDATE controller SET batches = 5", r"2 batches \(1..2\), expected batches 1..5"),
            ("UPDATE history SET digest = 'x' WHERE k = 2", "memory is not its last batch 2"),
            ("UPDATE history SET error = zeroblob(8) WHERE k = 2",
             "history error of batch 2 does not hold 41 float32 values"),
            ("UPDATE history SET error = 'x'", "history error of batch 1 does not hold 41"),
        ],
    )  # fmt: skip
    def test_damage_detected(self, path, sql, match):
        self._store_with_batches(path)
        con = sqlite3.connect(path)
        con.execute(sql)
        con.commit()
        con.close()
        with LearningStore(path) as st, pytest.raises(StoreError, match=match):
            st.check()

    def test_damaged_memory_refused_on_attach(self, path):
        self._store_with_batches(path)
        con = sqlite3.connect(path)
        blob = con.execute("SELECT u FROM controller").fetchone()[0]
        arr = np.frombuffer(blob, "<f8").copy()
        arr[3] = np.nan
        con.execute("UPDATE controller SET u = ?", (arr.tobytes(),))
        con.commit()
        con.close()
        with LearningStore(path) as st, pytest.raises(StoreError, match="damaged: 'c' memory: u"):
            st.attach("c", controller("integrated"))

    def test_design_json_is_readable(self, path):
        with LearningStore(path) as st:
            st.attach("c", controller("integrated"))
        con = sqlite3.connect(path)
        design = json.loads(con.execute("SELECT design FROM controller").fetchone()[0])
        con.close()
        assert design["N"] == 5 and design["form"] == "IntegratedController"
