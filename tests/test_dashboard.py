"""Tests of cascade_ilc.dashboard: plot data, the read-only watcher, and the page in Chromium."""

import contextlib
import html
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from cascade_ilc import LearningStore, PlottingError, StoreError, resume_campaign, run_campaign
from cascade_ilc.dashboard import (
    EntryView,
    StoreWatcher,
    design_rows,
    downsample,
    error_heatmap,
    event_rows,
    last_batch,
    sae_series,
    serve,
    timing_series,
)
from cascade_ilc.scenarios import load_scenario, paper_scenario, scenario_from_dict
from cascade_ilc.store import Event

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
#: Batch of the scenario below whose d0 spike (1e5 at t = 20) takes y0 beyond the
#: plausible range [-1000, 1000], so that the fault policy aborts it (and learns from it).
ABORTED = 5

SCENARIO = """
name = "dashboard test"
T = 40
batches = 10
seed = 0
solutions = ["solution1", "solution2"]
[[plant.stages]]
A = [1, -1.607, 0.6086]
B = [0, 1.239, -0.9282]
[[plant.stages]]
A = [1, -0.85]
B = [1]
[[model.stages]]
A = [1, -0.995]
B = [0, 0, 1]
[[model.stages]]
A = [1, -0.8]
B = [1]
[design]
N = 5
M = 2
alpha = 1
beta = 10
gamma = 100
[reference]
initial = 200
steps = [{ at = 20, value = 300 }]
[disturbance.d0]
sinusoids = [{ amplitude = 5, frequency = 0.05, phase = 0 }]
file = "d0.npy"
[disturbance.d1]
noise = 2
[constraints]
u = { lower = -100, upper = 100 }
[faults]
action = "abort"
learn_aborted = true
[faults.ranges]
y0 = [-1000, 1000]
"""


def write_scenario(folder: Path) -> Path:
    d0 = np.zeros((100, 41))
    d0[ABORTED - 1, 20] = 1e5  # row k - 1 is batch k
    np.save(folder / "d0.npy", d0)
    path = folder / "scen.toml"
    path.write_text(SCENARIO)
    return path


def ev(i, name, k, kind, **detail):
    return Event(i, name, k, kind, detail)


class TestDownsample:
    def test_short_series_is_returned_whole(self):
        x, y = downsample([1, 2, 3], [3.0, 1.0, 2.0], 4)
        assert x.tolist() == [1, 2, 3] and y.tolist() == [3.0, 1.0, 2.0]

    def test_hand_computed_min_max(self):
        y = [5, 1, 7, 3, 9, 2, 8, 4, 6, 0]
        x, v = downsample(np.arange(10), y, 4)
        # two runs, 0..4 and 5..9: min at 1 (1), max at 4 (9); max at 6 (8), min at 9 (0)
        assert x.tolist() == [1, 4, 6, 9] and v.tolist() == [1, 9, 8, 0]

    def test_long_series_bounded_keeping_extremes(self):
        rng = np.random.default_rng(0)
        y = rng.uniform(1, 2, size=100_000)
        y[77_777], y[12_345] = 0.5, 3.0  # the best batch and a spike
        x, _ = downsample(np.arange(1, y.size + 1), y, 2000)
        assert x.size <= 2000 and np.all(np.diff(x) > 0)
        assert 77_778 in x and 12_346 in x  # batch numbers start at 1

    def test_nan_is_skipped(self):
        x, _ = downsample(np.arange(6), [np.nan, 2, 3, 1, np.nan, 5], 2)
        assert x.tolist() == [3, 5]  # min 1 at x = 3, max 5 at x = 5

    def test_bad_budget(self):
        with pytest.raises(PlottingError, match="max_points must be an integer >= 2"):
            downsample([1, 2], [1, 2], 1)


class TestSAESeries:
    def test_best_and_marks_of_several_entries(self):
        k = np.arange(1, 7)
        sae = np.array([9.0, 7.0, 8.0, 3.0, 4.0, 5.0])
        events = [
            ev(1, "a", 3, "aborted", reason="fault policy"),
            ev(2, "b", 2, "aborted", reason="other entry"),
            ev(3, "a", 5, "freeze", reason="supervisor"),
            ev(4, "a", 7, "aborted", reason="not learned"),  # beyond the history
            ev(5, "a", 6, "timing", p50=0.001),  # marks nothing
        ]
        s = sae_series("a", k, sae, events)
        assert (s.best_k, s.best_sae, s.batches) == (4, 3.0, 6)
        mk, value, reason = s.marks["aborted"]
        # batch 3 has SAE 8; batch 7 has none, so the last one recorded (batch 6: 5)
        assert mk.tolist() == [3, 7] and value.tolist() == [8.0, 5.0]
        assert reason[0] == "aborted: fault policy"
        assert s.marks["supervisor"][0].tolist() == [5]
        assert s.marks["faulted"][0].size == 0
        b = sae_series("b", k, sae[::-1], events)
        assert b.marks["aborted"][0].tolist() == [2] and b.best_k == 3  # sae[::-1] min at k=3

    def test_non_positive_sae_is_not_drawn(self):
        s = sae_series("a", [1, 2, 3], [2.0, 0.0, 1.0])
        assert np.isnan(s.sae[1]) and s.best_k == 3  # 0 cannot sit on a log axis

    def test_empty_history(self):
        s = sae_series("a", [], [], [ev(1, "a", 1, "aborted", reason="r")])
        assert s.best_k is None and s.k.size == 0
        assert np.isnan(s.marks["aborted"][1][0])  # no SAE to put it at

    def test_downsampled_hundred_thousand_batches(self):
        k = np.arange(1, 100_001)
        sae = 1e3 + np.cos(k)
        sae[54_321] = 1.0
        s = sae_series("a", k, sae, [], max_points=1000)
        assert s.k.size <= 1000 and s.batches == 100_000 and s.best_k == 54_322

    def test_shape_mismatch(self):
        with pytest.raises(PlottingError, match="k and sae must be 1-D of equal length"):
            sae_series("a", [1, 2], [1.0])


#: A design description as the store keeps it (describe_design): infinities as text.
BOUNDED = {
    "reference": [0.0, 1.0, 2.0, 3.0],
    "constraints": {
        "u": {"lower": "-inf", "upper": 5.0},
        "rate": None,
        "outputs": [[1, {"lower": [0.0, -1.0, -2.0, -3.0], "upper": "inf"}]],
    },
}


class TestLastBatch:
    def test_bounds_and_downsampling(self):
        y = np.array([[0, 1, 2, 3], [10, 11, 12, 13]], dtype=float)
        lb = last_batch(BOUNDED, y, [4.0, 5.0, 6.0, 7.0], max_points=2)
        # T + 1 = 4 samples, at most 2: every ceil(4 / 2) = 2nd, t = 0, 2, and the last, 3
        assert lb.t.tolist() == [0, 2, 3]
        assert lb.outputs[1].tolist() == [10, 12, 13] and lb.reference.tolist() == [0, 2, 3]
        assert lb.bounds["u"][0].tolist() == [-np.inf] * 3 and lb.bounds["u"][1].tolist() == [5] * 3
        assert lb.bounds["y1"][0].tolist() == [0, -2, -3]
        assert set(lb.bounds) == {"u", "y1"}

    def test_no_constraints(self):
        lb = last_batch({"reference": [1.0, 2.0], "constraints": None}, [[1, 2], [3, 4]], [0, 0])
        assert lb.bounds == {} and lb.t.tolist() == [0, 1]

    def test_from_a_real_design(self, tmp_path):
        sc = load_scenario(write_scenario(tmp_path))
        run_campaign(sc, tmp_path / "s.db", 1, solutions=["solution2"])
        with LearningStore(tmp_path / "s.db", readonly=True) as st:
            mem = st.state("solution2").memory
            lb = last_batch(st.design("solution2"), mem.y, mem.u)
        assert lb.bounds["u"][0].tolist() == [-100.0] * 41  # the scenario's u bounds
        assert lb.bounds["u"][1].tolist() == [100.0] * 41

    def test_wrong_length(self):
        with pytest.raises(PlottingError, match=r"T \+ 1 = 2 \(the reference\)"):
            last_batch({"reference": [1.0, 2.0]}, [[1, 2, 3]], [0, 0, 0])


class TestHeatmap:
    def test_hand_computed_grid(self):
        e = [[1, 3, 5, 7], [2, 4, 6, 8], [0, 0, 1, 1]]
        hm = error_heatmap([1, 2, 4], e, max_rows=2, max_cols=2)
        # 4 samples in 2 columns of 2; batches 1..4 in 2 rows of 2: row 0 holds batch 2
        # (the later of 1 and 2), row 1 batch 4 (batch 3 was not seen)
        assert (hm.k0, hm.dk, hm.dt) == (1, 2, 2)
        assert hm.image.tolist() == [[3.0, 7.0], [0.0, 1.0]]

    def test_gaps_are_nan_and_grid_bounded(self):
        k = [1, 500, 1000]
        hm = error_heatmap(k, np.ones((3, 1001)), max_rows=100, max_cols=50)
        assert hm.image.shape[0] <= 100 and hm.image.shape[1] <= 50
        assert np.isnan(hm.image).any() and np.nanmax(hm.image) == 1.0

    def test_empty(self):
        assert error_heatmap([], []).image.shape == (0, 0)

    def test_batches_must_increase(self):
        with pytest.raises(PlottingError, match="k increasing"):
            error_heatmap([2, 1], [[0.0], [0.0]])


class TestTimingEventsDesign:
    def test_timing_series(self):
        events = [
            ev(1, "a", 1, "timing", p50=0.001, p99=0.002, max=0.004, misses=0, unit="s"),
            ev(2, "b", 1, "timing", p50=9.0),
            ev(3, "a", 2, "timing", p50=0.001, max=0.02, deadline_misses=3, unit="s"),
        ]
        tm = timing_series("a", events)
        assert tm.k.tolist() == [1, 2] and tm.misses.tolist() == [0, 3]
        assert np.isnan(tm.p99[1]) and tm.max.tolist() == [0.004, 0.02] and tm.unit == "s"
        assert timing_series("a", events, max_points=1).k.tolist() == [2]

    def test_event_rows_newest_first_without_timing(self):
        events = [
            ev(1, "a", 3, "aborted", reason="r"),
            ev(2, "a", 3, "timing", p50=1.0),
            ev(3, "a", 4, "warn", reason="SAE rising", ratio=1.5),
        ]
        rows = event_rows(events)
        assert rows == [(3, "a", 4, "warn", "SAE rising; ratio = 1.5"), (1, "a", 3, "aborted", "r")]
        assert len(event_rows(events, limit=1)) == 1

    def test_design_rows(self, tmp_path):
        run_campaign(load_scenario(write_scenario(tmp_path)), tmp_path / "s.db", 1)
        with LearningStore(tmp_path / "s.db", readonly=True) as st:
            rows = dict(design_rows(st.design("solution2")))
            base = dict(design_rows(st.design("solution1")))
        assert rows["horizons"] == "N = 5, M = 2"  # the scenario's [design]
        assert rows["beta"] == "10 (x5)" and rows["gamma"] == "100 (x2)"
        assert "u = lower = -100; upper = 100" in rows["constraints"]
        assert "beta" not in base and base["form"].startswith("BaselineController")


class TestWatcher:
    def test_reads_only_what_is_new(self, tmp_path):
        sc = load_scenario(write_scenario(tmp_path))
        db = tmp_path / "w.db"
        run_campaign(sc, db, 3)
        w = StoreWatcher(db, buffer=2)
        assert w.poll() is True and w.error is None
        assert list(w.entries) == ["solution1", "solution2"]
        assert w.entries["solution2"].k.tolist() == [1, 2, 3]
        assert w.poll() is False  # nothing committed since: data_version unchanged
        resume_campaign(db, batches=7)
        assert w.poll() is True
        view = w.entries["solution2"]
        with LearningStore(db, readonly=True) as st:
            hist = st.history("solution2")
            mem = st.state("solution2").memory
        np.testing.assert_array_equal(view.k, hist.k)  # the increments add up to all of it
        np.testing.assert_array_equal(view.sae, hist.sae)
        assert view.batches == 7 and view.last[0] == 7
        np.testing.assert_array_equal(view.last[1], mem.y)
        assert [k for k, _ in view.seen] == [3, 7]  # the batches seen while watching
        assert [(e.name, e.k, e.kind) for e in w.marks] == [
            ("solution1", ABORTED, "aborted"),
            ("solution2", ABORTED, "aborted"),
        ]
        assert w.campaign["batches"] == 7 and w.reads == 2 and w.polls == 3
        w.close()

    def test_a_stopped_entry(self, tmp_path):
        # With T = 1300, Solution 1 diverges within batch 1 on the paper's plant
        # (test_campaign.py, test_diverging_solution_is_stopped_and_the_other_goes_on)
        d = paper_scenario().to_dict()
        d["T"] = 1300
        d["reference"] = {"initial": 200.0, "steps": [{"at": 650, "value": 300.0}]}
        run_campaign(scenario_from_dict(d), tmp_path / "s.db", 1)
        w = StoreWatcher(tmp_path / "s.db")
        w.poll()
        one, two = w.entries["solution1"], w.entries["solution2"]
        assert one.stopped["k"] == 1 and "diverged at batch 1" in one.stopped["reason"]
        assert one.k.size == 0 and one.last is None and one.batches == 0  # nothing to draw
        assert two.stopped is None and two.batches == 1
        w.close()

    def test_waits_for_a_missing_store(self, tmp_path):
        w = StoreWatcher(tmp_path / "later.db")
        assert w.poll() is True and "no store at" in w.error
        assert w.poll() is False  # the same error: nothing to redraw
        assert not (tmp_path / "later.db").exists()  # a reader creates nothing

    def test_holds_no_lock(self, tmp_path):
        sc = load_scenario(write_scenario(tmp_path))
        db = tmp_path / "w.db"
        run_campaign(sc, db, 2)
        w = StoreWatcher(db)
        w.poll()
        con = sqlite3.connect(db, timeout=0, isolation_level=None)
        con.execute("BEGIN IMMEDIATE")  # a writer gets the write lock at once
        con.execute("COMMIT")
        # and a full checkpoint is not held back by a read transaction left open
        assert con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] == 0
        con.close()
        w.close()

    def test_bad_buffer(self, tmp_path):
        with pytest.raises(StoreError, match="buffer must be an integer >= 1"):
            StoreWatcher(tmp_path / "x.db", buffer=0)
        with pytest.raises(StoreError, match="profiles must be an integer >= 2, got 1"):
            StoreWatcher(tmp_path / "x.db", profiles=1)

    def test_heat_map_of_batches_written_before_it_started(self, tmp_path):
        # The campaign runs 6 batches before the watcher opens the store: the heat map
        # still holds all 6 (the store's error profiles), not only the last one seen.
        sc = load_scenario(write_scenario(tmp_path))
        db = tmp_path / "h.db"
        run_campaign(sc, db, 6)
        w = StoreWatcher(db)
        w.poll()
        view = w.entries["solution2"]
        with LearningStore(db, readonly=True) as st:
            stored = st.errors("solution2")
            mem = st.state("solution2").memory
        assert view.profile_k.tolist() == stored.k.tolist() == [1, 2, 3, 4, 5, 6]
        np.testing.assert_array_equal(view.profiles, stored.profiles)
        assert [k for k, _ in view.seen] == [6]  # the rolling buffer alone: one batch
        hm = error_heatmap(view.profile_k, view.profiles)
        # T + 1 = 41 <= 128 samples: one bin per sample, so row 6 is y_r - y_0 of the
        # last batch itself (in float32)
        ref = np.asarray(view.design["reference"])
        assert hm.image.shape == (6, 41) and hm.k0 == 1 and hm.dk == 1
        np.testing.assert_array_equal(hm.image[5], (ref - mem.y[0]).astype(np.float32))
        resume_campaign(db, batches=9)
        assert w.poll() is True
        assert view.profile_k.tolist() == list(range(1, 10))  # read incrementally
        w.close()

    def test_profiles_thinned_over_the_whole_campaign(self):
        # 1000 batches kept in at most 10 rows: stride 128 (stride 64 would keep the 16
        # batches 1, 65, ..., 961 and the latest, 17 > 10), so 1 + 128 i for i = 0..7
        # and the latest, 1000; the same whether they come in one page or one by one.
        k = np.arange(1, 1001)
        p = np.repeat(k[:, None], 3, axis=1).astype(np.float32)  # profile = its batch
        edges = np.array([0, 1, 2, 3])
        whole, single = EntryView("a", {}), EntryView("a", {})
        whole.keep_profiles(k, p, edges, 10)
        for i in range(k.size):
            single.keep_profiles(k[i : i + 1], p[i : i + 1], edges, 10)
        expected = [1 + 128 * i for i in range(8)] + [1000]
        assert whole.profile_k.tolist() == single.profile_k.tolist() == expected
        assert whole.stride == single.stride == 128
        assert whole.profiles[:, 0].tolist() == expected  # each row the profile of its batch

    def test_store_without_profiles_falls_back_to_the_batches_seen(self, tmp_path):
        sc = load_scenario(write_scenario(tmp_path))
        db = tmp_path / "v2.db"
        run_campaign(sc, db, 3)
        con = sqlite3.connect(db)  # as a version-2 store holds it: no error column
        con.execute("ALTER TABLE history DROP COLUMN error")
        con.execute("PRAGMA user_version = 2")
        con.commit()
        con.close()
        w = StoreWatcher(db)
        assert w.poll() is True and w.error is None
        view = w.entries["solution2"]
        assert view.profile_k.size == 0 and view.edges is None
        assert [k for k, _ in view.seen] == [3]
        w.close()


class TestApp:
    """The page's Python side, without a browser (the browser test below shows it)."""

    def test_stream_then_downsample_and_timing(self, tmp_path):
        pytest.importorskip("panel", reason="the dashboard extra: panel")
        from cascade_ilc.dashboard.app import Dashboard

        sc = load_scenario(write_scenario(tmp_path))
        db = tmp_path / "a.db"
        run_campaign(sc, db, 3)
        with LearningStore(db) as st:  # as live control records it (p50, p99, max in s)
            st.record_event(
                "solution2", 3, "timing", {"p50": 1e-3, "p99": 2e-3, "max": 4e-3, "misses": 1}
            )
            st.set_meta({"analysis": "a writer's own key"})  # not the page's to show
            rows = design_rows(st.design("solution2"))
        page = Dashboard(str(db), interval=1000, max_points=10)
        # the design in force: the rows of the store's design description, nothing else
        table = page.design.object
        assert table.count("<tr>") == len(rows) + 1 and "a writer" not in table
        assert all(f"<td>{html.escape(label)}</td>" in table for label, _ in rows)
        src = page.sources["solution2"]
        assert list(src.data["k"]) == [1, 2, 3] and page.sent["solution2"] == 3
        figs = page.figs["solution2"]  # the last entry is shown in detail
        # the heat map: batches 1..3 written before the page opened, over t = 0..T + 1
        assert figs["heat"].data["image"][0].shape == (3, 41) and figs["heat"].data["dw"] == [41]
        assert "batches 1..3 from the store" in figs["heat_fig"].title.text
        assert list(figs["timing"].data["misses"]) == [1] and figs["live"].visible
        assert 'data-entry="solution2">3</span> of 3' in page.status.object
        resume_campaign(db, batches=8)
        page.update()
        assert list(src.data["k"]) == list(range(1, 9)) and page.sent["solution2"] == 8  # streamed
        resume_campaign(db, batches=12)
        page.update()
        # 12 batches > max_points = 10: min-max decimated (5 runs of 2 or 3 batches: the
        # lowest and highest of each) and sent whole
        assert len(src.data["k"]) <= 10 and page.sent["solution2"] == -1
        assert page.best.data["k"][1] in list(src.data["k"])  # the best batch is drawn
        assert list(page.marks["aborted"].data["k"]) == [ABORTED, ABORTED]
        t, hi = figs["u"].data["t"], figs["u"].data["hi"]
        assert len(t) <= 11 and set(hi) == {100.0}  # the u bound of the scenario, 0..T kept
        page.watcher.close()

    def test_missing_extra_is_named(self, tmp_path, monkeypatch):
        run_campaign(load_scenario(write_scenario(tmp_path)), tmp_path / "s.db", 1)
        monkeypatch.setitem(sys.modules, "panel", None)  # as if Panel were not installed
        with pytest.raises(ImportError, match=r"pip install 'cascade-ilc\[dashboard\]'"):
            serve(tmp_path / "s.db")


# -- the page in a real browser ---------------------------------------------------------

#: The campaign writer of the browser test: batch 1 at once (so the store exists), then
#: waits for the file GO, then the other batches with a pause after each one; at the end
#: Solution 1 is stopped, with a `stop` event, as an operator or a supervisor would.
WRITER = """
import sys, time
from pathlib import Path
from cascade_ilc import LearningStore, load_scenario, make_controller, run_campaign
scen, store, total, pause, go = sys.argv[1:]
sc = load_scenario(scen)
run_campaign(sc, store, 1)
for _ in range(600):
    if Path(go).exists():
        break
    time.sleep(0.1)
run_campaign(sc, store, int(total), on_batch=lambda k, s: time.sleep(float(pause)))
time.sleep(float(pause))
with LearningStore(store) as st:
    st.attach("solution1", make_controller(sc, "solution1"))
    with st.transaction():
        st.save([], stopped={"solution1": "stopped by the operator"})
        st.record_event("solution1", int(total), "stop", {"reason": "stopped by the operator"})
"""

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what, check, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(Exception):  # not there yet (a page being redrawn, ...)
            value = check()
            if value:
                return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@contextlib.contextmanager
def process(args, log):
    with open(log, "w") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, 15)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, 9)
                proc.wait(10)


def page_state(page):
    """Batch counters, SAE points per entry (in the browser's Bokeh models), aborted marks."""
    cells = page.locator(".batch-counter").evaluate_all(  # one snapshot of the status
        "els => els.map(e => [e.dataset.entry, e.textContent])"
    )
    counters = {name: int(text) for name, text in cells}
    js = """names => {
        const doc = Bokeh.documents[0];
        const pts = {};
        for (const n of names) { pts[n] = doc.get_model_by_name('sae:' + n).data.k.length; }
        const ab = doc.get_model_by_name('aborted').data;
        return [pts, Array.from(ab.k), Array.from(ab.entry)];
    }"""
    pts, ab_k, ab_entry = page.evaluate(js, list(counters))
    return counters, pts, sorted(zip(ab_entry, ab_k, strict=True))


def test_page_in_chromium(tmp_path):
    if not CHROMIUM.exists():
        pytest.skip(
            "Debian's chromium is not installed (/usr/bin/chromium missing); `make test` "
            "installs it with apt-get where it can"
        )
    playwright = pytest.importorskip("playwright.sync_api", reason="the test extra: playwright")
    scen = write_scenario(tmp_path)
    db, go, total = tmp_path / "live.db", tmp_path / "go", 9
    port = free_port()
    writer = [sys.executable, "-c", WRITER, str(scen), str(db), str(total), "0.7", str(go)]
    server = [sys.executable, "-m", "cascade_ilc.cli", "dashboard", "--store", str(db)]
    server += ["--port", str(port), "--interval", "200"]
    with process(writer, tmp_path / "writer.log") as camp:

        def first_batch():
            with LearningStore(db, readonly=True) as st:
                return [st.batches(n) for n in st.names] == [1, 1]

        wait_for("the store's first batch", first_batch, 60)
        with process(server, tmp_path / "server.log"):
            url = f"http://127.0.0.1:{port}/"

            def up():
                with contextlib.suppress(OSError):
                    return urllib.request.urlopen(url, timeout=2).status == 200

            wait_for("the dashboard to answer", up, 90)
            profile = tempfile.mkdtemp(prefix="chromium-")
            try:
                with playwright.sync_playwright() as p:
                    browser = p.chromium.launch_persistent_context(
                        profile,
                        executable_path=str(CHROMIUM),
                        headless=True,
                        args=CHROMIUM_ARGS,
                        viewport={"width": 1400, "height": 1500},
                    )
                    try:
                        page = browser.new_page()
                        # the page needs nothing from outside this machine
                        outside = []
                        page.route(
                            "**/*",
                            lambda r: (
                                r.continue_()
                                if r.request.url.startswith(url)
                                else (outside.append(r.request.url), r.abort())
                            ),
                        )
                        page.goto(url, timeout=60_000)
                        page.wait_for_selector(".batch-counter", timeout=60_000)
                        one = {"solution1": 1, "solution2": 1}
                        wait_for("batch 1 on the page", lambda: page_state(page)[0] == one, 30)
                        counters, pts, _ = page_state(page)
                        assert counters == one and pts == one  # one SAE point per batch
                        go.touch()  # the campaign goes on while the page is open

                        # the counter and the plot update in one poll but reach the page as
                        # separate messages: wait until a snapshot shows both at batch >= 3
                        def advanced():
                            counters, pts, _ = page_state(page)
                            return pts["solution2"] == counters["solution2"] >= 3  # one per batch

                        wait_for("batch 3 on the page, counter and plot", advanced, 60)
                        wait_for("the campaign to end", lambda: camp.poll() is not None, 120)
                        assert camp.returncode == 0
                        every = {"solution1": total, "solution2": total}
                        wait_for(
                            f"batch {total} on the page, counter and plot",
                            lambda: page_state(page)[:2] == (every, every),
                            30,
                        )
                        _, _, aborted = page_state(page)
                        assert aborted == [("solution1", ABORTED), ("solution2", ABORTED)]
                        # the stopped entry, with its reason, and its supervisor mark
                        states = ["stopped at batch 10: stopped by the operator", "running"]
                        wait_for(
                            "the stop on the page",
                            lambda: page.locator(".state").all_inner_texts() == states,
                            30,
                        )
                        marks = page.locator(".marks").all_inner_texts()
                        assert marks == ["1 aborted, 1 supervisor", "1 aborted"]
                        stop = page.evaluate(
                            "() => Array.from(Bokeh.documents[0]"
                            ".get_model_by_name('supervisor').data.k)"
                        )
                        assert stop == [total]  # the batch the stop event names
                        # the heat map, from the store's error profiles, holds every batch (batch 1
                        # was written before the page opened): a row per batch, a column per sample
                        heat = page.evaluate(
                            "() => Array.from(Bokeh.documents[0]"
                            ".get_model_by_name('heat:solution2').data.image[0].shape)"
                        )
                        assert heat == [total, 41]
                        assert outside == []
                        # while the page is open and polling, a writer locks the store at
                        # once and can checkpoint all of the WAL (no read left open)
                        con = sqlite3.connect(db, timeout=0, isolation_level=None)
                        try:
                            con.execute("BEGIN IMMEDIATE")
                            con.execute("COMMIT")
                            busy = [
                                con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0]
                                for _ in range(5)
                            ]
                        finally:
                            con.close()
                        assert 0 in busy
                        out = ROOT / "out"
                        out.mkdir(exist_ok=True)
                        page.screenshot(path=str(out / "dashboard_test.png"), full_page=True)
                    finally:
                        browser.close()
            finally:
                shutil.rmtree(profile, ignore_errors=True)
