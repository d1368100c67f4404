"""Cost of the 2D analysis (issue 4, targets).

1. The paper's scenario (T = 200), both solutions: the full analysis (time and batch
   directions, the exact transient ``max_k ||Φ^k||`` over K = 300 batches, the predicted
   SAE of every batch, the limit, the frequency view) against a pure-Python simulation
   of the same 300 noise-free batches (``simulate`` with the step-by-step controllers).
2. Growth with T (T = 100 .. 2000, Solution 2 on the paper's plant, step at T/2): time and
   peak memory (``tracemalloc``, which numpy reports its arrays to) of the analysis
   without the transient norms and with them over K = 10 batches; the exponents of a
   power law fitted to the last three points.

3. The stages of ``cascade-ilc analyze examples/paper.toml`` (issue 10, item 3: within 6x
   the time of importing numpy, scipy and matplotlib): wall and CPU seconds of each
   stage the command runs, their sum beside 6x that baseline (measured in the same run,
   interleaved with the stages, the minimum). CPU seconds are what the stages cost on a loaded
   machine, where the wall time mostly measures the other processes.

Quick mode (``make bench``): the growth table over T = 100, 150, 200 only; ``--full`` up
to 2000 and the stages of ``analyze`` (minutes; alone: ``--stages``). Run standalone with
``python bench/bench_analysis.py [--full | --stages]`` or through ``make bench``. The times
depend on the BLAS threads (``OPENBLAS_NUM_THREADS``) and on the load of the
machine: a loaded 2-core machine runs dense linear algebra faster with one thread.
"""

from __future__ import annotations

import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from cascade_ilc.analysis import analyze, analyze_scenario
from cascade_ilc.scenarios import make_controller, make_design, paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate

BATCHES = 300
SIZES = (100, 200, 500, 1000, 2000)
#: The growth table in quick mode (``make bench``; ``--full`` runs ``SIZES``).
QUICK_SIZES = (100, 150, 200)
TRANSIENT_BATCHES = 10


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def _traced(fn):
    """``fn()``, its time and the peak of the memory allocated while it ran (MB)."""
    tracemalloc.start()
    try:
        out, seconds = _timed(fn)
        peak = tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()
    return out, seconds, peak


def paper_against_simulation() -> dict:
    """Analysis of both solutions against a pure-Python simulation of 300 batches."""
    sc = paper_scenario()
    d = np.stack([spec.repeatable(sc.T) for spec in sc.disturbances])
    out = {}
    print(f"paper scenario, T = {sc.T}, {BATCHES} batches, no noise")
    print(f"{'solution':<10} {'analysis s':>11} {'simulation s':>13} {'ratio':>7}  verdict")
    for key in ("solution1", "solution2"):
        a, t_an = _timed(lambda k=key: analyze_scenario(sc, k, batches=BATCHES))
        run, t_sim = _timed(
            lambda k=key: simulate(
                make_controller(sc, k), CascadePlant(sc.plant), Disturbances(list(d), BATCHES)
            )
        )
        gap = float(np.max(np.abs(a.batch.predicted_sae / run.sae - 1.0)))
        out[key] = {
            "analysis_s": t_an,
            "simulation_s": t_sim,
            "verdict": a.verdict.kind,
            "spectral_radius": a.verdict.spectral_radius,
            "predicted_vs_simulated_sae_max_rel_gap": gap,
        }
        print(f"{key:<10} {t_an:>11.2f} {t_sim:>13.2f} {t_sim / t_an:>7.1f}  {a.verdict.kind}")
    both_an = sum(v["analysis_s"] for v in out.values())
    both_sim = sum(v["simulation_s"] for v in out.values())
    print(f"both: analysis {both_an:.2f} s, simulation {both_sim:.2f} s")
    out["both"] = {"analysis_s": both_an, "simulation_s": both_sim}
    return out


def growth_with_T(sizes: tuple[int, ...] = SIZES) -> dict:
    """Time and peak memory of the analysis for T = 100 .. 2000."""
    sc = paper_scenario()
    design = make_design(sc, "solution2")
    rows = []
    print(f"\nSolution 2 on the paper's plant; transient over K = {TRANSIENT_BATCHES} batches")
    print(f"{'T':>6} {'no norms s':>11} {'MB':>8} {'with norms s':>13} {'MB':>8}  rho")
    for T in sizes:
        t = np.arange(T + 1)
        ref = np.where(t < (T + 1) // 2, 200.0, 300.0)
        d = np.stack([5.0 * np.sin(0.05 * t), np.zeros(T + 1)])

        def run(transient, ref=ref, d=d):
            return analyze(design, sc.plant, ref, d, batches=TRANSIENT_BATCHES, transient=transient)

        a, s0, m0 = _traced(lambda: run(False))
        _, s1, m1 = _traced(lambda: run(True))
        rows.append(
            {
                "T": T,
                "seconds_without_norms": s0,
                "peak_mb_without_norms": m0,
                "seconds": s1,
                "peak_mb": m1,
                "spectral_radius": a.verdict.spectral_radius,
                "verdict": a.verdict.kind,
            }
        )
        print(
            f"{T:>6} {s0:>11.2f} {m0:>8.1f} {s1:>13.2f} {m1:>8.1f}  {a.verdict.spectral_radius:.6f}"
        )
    logT = np.log([r["T"] for r in rows[-3:]])
    fits = {
        name: float(np.polyfit(logT, np.log([r[name] for r in rows[-3:]]), 1)[0])
        for name in ("seconds", "peak_mb", "seconds_without_norms")
    }
    print(
        f"growth (last three points): time ~ T^{fits['seconds']:.2f}, "
        f"memory ~ T^{fits['peak_mb']:.2f}"
    )
    return {"rows": rows, "exponents": fits}


def _import_baseline() -> float:
    """Wall seconds of ``python -c "import numpy, scipy, matplotlib"``."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import numpy, scipy, matplotlib"], check=True)
    return time.perf_counter() - start


def analyze_stages() -> dict:
    """Wall and CPU seconds of every stage of ``cascade-ilc analyze examples/paper.toml``."""
    from threadpoolctl import threadpool_limits

    from cascade_ilc import cli
    from cascade_ilc.scenarios import load_scenario

    sc = load_scenario(Path(__file__).parent.parent / "examples" / "paper.toml")
    K = cli.ANALYZE_BATCHES
    work = {
        "analysis": lambda key: analyze_scenario(sc, key, batches=K),
        "noise-free run": lambda key: cli._noise_free_run(sc, key, K),
        "tuning maps": lambda key: [cli._tuning_map(j) for j in cli._tuning_jobs(sc, key).values()],
        "largest perturbation": lambda key: cli._margin(sc, key),
    }
    base, rows = _import_baseline(), {}
    print("cascade-ilc analyze examples/paper.toml, by stage (one BLAS thread)")
    print(f"{'stage':<34} {'wall s':>8} {'CPU s':>8}")
    with threadpool_limits(limits=1, user_api="blas"):
        for key in ("solution1", "solution2"):
            for what, fn in work.items():
                wall, cpu = time.perf_counter(), time.process_time()
                fn(key)
                rows[f"{key}: {what}"] = (time.perf_counter() - wall, time.process_time() - cpu)
                print(f"{key + ': ' + what:<34} {rows[f'{key}: {what}'][0]:8.2f} "
                      f"{rows[f'{key}: {what}'][1]:8.2f}")  # fmt: skip
                base = min(base, _import_baseline())  # interleaved
    wall = sum(r[0] for r in rows.values())
    cpu = sum(r[1] for r in rows.values())
    print(f"{'all stages (figures aside)':<34} {wall:8.2f} {cpu:8.2f}   target <= 6 x {base:.2f} s "
          f"= {6 * base:.2f} s: {'met' if wall <= 6 * base else 'NOT met'}")  # fmt: skip
    return {"stages": rows, "wall": wall, "cpu": cpu, "import_baseline": base}


def run(full: bool = False) -> dict:
    """Every benchmark; returns their figures (``QUICK_SIZES`` only, unless ``full``)."""
    sizes = SIZES if full else QUICK_SIZES
    print(f"growth with T over T = {sizes} ({'full' if full else 'quick'} mode)")
    out = {"paper": paper_against_simulation(), "growth": growth_with_T(sizes)}
    if full:
        out["analyze_stages"] = analyze_stages()
    return out


if __name__ == "__main__":
    if "--stages" in sys.argv:
        analyze_stages()
    else:
        run(full="--full" in sys.argv)
