"""Long runs with a learning store (issue 5, item 6): memory and time per batch stay flat.

A campaign of 10^5 batches of Solution 2 (the integrated law (33), step by step:
``start_batch`` / ``step`` / ``observe_inner`` / ``end_batch`` for every sample, via
:func:`cascade_ilc.campaign.run_campaign`) on the paper's process and design (section 5)
with its noise (45), every batch committed to an SQLite store in its own transaction.
Every 1 % of the run it records the wall time of the last batches, the resident set
size (current, from ``/proc/self/statm``, and peak, ``ru_maxrss``) and the store's size.

Why T = 20: the cost is ``batches x (T + 1)`` samples through the pure-Python step API
(about 35-50 us per sample for the controller and the plant) plus, per batch, the noise
of (45) and the commit (an ``fsync`` with the default ``synchronous = FULL``: 0.1-1 ms
on this machine), so 10^5 batches of T = 20 take 1.5-3 minutes on one core; the
paper's T = 200 would take half an hour. The reference is the paper's step profile
compressed to T = 20 (200, then 300 from t = 10). What is measured - whether memory and
time per batch grow with the number of batches - does not depend on T. A shorter run
with ``synchronous = NORMAL`` (no ``fsync``; a committed batch still survives a killed
process) shows what the ``fsync`` costs.

The SAE printed at the end is not the store's doing: on the paper's process and model
Solution 2 itself drifts along the batches after a few hundred of them, with or without
the noise (its SAE is lowest near batch 50, then grows), and at T = 20 it reaches about
1e7 by batch 10^5 (finite: no signal reaches the divergence limit).

Run standalone with ``python bench/bench_store.py [BATCHES]`` or through ``make bench``.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cascade_ilc.campaign import run_campaign
from cascade_ilc.scenarios import paper_scenario, scenario_from_dict
from cascade_ilc.store import LearningStore

BATCHES = 100_000
T = 20
NORMAL_BATCHES = 2_000
POINTS = 100  # records over the run


def scenario(T: int = T):
    """The paper's scenario (section 5), Solution 2 only, shortened to ``T``."""
    d = paper_scenario().to_dict()
    d.update(T=T, solutions=["solution2"], batches=1)
    d["reference"] = {"initial": 200.0, "steps": [{"at": T // 2, "value": 300.0}]}
    return scenario_from_dict(d)


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def campaign(batches: int, synchronous: str, folder: Path) -> dict:
    """Run a campaign, recording time, memory and store size ``POINTS`` times."""
    path = folder / f"campaign-{synchronous}.db"
    every = max(batches // POINTS, 1)
    marks = []
    last = [time.perf_counter(), time.process_time()]

    def on_batch(k: int, _sae: dict) -> None:
        if k % every == 0:
            now, cpu = time.perf_counter(), time.process_time()
            size = sum(p.stat().st_size for p in folder.glob(path.name + "*"))
            wall, cpu_per = (now - last[0]) / every, (cpu - last[1]) / every
            marks.append((k, wall, cpu_per, _rss_mib(), _peak_mib(), size / 2**20))
            last[:] = [now, cpu]

    start = time.perf_counter()
    result = run_campaign(
        scenario(), path, batches, seed=0, on_batch=on_batch, synchronous=synchronous
    )
    total = time.perf_counter() - start
    with LearningStore(path, create=False) as st:
        st.check()
        sae = st.history("solution2").sae
    k, per_batch, cpu, rss, peak, size = (np.array(col) for col in zip(*marks, strict=True))
    return {
        "batches": result.completed["solution2"],
        "seconds": total,
        "k": k.tolist(),
        "ms_per_batch": (1e3 * per_batch).tolist(),
        "cpu_ms_per_batch": (1e3 * cpu).tolist(),
        "rss_mib": rss.tolist(),
        "peak_rss_mib": peak.tolist(),
        "store_mib": size.tolist(),
        "sae_first_last": [float(sae[0]), float(sae[-1])],
        "sae_last_1000_mean": float(np.mean(sae[-1000:])),
    }


def _flat(values: list[float]) -> float:
    """Median of the last tenth over the median of the second tenth (1.0: flat).

    Medians, so that a moment when another process held the CPU or the disk does not
    pass for a trend.
    """
    n = len(values)
    first = np.median(values[n // 10 : 2 * n // 10]) if n >= 10 else values[0]
    return float(np.median(values[-max(n // 10, 1) :]) / first)


#: Length of the long campaign in the quick benchmark (``make bench`` without ``--full``).
QUICK_BATCHES = 2_000


def run(batches: int | None = None, full: bool = False) -> dict:
    """Run the long campaign (``FULL``) and a short ``NORMAL`` one; print a table.

    Parameters
    ----------
    batches : int, optional
        Length of the long campaign: :data:`BATCHES` with ``full``, else
        :data:`QUICK_BATCHES`.
    full : bool, optional
        The long measurement (``python bench/run.py --full``).

    Returns
    -------
    dict
        The measurements (see :func:`campaign`) of ``full`` (the long run) and
        ``normal``, and the flatness ratios of the long run.
    """
    if batches is None:
        batches = BATCHES if full else QUICK_BATCHES
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        long = campaign(batches, "FULL", folder)
        short = campaign(min(NORMAL_BATCHES, batches), "NORMAL", folder)
    out = {
        "T": T,
        "full": long,
        "normal": short,
        "time_ratio_last_vs_early": _flat(long["ms_per_batch"]),
        "cpu_ratio_last_vs_early": _flat(long["cpu_ms_per_batch"]),
        "rss_ratio_last_vs_early": _flat(long["rss_mib"]),
    }
    print(
        f"Long campaign: {long['batches']} batches of T = {T}, Solution 2, step by step, "
        "synchronous = FULL"
    )
    head = f"{'batch':>8} {'wall ms':>8} {'CPU ms':>7} {'RSS MiB':>8} {'peak MiB':>9}"
    print(head + f" {'store MiB':>10}   (per batch, over the last 1 % of the run)")
    n = len(long["k"])
    for i in sorted({0, 1, n // 10, n // 4, n // 2, 3 * n // 4, n - 1}):
        row = [long[name][i] for name in ("ms_per_batch", "cpu_ms_per_batch", "rss_mib")]
        print(
            f"{long['k'][i]:>8} {row[0]:>8.3f} {row[1]:>7.3f} {row[2]:>8.1f} "
            f"{long['peak_rss_mib'][i]:>9.1f} {long['store_mib'][i]:>10.2f}"
        )
    print(
        f"total {long['seconds']:.0f} s; median per batch, last tenth / second tenth: wall "
        f"{out['time_ratio_last_vs_early']:.3f}, CPU {out['cpu_ratio_last_vs_early']:.3f}, "
        f"RSS {out['rss_ratio_last_vs_early']:.3f}; peak RSS {max(long['peak_rss_mib']):.1f} MiB"
    )
    print(
        f"SAE (50): batch 1 {long['sae_first_last'][0]:.1f}, mean of the last 1000 "
        f"{long['sae_last_1000_mean']:.1f}"
    )
    print(
        f"synchronous = NORMAL ({short['batches']} batches): "
        f"{1e3 * short['seconds'] / short['batches']:.3f} ms/batch against "
        f"{1e3 * long['seconds'] / long['batches']:.3f} with FULL (the long run)"
    )
    return out


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else BATCHES)
