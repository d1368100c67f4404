"""Tests of cascade_ilc.cli: ``cascade-ilc reproduce`` and ``cascade-ilc run``."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from independent_paper import run_paper_law

from cascade_ilc import batch_disturbances, load_scenario
from cascade_ilc.cli import main

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"
PAPER_FIGS = [
    "fig4_solution1_sae.png",
    "fig5_solution2_outputs.png",
    "fig6_solution2_sae.png",
    "sae_comparison.png",
]


def _oracle_sae(d: list | np.ndarray) -> np.ndarray:
    """SAE (50) of Solution 2 on the paper's scenario, by tests/independent_paper.py.

    Plant (42)-(43), model (46)-(47), Table 1, T = 200 and y_r 200 -> 300 at t = 100
    (docs/conventions.md); ``d`` holds each batch's ``(d0, d1)``.
    """
    d = np.asarray(d)
    plant = (([1.0, -1.607, 0.6086], [0.0, 1.239, -0.9282]), ([1.0, -0.85], [1.0]))
    model = (([1.0, -0.995], [0.0, 0.0, 1.0]), ([1.0, -0.8], [1.0]))
    yr = np.where(np.arange(201) < 100, 200.0, 300.0)
    y0 = run_paper_law(plant, model, 5, 2, 1.0, 10.0, 100.0, yr, d[:, 0], d[:, 1])[0]
    return np.abs(yr[1:] - y0[:, 1:]).sum(axis=1)


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    return out, main(["reproduce", "--out", str(out), "--batches", "3", "--seed", "1"])


class TestReproduce:
    def test_exit_status_and_files(self, reproduced):
        out, status = reproduced
        assert status == 0
        for name in ["results.json", *PAPER_FIGS]:
            f = out / name
            assert f.stat().st_size > 1000, name
        assert (out / "fig4_solution1_sae.png").read_bytes()[:4] == b"\x89PNG"

    def test_results_json(self, reproduced):
        out, _ = reproduced
        report = json.loads((out / "results.json").read_text())
        assert set(report["solutions"]) == {"solution1", "solution2"}
        s1, s2 = report["solutions"]["solution1"], report["solutions"]["solution2"]
        assert s1["name"].startswith("Solution 1") and s2["name"].startswith("Solution 2")
        assert len(s1["sae"]) == len(s2["sae"]) == 3
        assert s1["sae"][0] > 1e6  # Solution 1 explodes in the first batch (section 5)
        assert s2["design"] == {"N": 5, "M": 2, "alpha": [1.0] * 5, "beta": [10.0] * 5,
                                "gamma": [100.0, 100.0]}  # Table 1  # fmt: skip
        assert report["settings"]["batches"] == 3 and report["settings"]["seed"] == 1
        assert report["settings"]["T"] == 200
        assert "neither T nor the reference" in report["notes"][0]

    def test_signals_npz(self, reproduced):
        out, _ = reproduced
        report = json.loads((out / "results.json").read_text())
        with np.load(out / "signals.npz") as sig:
            assert sig["solution2_y0"].shape == (3, 201) and sig["reference"].shape == (201,)
            # SAE (50) recomputed from the saved signals equals the reported one
            sae = np.abs(sig["reference"][1:] - sig["solution2_y0"][:, 1:]).sum(axis=1)
            np.testing.assert_allclose(sae, report["solutions"]["solution2"]["sae"], rtol=1e-12)
            # ...and the independent oracle, on the saved disturbances, gives the same SAE
            d = np.stack([sig["solution2_d0"], sig["solution2_d1"]], axis=1)
            np.testing.assert_allclose(_oracle_sae(d), sae, rtol=1e-9)

    def test_prints_table(self, tmp_path, capsys):
        assert main(["reproduce", "--out", str(tmp_path), "--batches", "2"]) == 0
        text = capsys.readouterr().out
        assert "note: The paper gives neither T nor the reference" in text
        assert "SAE(k)" in text and "solution1" in text and "solution2" in text
        lines = [ln.split() for ln in text.splitlines() if ln.strip()[:1].isdigit()]
        assert [row[0] for row in lines[:2]] == ["1", "2"]


class TestRun:
    def test_example_equals_reproduce(self, reproduced, tmp_path):
        out, _ = reproduced
        status = main(
            ["run", str(EXAMPLE), "--out", str(tmp_path), "--batches", "3", "--seed", "1"]
        )
        assert status == 0
        a = json.loads((out / "results.json").read_text())["solutions"]
        b = json.loads((tmp_path / "results.json").read_text())["solutions"]
        assert a == b
        for name in ["solution1_sae.png", "solution2_outputs.png", "sae_comparison.png"]:
            assert (tmp_path / name).exists()

    def test_every_example_runs(self, tmp_path):
        for example in sorted(EXAMPLE.parent.glob("*.toml")):
            assert (
                main(["run", str(example), "--out", str(tmp_path / example.stem), "--batches", "2"])
                == 0
            )
            report = json.loads((tmp_path / example.stem / "results.json").read_text())
            assert all(len(s["sae"]) == 2 for s in report["solutions"].values())

    def test_three_stage_example(self, tmp_path):
        example = EXAMPLE.parent / "three_stage.toml"
        assert main(["run", str(example), "--out", str(tmp_path), "--batches", "3"]) == 0
        report = json.loads((tmp_path / "results.json").read_text())
        assert set(report["solutions"]) == {"solution1", "solution2", "solution2-two-stage"}
        with np.load(tmp_path / "signals.npz") as sig:
            for i in range(3):  # every stage's output and disturbance is saved
                assert sig[f"solution2_y{i}"].shape == sig[f"solution2_d{i}"].shape == (3, 201)
        # with its bounds and learning filter (examples/three_stage.toml) nothing explodes
        sae = {k: s["sae"] for k, s in report["solutions"].items()}
        assert max(sae["solution2"]) < 1e4 < min(sae["solution1"])

    def test_bounded_comparison_figure(self, tmp_path):
        # Solution 1 explodes on the paper's scenario: the two bounded curves get their own figure
        f = tmp_path / "three.toml"
        text = EXAMPLE.read_text()
        f.write_text(
            text.replace(
                'solutions = ["solution1", "solution2"]',
                'solutions = ["solution1", "solution2", "solution2-loops"]',
            )
        )
        assert 'solution2-loops"]' in f.read_text()
        assert main(["run", str(f), "--out", str(tmp_path / "o"), "--batches", "2"]) == 0
        assert (tmp_path / "o" / "sae_comparison_bounded.png").stat().st_size > 1000

    def test_bad_scenario(self, tmp_path, capsys):
        f = tmp_path / "bad.toml"
        f.write_text(
            EXAMPLE.read_text().replace("gamma = 100\n\n[baseline]", "gamma = 0\n\n[baseline]")
        )
        assert main(["run", str(f), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("cascade-ilc: error: ")
        assert "bad.toml: design: gamma must be > 0" in err

    def test_missing_scenario(self, tmp_path, capsys):
        assert main(["run", str(tmp_path / "none.toml"), "--out", str(tmp_path)]) == 2
        assert "cannot read the scenario file" in capsys.readouterr().err

    def test_out_is_a_file(self, tmp_path, capsys):
        f = tmp_path / "file"
        f.write_text("x")
        assert main(["reproduce", "--out", str(f), "--batches", "1"]) == 2
        assert f"cannot create --out {f}" in capsys.readouterr().err

    def test_out_cannot_be_created(self, capsys):
        # /proc does not allow new directories: a clear message, not a traceback.
        assert main(["reproduce", "--out", "/proc/cascade-ilc-test", "--batches", "1"]) == 2
        assert "cannot create --out /proc/cascade-ilc-test" in capsys.readouterr().err

    def test_divergence_is_reported(self, tmp_path, capsys):
        # A true inner stage with a gain of the wrong sign and 3 times the size: the loop
        # blows up and the run is stopped; JSON holds null, not NaN.
        text = EXAMPLE.read_text().replace(
            'name = "hydraulic pressure (43)"\nA = [1, -0.85]\nB = [1]',
            'name = "hydraulic pressure (43)"\nA = [1, -0.8]\nB = [-3]',
        )
        f = tmp_path / "diverging.toml"
        f.write_text(
            text.replace('solutions = ["solution1", "solution2"]', 'solutions = ["solution2"]')
        )
        assert main(["run", str(f), "--out", str(tmp_path), "--batches", "2"]) == 0
        assert "diverged at batch 1" in capsys.readouterr().out
        report = json.loads((tmp_path / "results.json").read_text())["solutions"]["solution2"]
        assert report["sae"] == [None, None]
        assert report["diverged_at"]["batch"] == 1


class TestRobustness:
    def test_closed_stdout_still_writes_results(self, tmp_path):
        # `cascade-ilc ... | head -1`: stdout closes early; the results are written anyway.
        out = tmp_path / "o"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cascade_ilc.cli",
                "reproduce",
                "--out",
                str(out),
                "--batches",
                "2",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        proc.stdout.close()
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        assert (out / "results.json").exists() and (out / "sae_comparison.png").exists()

    def test_out_of_memory(self, tmp_path, capsys, monkeypatch):
        import cascade_ilc.cli as cli

        def huge(*args, **kwargs):
            raise MemoryError

        monkeypatch.setattr(cli, "run_scenario", huge)
        assert main(["reproduce", "--out", str(tmp_path), "--batches", "100000000000"]) == 2
        assert "not enough memory for this run" in capsys.readouterr().err


class TestArguments:
    @pytest.mark.parametrize(
        ("argv", "match"),
        [
            (["reproduce"], "--out"),
            (["reproduce", "--out", "x", "--batches", "0"], "integer >= 1"),
            (["reproduce", "--out", "x", "--seed", "-1"], "integer >= 0"),
            (["reproduce", "--out", "x", "--batches", "many"], "integer >= 1"),
            (["reproduce", "--out", ""], "empty path"),
            (["fly"], "invalid choice"),
            ([], "required"),
        ],
    )
    def test_bad_arguments(self, argv, match, capsys):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert match in capsys.readouterr().err

    def test_console_entry_point(self):
        proc = subprocess.run(
            [sys.executable, "-m", "cascade_ilc.cli", "--version"], capture_output=True, text=True
        )
        assert proc.returncode == 0 and "cascade-ilc 0.1.0" in proc.stdout


# -- campaign and resume (learning kept in a store) -------------------------------------


class TestCampaignCommands:
    def test_campaign_then_resume(self, tmp_path, capsys):
        db = tmp_path / "c.db"
        assert main(["campaign", str(EXAMPLE), "--store", str(db), "--batches", "2"]) == 0
        out = capsys.readouterr().out
        assert "2 batch(es) run now, campaign of 2" in out
        # first, best and last SAE (50) of Solution 2 as the independent oracle gives them
        # on the campaign's per-batch noise (seed 0): 15235.04, 5006.61, 5006.61 (the
        # paper's 15255.38 of test_engine is run's one-stream noise, campaign docstring)
        (row,) = [line.split() for line in out.splitlines() if line.startswith("solution2 ")]
        sae = _oracle_sae([batch_disturbances(load_scenario(EXAMPLE).disturbances, 200, 0, k)
                           for k in (1, 2)])  # fmt: skip
        assert row[1] == "2"
        np.testing.assert_allclose([float(v) for v in row[2:]], [sae[0], sae.min(), sae[1]],
                                   rtol=0, atol=0.005)  # printed to 2 decimals  # fmt: skip
        assert main(["resume", "--store", str(db), "--batches", "3"]) == 0
        assert "1 batch(es) run now, campaign of 3" in capsys.readouterr().out
        assert main(["resume", "--store", str(db)]) == 0
        assert "0 batch(es) run now, campaign of 3" in capsys.readouterr().out

    def test_solutions_and_seed(self, tmp_path, capsys):
        db = tmp_path / "c.db"
        args = ["campaign", str(EXAMPLE), "--store", str(db), "--batches", "1"]
        assert main([*args, "--seed", "4", "--solutions", "solution2-loops"]) == 0
        out = capsys.readouterr().out
        assert "solution2-loops" in out and "solution1 " not in out
        assert main([*args, "--seed", "5", "--solutions", "solution2-loops"]) == 2
        assert "other seed: 4 in the store, 5 here" in capsys.readouterr().err

    def test_errors(self, tmp_path, capsys):
        assert main(["resume", "--store", str(tmp_path / "none.db")]) == 2
        assert "cascade-ilc: error: no store at" in capsys.readouterr().err
        bad = tmp_path / "bad.db"
        bad.write_text("not a database" * 100)
        assert main(["resume", "--store", str(bad)]) == 2
        assert "file is not a database" in capsys.readouterr().err
        empty = tmp_path / "empty.toml"
        empty.write_text("")
        assert (
            main(["campaign", str(empty), "--store", str(tmp_path / "x.db"), "--batches", "1"]) == 2
        )
        assert "the scenario file is empty" in capsys.readouterr().err

    @pytest.mark.parametrize(
        "argv",
        [
            ["campaign", "x.toml", "--batches", "1"],  # no --store
            ["campaign", "x.toml", "--store", "a.db"],  # no --batches
            ["campaign", "x.toml", "--store", "a.db", "--batches", "0"],
            ["campaign", "x.toml", "--store", "", "--batches", "1"],
            ["campaign", "x.toml", "--store", "a.db", "--batches", "1", "--solutions", "s3"],
            ["resume"],
            ["resume", "--store", "a.db", "--batches", "-2"],
        ],
    )
    def test_bad_arguments(self, argv):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2


class TestDashboardCommand:
    def test_missing_store(self, tmp_path, capsys):
        assert main(["dashboard", "--store", str(tmp_path / "none.db")]) == 2
        err = capsys.readouterr().err
        assert (
            "cascade-ilc: error: store" in err
            and "does not exist (start the campaign first)" in err
        )
        assert not (tmp_path / "none.db").exists()

    @pytest.mark.parametrize(
        "argv",
        [
            ["dashboard"],  # no --store
            ["dashboard", "--store", "a.db", "--port", "0"],
            ["dashboard", "--store", "a.db", "--interval", "50"],
        ],
    )
    def test_bad_arguments(self, argv):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2

    # serving a store is tested in a real browser: tests/test_dashboard.py


# --- analyze, and the verdicts of reproduce (issue 4) -----------------------------------

SMALL = """
name = "small"
T = 30
batches = 4
[[plant.stages]]
A = [1, -0.75]
B = [0, 0, 0.9, 0.1]
[[plant.stages]]
A = [1, -0.45]
B = [1.1]
[[model.stages]]
A = [1, -0.7]
B = [0, 0, 1]
[[model.stages]]
A = [1, -0.5]
B = [1]
[design]
N = 4
M = 3
alpha = 1
beta = 0.1
gamma = 0.001
[baseline]
gamma = 0.01
[reference]
initial = 1
steps = [{ at = 15, value = 2 }]
[disturbance.d0]
sinusoids = [{ amplitude = 0.3, frequency = 0.2 }]
[disturbance.d1]
noise = 0.5
"""


def _dying_point(*args):
    """A tuning map point whose worker process dies (module level: it is pickled by name)."""
    import os

    os._exit(3)


class TestAnalyze:
    def test_tuning_maps_on_the_pool_are_those_of_one_process(self, monkeypatch):
        import tomllib

        from cascade_ilc import cli
        from cascade_ilc.scenarios import scenario_from_dict

        sc = scenario_from_dict(tomllib.loads(SMALL))
        # forked even if an earlier test left a thread running (the CLI itself would not)
        monkeypatch.setattr(cli, "_may_fork", lambda: sys.platform.startswith("linux"))
        pool = cli._analysis_pool()
        if pool is None:
            pytest.skip("one core: analyze runs the maps in its own process")
        jobs = cli._tuning_jobs(sc, "solution2")
        try:
            on_pool = {name: cli._tuning_map(job, pool) for name, job in jobs.items()}
        finally:
            pool.shutdown()
        for name, job in jobs.items():  # every figure equal, to the bit
            m, other = cli._tuning_map(job), on_pool[name]
            assert m.verdict.tolist() == other.verdict.tolist()
            for fig in ("spectral_radius", "transient_growth", "sae_limit", "time_radius"):
                np.testing.assert_array_equal(getattr(m, fig), getattr(other, fig))

    def test_a_worker_that_dies_gives_a_clear_error(self, tmp_path, monkeypatch, capsys):
        from cascade_ilc import cli
        from cascade_ilc.analysis import _tuning_map

        monkeypatch.setattr(cli, "_may_fork", lambda: sys.platform.startswith("linux"))
        if cli._analysis_pool() is None:
            pytest.skip("no forked pool here: the maps run in this process")
        # every map point kills its worker (as the kernel's out-of-memory killer would)
        monkeypatch.setattr(_tuning_map, "_tuning_point", _dying_point)
        scen = tmp_path / "small.toml"
        scen.write_text(SMALL)
        assert main(["analyze", str(scen), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert "cascade-ilc: error: a worker process stopped abruptly" in err
        assert "analysis.json was not written" in err and "Traceback" not in err
        assert not (tmp_path / "out" / "analysis.json").exists()

    def test_a_run_whose_worker_dies_gives_a_clear_error(self, tmp_path, monkeypatch, capsys):
        from cascade_ilc import cli

        monkeypatch.setattr(cli, "_may_fork", lambda: sys.platform.startswith("linux"))
        pool = cli._forked_pool(1)
        if pool is None:
            pytest.skip("no forked pool here: run's verdicts go on a thread")
        pool.shutdown()
        monkeypatch.setattr(cli, "_verdicts", _dying_point)  # the verdicts' worker dies
        scen = tmp_path / "small.toml"
        scen.write_text(SMALL)
        assert main(["run", str(scen), "--batches", "3", "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert "cascade-ilc: error: a worker process stopped abruptly" in err
        assert "results.json were not all written" in err and "Traceback" not in err

    def test_interrupt_is_one_line(self, monkeypatch, capsys):
        from cascade_ilc import cli

        def interrupted(args):
            raise KeyboardInterrupt

        monkeypatch.setattr(cli, "_command", interrupted)
        assert main(["analyze", "x.toml", "--out", "out"]) == 130  # 128 + SIGINT, as a shell
        assert capsys.readouterr().err == "cascade-ilc: interrupted\n"

    def test_pool_workers_end_quietly_on_ctrl_c(self, monkeypatch, capfd):
        # Ctrl-C reaches the whole process group: each worker ends at once and silently
        # (not a KeyboardInterrupt traceback per worker, nor a result that is one)
        import os
        import signal
        import time
        from concurrent.futures.process import BrokenProcessPool

        from cascade_ilc import cli

        monkeypatch.setattr(cli, "_may_fork", lambda: sys.platform.startswith("linux"))
        pool = cli._forked_pool(1)
        if pool is None:
            pytest.skip("no forked pool here")
        try:
            pid = pool.submit(os.getpid).result()
            busy = pool.submit(time.sleep, 30)
            time.sleep(0.2)  # the worker is in the task
            os.kill(pid, signal.SIGINT)
            with pytest.raises(BrokenProcessPool):
                busy.result(timeout=20)
        finally:
            pool.shutdown()
        err = capfd.readouterr().err
        assert "Traceback" not in err and "KeyboardInterrupt" not in err

    def test_report_figures_and_verdicts(self, tmp_path, capsys):
        scen = tmp_path / "small.toml"
        scen.write_text(SMALL)
        out = tmp_path / "out"
        assert main(["analyze", str(scen), "--out", str(out), "--batches", "30"]) == 0
        captured = capsys.readouterr()
        text = captured.out
        # one progress line per stage on stderr: 4 per solution (2 here) and 2 of figures;
        # the tuning maps (started first, in the background) last, when they are awaited
        stages = [ln for ln in captured.err.splitlines() if ln.startswith("analyze: step ")]
        assert len(stages) == 10 and "step 3/10: solution1: largest perturbation" in stages[2]
        assert "step 7/10: figures of the analyses" in stages[6]
        assert "step 8/10: solution1: tuning maps and figures" in stages[7]
        assert "Solution 1 (non-cascade 2D-GPILC): CONVERGES" in text
        assert "Solution 2 (cascade 2D-MPC ILC): CONVERGES" in text
        report = json.loads((out / "analysis.json").read_text())
        s2 = report["solutions"]["solution2"]
        assert s2["verdict"]["kind"] == "converges"
        # the noise-free simulation settles on the predicted limit
        assert s2["simulated_sae"][-1] == pytest.approx(s2["batch"]["sae_limit"], rel=1e-6)
        assert len(s2["batch"]["predicted_sae"]) == 30
        assert set(s2["tuning_maps"]) == {"N_M", "cutoff_gamma"}
        for key in ("solution1", "solution2"):
            for kind in ("poles", "learning_gain", "sae_prediction", "tuning_N_M"):
                assert (out / f"{key}_{kind}.png").stat().st_size > 1000
        assert (out / "learning_gain.png").exists()

    def test_paper_example_verdicts_in_reproduce(self, reproduced):
        out, _ = reproduced
        report = json.loads((out / "results.json").read_text())
        s1, s2 = report["solutions"]["solution1"], report["solutions"]["solution2"]
        assert s1["verdict"]["kind"] == "diverges in time"
        # the growth rate of |u| in the oracle's first batch, 1.2063962355: see
        # test_independent.test_solution1_grows_at_the_time_direction_pole
        assert s1["verdict"]["time_radius"] == pytest.approx(1.2063962355, rel=1e-9)
        assert s2["verdict"]["kind"] == "diverges across batches"

    def test_verdicts_of_reproduce_are_those_of_the_analysis(self, reproduced):
        # run and reproduce compute the verdicts in a forked worker while the runs go on
        # (issue 10): the report holds exactly what the analysis gives on its own
        from cascade_ilc.analysis import analyze_scenario
        from cascade_ilc.cli import VERDICT_BATCHES
        from cascade_ilc.scenarios import paper_scenario

        out, _ = reproduced
        report = json.loads((out / "results.json").read_text())
        for key in ("solution1", "solution2"):
            direct = analyze_scenario(paper_scenario(), key, batches=VERDICT_BATCHES).verdict
            assert report["solutions"][key]["verdict"] == json.loads(json.dumps(direct.to_dict()))

    def test_verdict_printed_beside_sae(self, tmp_path, capsys):
        assert main(["reproduce", "--out", str(tmp_path), "--batches", "2"]) == 0
        text = capsys.readouterr().out
        assert "solution1: SAE(2) = " in text and "diverges in time" in text
        assert "solution2: SAE(2) = " in text and "diverges across batches" in text

    def test_bad_scenario(self, tmp_path, capsys):
        assert main(["analyze", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
        assert "cannot read the scenario file" in capsys.readouterr().err


def test_figures_of_the_drawn_part_are_those_of_the_whole_run(tmp_path):
    # the figure worker gets only the indices and the four drawn batches (issue 10): the
    # same pixels as figures drawn from every signal of the run
    from matplotlib.image import imread

    from cascade_ilc import cli
    from cascade_ilc.scenarios import paper_scenario, run_scenario

    results = run_scenario(paper_scenario(), batches=6, seed=1)
    thin = {key: cli._drawn_part(res) for key, res in results.items()}
    assert all(res.u.shape[0] == 4 for res in thin.values())  # batches 1, 2, 3 and 6
    whole = cli._figures(results, tmp_path / "whole", paper=True, name="paper")
    part = cli._figures(thin, tmp_path / "part", paper=True, name="paper")
    assert part == whole and len(whole) == 5
    for name in whole:
        assert np.array_equal(imread(tmp_path / "whole" / name), imread(tmp_path / "part" / name))


class TestRunInWorkers:
    """How ``run`` starts its work (issue 10: the user's wait)."""

    @pytest.mark.parametrize("enabled", [True, False])
    def test_collector_paused_restores_the_state(self, enabled):
        import gc

        from cascade_ilc import cli

        was = gc.isenabled()
        (gc.enable if enabled else gc.disable)()
        try:
            with pytest.raises(KeyError), cli._collector_paused():
                assert not gc.isenabled()
                raise KeyError("inside")  # restored on an error too
            assert gc.isenabled() is enabled
        finally:
            (gc.enable if was else gc.disable)()

    def test_heap_frozen_once_at_exit(self, monkeypatch):
        import gc

        from cascade_ilc import cli

        registered = []
        monkeypatch.setattr(cli.atexit, "register", registered.append)
        monkeypatch.setattr(
            cli.atexit, "unregister", lambda f: registered.remove(f) if f in registered else None
        )
        cli._lighter_exit()
        cli._lighter_exit()  # a second run in the same process
        assert registered == [gc.freeze]

    def test_numba_started_before_the_fork(self, tmp_path, monkeypatch):
        from cascade_ilc import cli

        calls = []
        started, workers = cli.compiled_available, cli._workers
        monkeypatch.setattr(cli, "compiled_available", lambda: calls.append("numba") or started())
        monkeypatch.setattr(cli, "_workers", lambda: calls.append("fork") or workers())
        monkeypatch.setattr(cli, "_lighter_exit", lambda: None)  # pytest's exit as it was
        assert main(["reproduce", "--out", str(tmp_path), "--batches", "2"]) == 0
        assert calls == ["numba", "fork"]  # the workers inherit numba, started once
