"""Tests of cascade_ilc.tuning: the uncertainty set, the chosen filter re-analysed and simulated."""

import json
import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from cascade_ilc.analysis import analyze, robustness
from cascade_ilc.cli import main
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.exceptions import DesignError
from cascade_ilc.identification import BatchData, identify, scenario_toml
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.scenarios import (
    load_scenario,
    make_design,
    paper_scenario,
    run_scenario,
    scenario_from_dict,
)
from cascade_ilc.simulation import Disturbances, simulate_ensemble
from cascade_ilc.tuning import _weights, candidates, tune, uncertain_plants

PAPER = paper_scenario()


def short_paper(T=40):
    """The paper's scenario on its first T + 1 samples (the step at t = 100 left out)."""
    data = PAPER.to_dict()
    data["T"] = T
    data["reference"] = {"values": PAPER.reference[: T + 1].tolist()}
    data["solutions"] = ["solution2"]
    return scenario_from_dict(data)


def dc_gain(st):
    return st.B.sum() / st.A.sum()


def dominant_tau(st):
    p = max(r.real for r in np.roots(st.A) if abs(r.imag) < 1e-12 and 0 < r.real < 1)
    return -1.0 / math.log(p)


class TestUncertainPlants:
    def test_counts_and_corners(self):
        plants = uncertain_plants(PAPER.plant, 0.2, 0.5, count=7, seed=3)
        assert len(plants) == 1 + 16 + 7  # nominal, 2^(2 stages x 2 ranges) corners, draws
        nominal, low = plants[0], plants[1]  # the first corner: every factor at its low end
        for st0, st in zip(nominal.stages, low.stages, strict=True):
            assert dc_gain(st) == pytest.approx(0.8 * dc_gain(st0), rel=1e-9)
            assert dominant_tau(st) == pytest.approx(0.5 * dominant_tau(st0), rel=1e-9)
        high = plants[16]  # the last corner: every factor at its high end
        for st0, st in zip(nominal.stages, high.stages, strict=True):
            assert dc_gain(st) == pytest.approx(1.2 * dc_gain(st0), rel=1e-9)
            assert dominant_tau(st) == pytest.approx(1.5 * dominant_tau(st0), rel=1e-9)

    def test_draws_are_seeded_and_inside(self):
        a = uncertain_plants(PAPER.plant, 0.2, 0.5, count=5, seed=1)
        b = uncertain_plants(PAPER.plant, 0.2, 0.5, count=5, seed=1)
        for p, q in zip(a, b, strict=True):
            for s, t in zip(p.stages, q.stages, strict=True):
                np.testing.assert_array_equal(s.A, t.A)
        for p in a[17:]:
            for st0, st in zip(PAPER.plant.stages, p.stages, strict=True):
                assert 0.8 - 1e-12 <= dc_gain(st) / dc_gain(st0) <= 1.2 + 1e-12

    def test_bad_ranges(self):
        with pytest.raises(DesignError, match="gain must be a relative range in"):
            uncertain_plants(PAPER.plant, 1.5, 0.5)


def reanalyse(sc, cand, plants):
    """Direct evaluation of one candidate: its design, the fast analysis on ``plants``."""
    w = _weights(sc.design, cand.N, cand.M, cand.gamma, cand.beta)
    filt = None if cand.cutoff is None else LearningFilter(cand.cutoff, 2)
    design = make_design(replace(sc, design=w, learning_filter=filt), "solution2")
    rob = robustness(design, plants, sc.reference, sc.disturbances, transient=False)
    radius = max(max(v.spectral_radius, v.growth_rate) for v in rob.verdicts)
    return rob, radius


def test_search_picks_the_smallest_worst_limit_among_converging_candidates():
    sc = short_paper(30)
    plants = uncertain_plants(sc.plant, 0.2, 0.5, count=3, seed=0)
    grid = {"N": (0, 2), "M": (1, 0), "gamma": (1.0, 4.0)}
    res = tune(sc, plants, grid=grid, cutoffs=[0.8, 1.47, 2.5], margin=0.01, verify=1500)
    assert len(res.candidates) == len(candidates(5, 2, grid)) == 8  # N in {5, 7} x M x gamma
    assert res.screened == 17  # nominal + 2^(2 stages x 2 ranges) corners
    screened = plants[:17]
    admissible = []
    for cand in res.candidates:  # the report's figures are the direct analysis's
        rob, radius = reanalyse(sc, cand, screened)
        ok = rob.converges and radius <= 0.99
        assert cand.admissible == ok
        if ok:
            assert cand.worst_radius == pytest.approx(radius, rel=1e-9)
            assert cand.worst_sae_limit == pytest.approx(rob.worst["sae_limit"], rel=1e-9)
            admissible.append(cand)
    assert admissible and res.chosen is not None
    # every screened plant of the chosen one converges with the margin ...
    rob, radius = reanalyse(sc, res.chosen, screened)
    assert rob.converges and radius <= 0.99
    # ... and it has the smallest worst SAE limit of the admissible ones (verified first)
    assert res.verified["converged"] == len(plants) and not res.verified["failed"]
    assert res.chosen.worst_sae_limit == min(c.worst_sae_limit for c in admissible)
    # the tuned scenario carries its horizons, weights and filter
    assert (res.scenario.design.N, res.scenario.design.M) == (res.chosen.N, res.chosen.M)
    assert res.learning_filter.cutoff == res.chosen.cutoff


def test_filter_only_grid_is_reanalysed_and_simulated():
    sc = short_paper()
    plants = uncertain_plants(sc.plant, 0.2, 0.5, count=4, seed=0)
    res = tune(sc, plants, grid={}, cutoffs=[0.3, 0.8, 1.47, 2.5], verify=3000)
    assert len(res.candidates) == 1 and res.learning_filter is not None
    assert res.scenario.design.N == sc.design.N  # the scenario's horizons and weights
    design = make_design(res.scenario, "solution2")
    # re-analysed: every plant of the set converges by the window-independent verdict
    for p in plants:
        v = analyze(design, p, sc.reference, sc.disturbances, batches=5, transient=False).verdict
        assert v.kind == "converges", v.reason
    # simulated again, longer than the check: final SAE within 1.5x of each plant's best
    K = 6000
    d = np.stack([s.repeatable(sc.T) for s in sc.disturbances])
    dist = Disturbances(list(np.repeat(d[:, None, :], K, axis=1)))
    law = IntegratedController(design, sc.reference)
    sae = np.asarray(simulate_ensemble(law, plants, dist, keep="sae").sae)
    assert np.all(sae[:, -1] <= 1.5 * sae.min(axis=1))


def test_candidates_grid():
    # the scenario's design first, then the neighbours; M > N left out, no repeats
    got = candidates(2, 2, {"N": (-1, 0), "M": (0, 1), "gamma": (1.0,)})
    assert got == [(2, 2, 1.0, 1.0), (1, 1, 1.0, 1.0), (2, 1, 1.0, 1.0)]  # (1, 2): M > N
    assert candidates(5, 2, {}) == [(5, 2, 1.0, 1.0)]


def test_scenario_toml_reads_back():
    # the tuned scenario is written by the identification's writer (one TOML writer)
    tuned = replace(PAPER, learning_filter=LearningFilter(1.2, 2))
    sc = scenario_from_dict(tomllib.loads(scenario_toml(tuned, tuned.model)))
    assert sc.learning_filter.cutoff == 1.2
    np.testing.assert_array_equal(sc.reference, PAPER.reference)


def test_cli_tune_writes_a_scenario_that_loads(tmp_path, capsys):
    path = tmp_path / "short.toml"
    short = short_paper()
    path.write_text(scenario_toml(short, short.model), encoding="utf-8")
    out = tmp_path / "tuned"
    code = main(["tune", str(path), "--uncertainty", "gain=0.2,tau=0.5", "--draws", "2",
                 "--grid", "N=0,1;M=0;gamma=1", "--batches", "1000",
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    assert "plants converge" in capsys.readouterr().out
    tuned = load_scenario(out / "tuned.toml")
    assert tuned.learning_filter is not None
    report = json.loads((out / "tune.json").read_text(encoding="utf-8"))
    assert report["uncertainty"]["source"] == "ranges" and len(report["candidates"]) == 2
    assert report["chosen"]["N"] == tuned.design.N
    # re-loaded and re-analysed: converges on the nominal plant
    design = make_design(tuned, "solution2")
    v = analyze(design, tuned.plant, tuned.reference, tuned.disturbances, transient=False).verdict
    assert v.kind == "converges", v.reason


def test_cli_tune_from_an_identification_report(tmp_path, capsys):
    sc = short_paper(30)
    # closed-loop batches of the paper's plant (noisy), identified stage by stage
    res = run_scenario(sc, batches=12, seed=3)["solution2"]
    data = BatchData(("y0", "y1", "u"), tuple(np.array([res.y[0][k], res.y[1][k], res.u[k]])
                                               for k in range(12)))  # fmt: skip
    ident = identify(data, orders=((2, 2, 1), (1, 1, 0)))
    path = tmp_path / "identification.json"
    path.write_text(json.dumps(ident.to_dict()), encoding="utf-8")
    spath = tmp_path / "short.toml"
    spath.write_text(scenario_toml(sc, sc.model), encoding="utf-8")
    out = tmp_path / "tuned"
    code = main(["tune", str(spath), "--uncertainty", str(path), "--draws", "3",
                 "--grid", "scenario", "--batches", "800", "--out", str(out)])  # fmt: skip
    assert code == 0, capsys.readouterr()
    assert "(identification)" in capsys.readouterr().out
    report = json.loads((out / "tune.json").read_text(encoding="utf-8"))
    assert report["uncertainty"]["source"] == "identification"
    assert report["plants"] == 4  # the identified model + 3 plausible draws
    assert report["verified"]["converged"] == 4
    tuned = load_scenario(out / "tuned.toml")
    v = analyze(make_design(tuned, "solution2"), ident.model, tuned.reference,
                tuned.disturbances, transient=False).verdict  # fmt: skip
    assert v.kind == "converges", v.reason


def test_run_recommends_tune_beside_a_divergent_verdict(tmp_path, capsys):
    short = short_paper(30)
    fast = replace(short, design=replace(short.design, gamma=np.array([25.0, 25.0])))
    path = tmp_path / "fast.toml"  # gamma/4, unfiltered: diverges across batches
    path.write_text(scenario_toml(fast, fast.model), encoding="utf-8")
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--batches", "2"]) == 0
    out = capsys.readouterr().out
    assert "diverges across batches" in out
    assert "cascade-ilc tune SCENARIO" in out and "horizons, weights and a learning filter" in out
