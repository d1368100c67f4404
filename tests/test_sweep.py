"""Sweeps: the description, per-point seeds, results that survive, executors.

Everything runs on loopback: a Dask ``LocalCluster`` on 127.0.0.1 (two worker
processes, one thread each, ``NUMBA_NUM_THREADS=OMP_NUM_THREADS=1``), a process pool,
and the ``cascade-ilc sweep`` command in a subprocess. The sweeps are tiny (T = 40,
a few batches) so that the file stays well under a minute.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from cascade_ilc import SweepError, load_sweep, run_sweep
from cascade_ilc.analysis import choose_filter, robustness, tuning_map, uncertainty_set
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.engine import DisturbanceDraw, perturbed_plants
from cascade_ilc.identification import BatchData, Identification, identify, plausible_plants
from cascade_ilc.models import SubProcess
from cascade_ilc.scenarios import load_scenario, make_design
from cascade_ilc.simulation import simulate_ensemble
from cascade_ilc.sweep import SweepResults, SweepTable, main_sweep, run_points, write_report
from cascade_ilc.sweep._points import _design
from cascade_ilc.sweep._run import _chunk_size
from cascade_ilc.sweep._uncertainty import _scaled_stage

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

#: The paper's scenario (examples/paper.toml) shortened to T = 40 and 4 batches.
SCENARIO = (
    (EXAMPLES / "paper.toml")
    .read_text(encoding="utf-8")
    .replace("T = 200", "T = 40")
    .replace("batches = 20", "batches = 4")
    .replace("at = 100", "at = 20")
)


def _scenario(tmp: Path):
    (tmp / "scenario.toml").write_text(SCENARIO, encoding="utf-8")
    return load_scenario(tmp / "scenario.toml")


def _sweep_file(tmp: Path, body: str, name: str = "sweep.toml") -> Path:
    (tmp / "scenario.toml").write_text(SCENARIO, encoding="utf-8")
    path = tmp / name
    path.write_text('scenario = "scenario.toml"\n' + textwrap.dedent(body), encoding="utf-8")
    return path


#: 2 x 2 x 2 = 8 points, of which the two with M = 3 > N = 2 have no design.
SMALL = """
batches = 4
seed = 7
noise_seeds = 2
chunk = 1
record = ["final", "best", "sae", "verdict", "constraints"]
[grid]
N = [2, 4]
M = [1, 3]
gamma = [10, 100]
[uncertainty]
samples = 2
seed = 3
gain = [0.9, 1.1]
time_constant = [0.95, 1.05]
"""


def _rows(path: Path) -> list[tuple]:
    """Everything recorded per point except who computed it and how long it took."""
    with sqlite3.connect(path) as db:
        return list(
            db.execute("SELECT idx, params, status, message, figures, sae FROM points ORDER BY idx")
        )


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The small sweep run serially in this process: the reference of every comparison."""
    tmp = tmp_path_factory.mktemp("serial")
    sweep = load_sweep(_sweep_file(tmp, SMALL))
    rep = run_sweep(sweep, tmp / "results.sqlite")
    return sweep, tmp / "results.sqlite", rep


@pytest.fixture(scope="module")
def client():
    """A LocalCluster of 2 worker processes on 127.0.0.1, closed after the module."""
    distributed = pytest.importorskip("distributed")
    old = {k: os.environ.get(k) for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ.update(NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")  # inherited by the workers
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address=None, silence_logs=40,
    )  # fmt: skip
    c = distributed.Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class TestDescription:
    def test_points_of_a_grid(self, serial):
        sweep, _, _ = serial
        pts = sweep.points()
        # itertools.product order: N slowest, gamma fastest (as in the file)
        assert len(pts) == 8 and pts[0] == {"N": 2, "M": 1, "gamma": 10.0}
        assert pts[-1] == {"N": 4, "M": 3, "gamma": 100.0}
        assert len(sweep.plants) == 3 and sweep.members == 6  # nominal + 2 draws, x 2 seeds

    def test_the_example_sweep_file(self):
        sweep = load_sweep(EXAMPLES / "sweeps" / "paper.toml")  # as documented in docs/sweep.md
        assert len(sweep.points()) == 3 * 3 * 4 and sweep.members == 8 * 2
        assert sweep.record == ("final", "best", "sae", "verdict")

    def test_noise_seeds_are_spawned_from_the_sweep_seed(self, serial):
        sweep, _, _ = serial
        child = np.random.SeedSequence(7).spawn(8)[5]  # the definition in the module docstring
        assert sweep.noise(5) == tuple(int(s) for s in child.generate_state(2, dtype=np.uint32))
        assert sweep.noise(5) != sweep.noise(6)

    def test_random_points_are_seeded_and_in_range(self, tmp_path):
        body = "seed = 4\n[random]\npoints = 30\nN = [3, 6]\ngamma = [1, 1000]\n"
        a = load_sweep(_sweep_file(tmp_path, body)).points()
        b = load_sweep(_sweep_file(tmp_path, body, "again.toml")).points()
        assert a == b and len(a) == 30
        assert all(3 <= p["N"] <= 6 and isinstance(p["N"], int) for p in a)
        assert all(1 <= p["gamma"] <= 1000 for p in a)

    @pytest.mark.parametrize(
        ("body", "match"),
        [
            ("[grid]\nQ = [1]\n", r"unknown key 'grid.Q'"),
            ("[grid]\nN = [2.5]\n", r"grid.N must be a non-empty list of integers"),
            ("[grid]\nN = []\n", r"grid.N must be a non-empty list of integers"),
            ("[random]\npoints = 3\ngamma = [0, 10]\n", r"gamma is drawn log-uniformly"),
            ("batches = 0\n[grid]\nN = [3]\n", r"batches must be an integer >= 1, got 0"),
            ("record = ['x']\n[grid]\nN = [3]\n", r"record: 'x' is not one of final"),
            ("[grid]\nN = [3]\n[random]\npoints = 2\n", r"exactly one of the tables"),
            ("[grid]\nN = [3]\n[uncertainty]\ngain = [1.2, 0.8]\n", r"uncertainty.gain must be"),
            ("solution = 'solution1'\n[grid]\ncutoff = [0.5]\n", r"'cutoff' is an option of"),
        ],
    )
    def test_bad_sweep_files_name_the_key(self, tmp_path, body, match):
        with pytest.raises(SweepError, match=match):
            load_sweep(_sweep_file(tmp_path, body))

    def test_beta_per_stage_and_the_filter_reach_the_design(self, tmp_path):
        path = tmp_path / "three.toml"
        three = (EXAMPLES / "three_stage.toml").resolve()
        body = "[grid]\nbeta1 = [1, 5]\nbeta2 = [7]\ncutoff = [0.5]\norder = [3]\n"
        path.write_text(f"scenario = {str(three)!r}\n{body}", encoding="utf-8")
        sweep = load_sweep(path)
        des = _design(sweep, sweep.points()[1])  # beta1 = 5, beta2 = 7
        N = sweep.scenario.design.N
        np.testing.assert_array_equal(des.weights.betas(2), [[5.0] * N, [7.0] * N])
        assert (des.learning_filter.cutoff, des.learning_filter.order) == (0.5, 3)


class TestUncertainty:
    def test_gain_scales_the_static_gain(self):
        st = SubProcess([1.0, -0.85], [1.0], "inner")  # (43): static gain 1 / 0.15
        out = _scaled_stage(st, 1.2, 1.0, "here")
        np.testing.assert_allclose(out.A, st.A)
        np.testing.assert_allclose(out.B, 1.2 * st.B)

    def test_time_constant_moves_the_pole_and_keeps_the_gain(self):
        st = SubProcess([1.0, -0.85], [1.0], "inner")
        out = _scaled_stage(st, 1.0, 2.0, "here")
        # τ -> 2τ: the pole p = 0.85 becomes p^(1/2); the static gain B(1)/A(1) stays 1/0.15
        np.testing.assert_allclose(out.A, [1.0, -np.sqrt(0.85)])
        np.testing.assert_allclose(out.B.sum() / out.A.sum(), 1.0 / 0.15)

    def test_second_order_stage_stays_real(self):
        st = SubProcess([1, -1.607, 0.6086], [0, 1.239, -0.9282], "cavity")  # (42)
        out = _scaled_stage(st, 0.9, 1.1, "here")
        p0, p1 = np.sort(np.roots(st.A)), np.sort(np.roots(out.A))
        np.testing.assert_allclose(p1, p0 ** (1 / 1.1))
        np.testing.assert_allclose(out.B.sum() / out.A.sum(), 0.9 * st.B.sum() / st.A.sum())


def _identification_report(tmp: Path) -> Path:
    """identification.json of 6 recorded open-loop batches (T = 40) of the paper's process.

    The stages (42)-(43) of examples/paper.toml, driven by a seeded random valve input,
    with small equation-error noise; orders given as the true ones, (2, 2, 1) and (1, 1, 0).
    """
    plant = _scenario(tmp).plant
    rng = np.random.default_rng(11)
    u = rng.uniform(0.0, 1.0, (6, 41))
    y1 = lfilter(plant.stages[1].B, plant.stages[1].A, u, axis=1)
    y1 += lfilter([1.0], plant.stages[1].A, 1e-3 * rng.standard_normal(u.shape), axis=1)
    y0 = lfilter(plant.stages[0].B, plant.stages[0].A, y1, axis=1)
    y0 += lfilter([1.0], plant.stages[0].A, 1e-3 * rng.standard_normal(u.shape), axis=1)
    ident = identify(
        BatchData.from_arrays([y0, y1], u), orders=[(2, 2, 1), (1, 1, 0)], disturbance="none"
    )
    path = tmp / "identification.json"
    path.write_text(json.dumps(ident.to_dict()), encoding="utf-8")
    return path


class TestIdentifiedPlants:
    BODY = """
    batches = 3
    seed = 2
    noise_seeds = 1
    [grid]
    N = [3]
    [uncertainty]
    samples = {samples}
    seed = 5
    identification = "identification.json"
    """

    def test_the_sweep_runs_on_the_drawn_plants(self, tmp_path):
        report = _identification_report(tmp_path)
        sweep = load_sweep(_sweep_file(tmp_path, self.BODY.format(samples=2)))
        # the same report, count and seed give the same plants: the model, then 2 draws
        drawn = plausible_plants(Identification.load(report), 2, seed=5)
        assert len(sweep.plants) == len(drawn) == 3
        for mine, theirs in zip(sweep.plants, drawn, strict=True):
            for s, d in zip(mine.stages, theirs.stages, strict=True):
                np.testing.assert_array_equal(s.A, d.A)
                np.testing.assert_array_equal(s.B, d.B)
        assert not np.array_equal(drawn[1].stages[0].A, drawn[0].stages[0].A)  # a real draw
        rep = run_sweep(sweep, tmp_path / "results.sqlite")  # serial, in this process
        store = SweepResults(tmp_path / "results.sqlite", sweep)
        (p,) = store.points()
        store.close()
        assert rep.computed == 1 and p.status == "ok"
        # the point by hand on the drawn plants (plant-major members, one noise seed each)
        sc = sweep.scenario
        seeds = sweep.noise(0)
        run = simulate_ensemble(
            IntegratedController(_design(sweep, p.params), sc.reference), list(drawn),
            DisturbanceDraw(sc.disturbances, 3, seeds * 3), keep="sae",
        )  # fmt: skip
        last = run.sae[:, -1]
        assert p.figures["nominal_sae"] == last[0] and p.figures["worst_sae"] == last.max()

    def test_zero_samples_is_the_identified_model(self, tmp_path):
        report = _identification_report(tmp_path)
        sweep = load_sweep(_sweep_file(tmp_path, self.BODY.format(samples=0)))
        model = Identification.load(report).model
        assert len(sweep.plants) == 1
        for s, m in zip(sweep.plants[0].stages, model.stages, strict=True):
            np.testing.assert_array_equal(s.A, m.A)
            np.testing.assert_array_equal(s.B, m.B)

    def test_a_bad_report_names_the_key(self, tmp_path):
        (tmp_path / "identification.json").write_text('{"format": "other"}', encoding="utf-8")
        with pytest.raises(
            SweepError,
            match=r"uncertainty.identification: not a cascade-ilc identification report",
        ):
            load_sweep(_sweep_file(tmp_path, self.BODY.format(samples=2)))


class TestRun:
    def test_invalid_points_are_recorded_and_the_sweep_goes_on(self, serial):
        sweep, path, rep = serial
        assert (rep.points, rep.computed, rep.reused, rep.missing) == (8, 8, 0, 0)
        store = SweepResults(path, sweep)
        pts = store.points()
        store.close()
        for p in pts:
            if p.params["M"] > p.params["N"]:
                assert p.status == "invalid"
                assert "M must satisfy 1 <= M <= N = 2" in p.message  # design.Weights' message
            else:
                assert p.status == "ok" and np.isfinite(p.figures["worst_sae"])
                assert p.figures["worst_sae"] >= p.figures["nominal_sae"]  # max over plants
                assert p.sae.shape == (8, 4)  # mean, std, best, worst, 3 quantiles, diverged
                assert p.figures["verdict"] in ("converges", "diverges across batches", "marginal")
        assert rep.invalid == 2

    def test_figures_match_a_direct_ensemble(self, serial):
        sweep, path, _ = serial
        store = SweepResults(path, sweep)
        p = store.points()[0]
        store.close()
        # point 0 by hand: plant-major members, the point's spawned noise seeds for each plant
        sc = sweep.scenario
        des = _design(sweep, p.params)
        seeds = sweep.noise(0)
        plants = [q for q in sweep.plants for _ in seeds]
        run = simulate_ensemble(
            IntegratedController(des, sc.reference),
            plants,
            DisturbanceDraw(sc.disturbances, 4, seeds * 3),
            keep="sae",
        )
        last = run.sae[:, -1].reshape(3, 2).mean(axis=1)
        assert p.figures["nominal_sae"] == last[0] and p.figures["worst_sae"] == last.max()

    def test_verdict_where_the_eigenvalues_cannot_tell_is_the_full_analysis(self, tmp_path):
        # the paper's scenario (T = 200) at N = 8, M = 4, gamma = 300: spectral radius
        # 1.00015 +- 0.0003, 1 within its rounding error; ||Φ^k|| grows x1.015 per batch
        # over 50 batches (measured). Before the window-independent verdicts (long_run:
        # the growth rate from repeated squaring of the batch map) the eigenvalues alone
        # said "marginal" here. The long run cannot prove it either way (a map far from
        # normal): its estimate was "diverges across batches" with the long-double chain
        # and is "marginal" with the double-double one, growth rate 1.00048 in [0.99989,
        # 1.00107] (measured, 2026-12-17; the estimate's half-width is twice the
        # difference of the two arithmetics' rates plus the last squaring's change). Both
        # paths say the same, and the sweep records what the full analysis says (it
        # re-analyses any "marginal")
        path = tmp_path / "s.toml"
        body = "batches = 2\nrecord = ['verdict']\n[grid]\nN = [8]\nM = [4]\ngamma = [300]\n"
        path.write_text(f"scenario = {str(EXAMPLES / 'paper.toml')!r}\n{body}", encoding="utf-8")
        sweep = load_sweep(path)
        (p,) = run_points(sweep, [0])
        sc, des = sweep.scenario, _design(sweep, p.params)
        args = (des, sweep.plants, sc.reference, sc.disturbances)
        fast = robustness(*args, transient=False).verdicts[0]
        full = robustness(*args, transient=True).verdicts[0]
        assert (fast.kind, full.kind) == ("marginal",) * 2
        assert p.figures["verdict"] == p.figures["worst_verdict"] == full.kind
        assert p.figures["growth"] == full.spectral_radius == fast.spectral_radius

    def test_chunks_count_the_analysis_of_every_plant(self):
        sweep = load_sweep(EXAMPLES / "sweeps" / "paper.toml")  # 36 points, 8 plants x 2 seeds
        # without verdict: ceil(1e7 / (16 members x 50 batches x 201 samples)) = 63 points,
        # capped at a quarter of a worker's share, ceil(36 / (4 x 2 workers)) = 5
        runs_only = dataclasses.replace(sweep, record=("final", "best", "sae"))
        assert _chunk_size(runs_only, 36, 2) == 5
        # with verdict: + 8 plants x 80 x 201^2 = 2.6e7 samples a point, so one point a task
        assert _chunk_size(sweep, 36, 2) == 1

    def test_rerun_computes_nothing_and_another_sweep_is_refused(self, serial, tmp_path):
        sweep, path, _ = serial
        rep = run_sweep(sweep, path)
        assert (rep.computed, rep.reused) == (0, 8)
        other = load_sweep(_sweep_file(tmp_path, SMALL.replace("seed = 7", "seed = 8")))
        with pytest.raises(SweepError, match="holds the results of another sweep"):
            run_sweep(other, path)

    def test_report_files_best_and_pareto(self, serial, tmp_path):
        sweep, path, _ = serial
        files = write_report(sweep, path, tmp_path / "out")
        names = {f.name for f in files}
        assert {"points.csv", "best.json", "pareto.png", "map_N_M.png"} <= names
        store = SweepResults(path, sweep)
        table = SweepTable.of(sweep.names, store.points())
        store.close()
        best = table.best(3)
        assert list(table.worst_sae[best]) == sorted(table.worst_sae[best])
        front = table.pareto()
        for i in front:  # no point is better in both figures than a point of the front
            better = (table.nominal_sae < table.nominal_sae[i]) & (
                table.worst_sae < table.worst_sae[i]
            )
            assert not better.any()
        assert best[0] in front  # the smallest worst-case SAE is always on the front

    def test_constraint_activity_counts_the_samples_beyond_each_bound(self, tmp_path):
        bounds = "\n[constraints]\nu = { upper = 10 }\nrate = { lower = -2, upper = 2 }\n"
        (tmp_path / "scenario.toml").write_text(SCENARIO + bounds, encoding="utf-8")
        body = 'record = ["constraints"]\nnoise_seeds = 2\n[grid]\ngamma = [100]\n'
        path = tmp_path / "s.toml"
        path.write_text('scenario = "scenario.toml"\n' + body, encoding="utf-8")
        sweep = load_sweep(path)
        (p,) = run_points(sweep, [0])
        # by hand: the last batch of both members, u > 10 and |Δt u| > 2 (u(-1) = 0)
        sc = sweep.scenario
        run = simulate_ensemble(
            IntegratedController(_design(sweep, p.params), sc.reference), sc.plant,
            DisturbanceDraw(sc.disturbances, 4, sweep.noise(0)), keep="sae",
        )  # fmt: skip
        u = run.u[:, -1]
        du = np.diff(u, prepend=0.0, axis=-1)
        assert p.figures["constraints"] == {
            "u": float(np.mean(u > 10)),
            "rate": float(np.mean((du > 2) | (du < -2))),
        }
        assert 0 < p.figures["constraints"]["u"] < 1  # u starts near 19 (printed once), then falls


class TestDistributed:
    def test_a_broken_process_pool_leaves_points_missing_for_the_next_run(self, serial, tmp_path):
        import multiprocessing

        sweep, path, _ = serial
        results = tmp_path / "pool.sqlite"
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            pool.submit(abs, 1).result()  # the process is up

            def kill_it(done: int, total: int) -> None:
                if done == 1:  # the pool's only worker, with 7 points queued
                    os.kill(next(iter(pool._processes)), signal.SIGKILL)

            first = run_sweep(sweep, results, executor=pool, on_chunk=kill_it)
        assert first.missing > 0 and "BrokenProcessPool" in first.error
        second = run_sweep(sweep, results)  # what --workers does next, with a new pool
        assert second.computed == first.missing and second.missing == 0
        assert _rows(results) == _rows(path)

    def test_local_cluster_and_one_worker_give_the_serial_numbers(self, serial, client, tmp_path):
        sweep, path, _ = serial
        dask_path = tmp_path / "dask.sqlite"
        rep = run_sweep(sweep, dask_path, executor=client.get_executor())
        assert rep.computed == 8 and rep.missing == 0
        assert _rows(dask_path) == _rows(path)  # bit-identical: same bytes of every figure
        sweep_file = _sweep_file(tmp_path, SMALL)
        assert main_sweep(sweep_file, tmp_path / "one", workers=1) == 0
        assert _rows(tmp_path / "one" / "results.sqlite") == _rows(path)

    def test_the_command_on_a_running_scheduler(self, serial, client, tmp_path, capsys):
        sweep_file = _sweep_file(tmp_path, SMALL)
        assert main_sweep(sweep_file, tmp_path / "s", scheduler=client.scheduler.address) == 0
        assert _rows(tmp_path / "s" / "results.sqlite") == _rows(serial[1])
        assert "Dask: 2 workers; numba cache:" in capsys.readouterr().out

    def test_scheduler_without_dask_names_the_extra(self, tmp_path, monkeypatch, capsys):
        monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
        assert main_sweep(_sweep_file(tmp_path, SMALL), tmp_path, scheduler="tcp://x:1") == 2
        assert "pip install 'cascade-ilc[distributed]'" in capsys.readouterr().err

    def test_executor_gives_the_same_numbers(self, client, tmp_path):
        ex = client.get_executor()
        sc = _scenario(tmp_path)
        design = make_design(sc, "solution2")
        plants = uncertainty_set(sc.model, 0.05, samples=3, seed=1)
        a = robustness(design, plants, sc.reference, sc.disturbances, transient=False)
        b = robustness(design, plants, sc.reference, sc.disturbances, transient=False, executor=ex)
        assert a.to_dict() == b.to_dict()
        kw = {"weights": sc.design, "x": ("N", [2, 5]), "y": ("M", [1, 3]), "batches": 5}
        m0 = tuning_map(sc.model, sc.plant, sc.reference, sc.disturbances, **kw)
        m1 = tuning_map(sc.model, sc.plant, sc.reference, sc.disturbances, **kw, executor=ex)
        assert m0.to_dict() == m1.to_dict() and m0.verdict[1, 0] == "invalid"  # M = 3 > N = 2
        cut = [0.3, 1.0, 2.5]
        f0 = choose_filter(design, plants, sc.reference, sc.disturbances, cutoffs=cut)
        f1 = choose_filter(design, plants, sc.reference, sc.disturbances, cutoffs=cut, executor=ex)
        np.testing.assert_array_equal(f0.sae_limit, f1.sae_limit)
        np.testing.assert_array_equal(f0.spectral_radius, f1.spectral_radius)
        assert f0.learning_filter == f1.learning_filter
        members = perturbed_plants(sc.plant, 5, 0.02, 1)
        draw = DisturbanceDraw(sc.disturbances, 3, (1, 2, 3, 4, 5))
        law = IntegratedController(design, sc.reference)
        e0 = simulate_ensemble(law, members, draw, keep=2)
        e1 = simulate_ensemble(law, members, draw, keep=2, executor=ex)
        for name in ("y", "u", "d", "sae", "rmse", "kept"):
            np.testing.assert_array_equal(getattr(e0, name), getattr(e1, name))

    def test_process_pool_ensemble(self, tmp_path):
        sc = _scenario(tmp_path)
        design = make_design(sc, "solution2")
        draw = DisturbanceDraw(sc.disturbances, 2, (1, 2, 3))
        law = IntegratedController(design, sc.reference)
        e0 = simulate_ensemble(law, sc.plant, draw, keep="sae")
        with ProcessPoolExecutor(2) as pool:
            e1 = simulate_ensemble(law, sc.plant, draw, keep="sae", executor=pool)
        np.testing.assert_array_equal(e0.sae, e1.sae)
        np.testing.assert_array_equal(e0.y, e1.y)

    def test_a_killed_worker_changes_nothing(self, serial, client, tmp_path):
        sweep, path, _ = serial
        pids = client.run(os.getpid)  # worker address -> process id
        killed = []

        def kill_one(done: int, total: int) -> None:
            if not killed:  # after the first point: the others are queued or running
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        rep = run_sweep(sweep, tmp_path / "k.sqlite", executor=client.get_executor(),
                        on_chunk=kill_one)  # fmt: skip
        assert killed and rep.missing == 0 and rep.computed == 8
        assert _rows(tmp_path / "k.sqlite") == _rows(path)
        assert killed[0] not in client.run(os.getpid).values()  # really gone (nanny restarts)


def test_killed_command_reruns_only_the_missing_points(serial, tmp_path):
    # 24 points, one per task, so that the command is still running when it is killed
    body = (
        SMALL.replace("N = [2, 4]", "N = [2, 3, 4]")
        .replace("gamma = [10, 100]", "gamma = [10, 20, 50, 100]")
        .replace("batches = 4", "batches = 10")
        .replace('"sae", "verdict", ', "")
    )
    sweep_file = _sweep_file(tmp_path, body)
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from cascade_ilc.cli import main; raise SystemExit(main())",
           "sweep", str(sweep_file), "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(120, proc.kill)  # a command that hangs cannot hang the test
    watchdog.start()
    try:
        for line in proc.stderr:  # progress lines "  done/total points", one per chunk
            if "/24 points" in line and int(line.split("/")[0]) >= 3:
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        proc.stderr.close()
    sweep = load_sweep(sweep_file)
    store = SweepResults(out / "results.sqlite", sweep)
    first = store.done()
    store.close()
    assert 3 <= len(first) < 24, f"killed after {len(first)} of 24 points"
    assert main_sweep(sweep_file, out) == 0
    store = SweepResults(out / "results.sqlite", sweep)
    by = store.computed_by()
    store.close()
    assert {i for i, r in by.items() if r == 1} == first  # the first run's points are kept
    assert {i for i, r in by.items() if r == 2} == set(range(24)) - first  # only the rest
    reference = tmp_path / "reference.sqlite"
    run_sweep(sweep, reference)
    assert _rows(out / "results.sqlite") == _rows(reference)


def test_importing_the_package_does_not_import_dask():
    code = (
        "import sys, cascade_ilc.sweep; print(sorted({'dask', 'distributed'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr
