"""The dashboard's cost per poll on a store of 10^5 batches per entry.

The store is made by a real campaign (2 entries, T = 40, 1 batch), whose history is then
extended to 10^5 batches per entry with synthetic rows (SAE, digest and error profile),
written straight
into the ``history`` table, with an ``aborted`` event every 1000 batches: running 10^5
batches would take minutes (bench_store.py does) and the dashboard reads only these rows.
Reported: the first poll (reads everything), a poll with nothing new (``PRAGMA
data_version`` only), a poll after one more batch, and the plot data of one entry (SAE
series, heat map).
"""

from __future__ import annotations

import sqlite3
import tempfile
import time
from pathlib import Path

import numpy as np

from cascade_ilc import LearningStore, paper_scenario, run_campaign
from cascade_ilc.dashboard import StoreWatcher, error_heatmap, sae_series
from cascade_ilc.scenarios import scenario_from_dict

BATCHES = 100_000


def _store(path: Path) -> None:
    d = paper_scenario().to_dict()
    d["T"] = 40
    d["reference"] = {"initial": 200.0, "steps": [{"at": 20, "value": 300.0}]}
    run_campaign(scenario_from_dict(d), path, 1)
    rng = np.random.default_rng(0)
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("BEGIN")
    profile = rng.normal(size=41).astype("<f4").tobytes()  # T + 1 = 41 bins
    for name in ("solution1", "solution2"):
        rows = (
            (name, k, float(s), "0" * 64, profile)
            for k, s in enumerate(rng.uniform(1, 2, BATCHES), 2)
        )
        con.executemany("INSERT INTO history VALUES (?, ?, ?, ?, ?)", rows)
    con.execute("COMMIT")
    con.close()
    with LearningStore(path) as st, st.transaction():
        for k in range(1000, BATCHES, 1000):
            st.record_event("solution2", k, "aborted", {"reason": "synthetic"})


def _time(fn, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def run() -> dict[str, float]:
    """Time the polls and the plot data; print them; return the figures."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.db"
        _store(path)
        w = StoreWatcher(path)
        start = time.perf_counter()
        w.poll()
        first = time.perf_counter() - start
        idle = _time(w.poll, 50)
        con = sqlite3.connect(path, isolation_level=None)
        k = [BATCHES + 2]  # batch 1 ran, 2..BATCHES + 1 are synthetic

        def one_more() -> None:
            con.execute(
                "INSERT INTO history VALUES ('solution2', ?, 1.5, ?, zeroblob(164))",
                (k[0], "0" * 64),
            )  # another process commits a batch
            k[0] += 1
            assert w.poll()

        step = _time(one_more, 20)
        con.close()
        view = w.entries["solution2"]
        series = _time(
            lambda: sae_series("solution2", view.k, view.sae, w.marks, max_points=2000), 10
        )
        s = sae_series("solution2", view.k, view.sae, w.marks, max_points=2000)
        heat = _time(lambda: error_heatmap(view.profile_k, view.profiles), 10)
        hm = error_heatmap(view.profile_k, view.profiles)
        w.close()
    figures = {
        "batches_per_entry": int(view.k.size),
        "first_poll_s": first,
        "idle_poll_ms": idle * 1e3,
        "poll_after_one_batch_ms": step * 1e3,
        "sae_series_ms": series * 1e3,
        "points_sent": int(s.k.size),
        "marks": int(s.marks["aborted"][0].size),
        "profiles_kept": int(view.profile_k.size),
        "heatmap_ms": heat * 1e3,
        "heatmap_rows": int(hm.image.shape[0]),
    }
    for key, value in figures.items():
        print(f"{key:>26}: {value:.4g}" if isinstance(value, float) else f"{key:>26}: {value}")
    return figures


if __name__ == "__main__":
    run()
