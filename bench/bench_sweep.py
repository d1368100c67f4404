"""Benchmark of sweeps: serial against 2 local worker processes, and the projection.

A sweep of 200 design points (Solution 2 on the paper's scenario, T = 200: N x gamma x
alpha) x 20 true plants (the paper's plant and 19 gain/time-constant draws) x 200
batches, one noise seed per plant: 200 x 20 x 200 x 201 = 1.6e8 closed-loop samples.
It is run

- serially, in this process (``run_sweep`` without an executor);
- on 2 local worker processes (the pool of ``cascade-ilc sweep --workers 2``);

into fresh results files, and the two results are compared (they must be identical).
Printed: the wall times and the speed-up; the scheduling overhead per point (the wall
time of 2 workers beyond half the serial compute time, per point, and the cost of a
task that computes nothing, per point of a chunk); and the projected time of the
issue's sweep of 200 points x 1000 plants x 1e4 batches (T = 200: 4e11 samples) on 1,
10 and 100 workers, from the measured cost per sample and overhead per point.

Run ``python bench/bench_sweep.py`` or ``make bench``.
"""

from __future__ import annotations

import math
import sqlite3
import tempfile
import time
from pathlib import Path

from cascade_ilc.sweep import run_points, run_sweep, sweep_from_dict
from cascade_ilc.sweep._run import _pool

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parent / "examples"

#: 5 x 10 x 4 = 200 design points.
SWEEP = {
    "scenario": "paper.toml",
    "batches": 200,
    "seed": 0,
    "noise_seeds": 1,
    "grid": {
        "N": [3, 4, 5, 6, 7],
        "gamma": [10.0, 15.0, 20.0, 30.0, 50.0, 70.0, 100.0, 150.0, 200.0, 300.0],
        "alpha": [0.5, 1.0, 2.0, 4.0],
    },
    "uncertainty": {"samples": 19, "seed": 1, "gain": [0.9, 1.1], "time_constant": [0.95, 1.05]},
}
#: The issue's sweep: design points x plants x batches (x T + 1 = 201 samples).
BIG = (200, 1000, 10_000)


def _rows(path: Path) -> list[tuple]:
    with sqlite3.connect(path) as db:
        return list(db.execute("SELECT idx, status, figures FROM points ORDER BY idx"))


def _compute_seconds(path: Path) -> float:
    with sqlite3.connect(path) as db:
        return float(db.execute("SELECT SUM(seconds) FROM points").fetchone()[0])


def run() -> dict:
    """Run the sweep serially and on 2 workers; print and return the figures.

    Returns
    -------
    dict
        Wall times, speed-up, overhead per point and the projections.
    """
    sweep = sweep_from_dict(SWEEP, base_dir=EXAMPLES)
    P = len(sweep.points())
    T1 = sweep.scenario.T + 1
    samples = P * sweep.members * sweep.batches * T1
    run_points(sweep, [0])  # compile / load the numba cache before timing
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        t, cpu = time.perf_counter(), time.process_time()
        serial = run_sweep(sweep, folder / "serial.sqlite")
        serial_s = time.perf_counter() - t
        serial_cpu = time.process_time() - cpu  # both threads: the kernel and the noise draws
        compute_s = _compute_seconds(folder / "serial.sqlite")
        with _pool(2) as pool:
            list(pool.map(run_points, [sweep, sweep], [[0], [1]]))  # start and warm the workers
            t = time.perf_counter()
            two = run_sweep(sweep, folder / "two.sqlite", executor=pool)
            two_s = time.perf_counter() - t
            t = time.perf_counter()
            empty = [pool.submit(run_points, sweep, []) for _ in range(200)]
            for f in empty:
                f.result()
            task_s = (time.perf_counter() - t) / 200 * 2  # 2 workers answer at once
        same = _rows(folder / "serial.sqlite") == _rows(folder / "two.sqlite")
    speedup = serial_s / two_s
    per_sample = compute_s / samples
    cpu_per_sample = serial_cpu / samples  # what a dedicated core would take, at most
    loss = max(0.0, 2 * two_s - compute_s) / (2 * two_s)  # idle or contended worker time
    overhead_point = task_s / two.chunk  # scheduling: an empty task, per point of a chunk
    big_points, big_plants, big_batches = BIG
    big_samples = big_points * big_plants * big_batches * T1
    point_s = big_plants * big_batches * T1 * cpu_per_sample
    rounds = {w: math.ceil(big_points / w) for w in (1, 10, 100)}  # one point per task
    projected = {w: r * (point_s + overhead_point) for w, r in rounds.items()}
    print(
        f"sweep: {P} points x {sweep.members} plants x {sweep.batches} batches x {T1} samples "
        f"= {samples:.3g} closed-loop samples, {serial.invalid} invalid"
    )
    print(f"{'run':<12} {'wall s':>8} {'points':>7} {'chunk':>6}")
    print(f"{'serial':<12} {serial_s:8.2f} {serial.computed:7d} {serial.chunk:6d}")
    print(f"{'2 workers':<12} {two_s:8.2f} {two.computed:7d} {two.chunk:6d}")
    print(f"speed-up 2 workers / serial: {speedup:.2f}x (target >= 1.7x); same results: {same}")
    print(
        f"serial: {compute_s:.2f} s of points = {per_sample * 1e9:.1f} ns per sample (wall), "
        f"{serial_cpu:.2f} s CPU = {cpu_per_sample * 1e9:.1f} ns per sample: the process had "
        f"{serial_cpu / serial_s:.2f} cores (the machine is shared; the engine draws noise in a "
        "thread beside its kernel)"
    )
    print(
        f"scheduling: an empty task costs {task_s * 1e3:.2f} ms = {overhead_point * 1e3:.3f} ms "
        f"per point in chunks of {two.chunk} ({overhead_point / (compute_s / P):.2%} of a "
        f"point's {compute_s / P * 1e3:.1f} ms); 2 workers: {loss:.1%} of their time beyond "
        "the serial compute (contention for the 2 cores, the last chunks)"
    )
    print(
        f"projected: {big_points} points x {big_plants} plants x {big_batches} batches "
        f"({big_samples:.2g} samples), one point = {point_s:.0f} s on a dedicated core (the "
        "CPU time per sample), one point per task:"
    )
    for w, s in projected.items():
        print(f"  {w:>4} workers: {s:10.0f} s = {s / 3600:7.2f} h")
    return {
        "points": P,
        "samples": samples,
        "serial_s": serial_s,
        "two_workers_s": two_s,
        "speedup": speedup,
        "identical": same,
        "ns_per_sample": per_sample * 1e9,
        "serial_cpu_s": serial_cpu,
        "cpu_ns_per_sample": cpu_per_sample * 1e9,
        "overhead_ms_per_point": overhead_point * 1e3,
        "overhead_fraction": overhead_point / (compute_s / P),
        "empty_task_ms": task_s * 1e3,
        "two_workers_loss": loss,
        "chunk": two.chunk,
        "projected_s": {str(w): s for w, s in projected.items()},
    }


if __name__ == "__main__":
    run()
