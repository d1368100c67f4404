"""Tests of cascade_ilc.tuning: the uncertainty set, the chosen filter re-analysed and simulated."""

import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from cascade_ilc.analysis import analyze
from cascade_ilc.cli import main
from cascade_ilc.engine import simulate_fast_ensemble
from cascade_ilc.exceptions import DesignError
from cascade_ilc.scenarios import load_scenario, make_design, paper_scenario, scenario_from_dict
from cascade_ilc.simulation import Disturbances
from cascade_ilc.tuning import scenario_toml, tune, uncertain_plants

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
        plants = uncertain_plants(PAPER.plant, 0.2, 0.5, draws=7, seed=3)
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
        a = uncertain_plants(PAPER.plant, 0.2, 0.5, draws=5, seed=1)
        b = uncertain_plants(PAPER.plant, 0.2, 0.5, draws=5, seed=1)
        for p, q in zip(a, b, strict=True):
            for s, t in zip(p.stages, q.stages, strict=True):
                np.testing.assert_array_equal(s.A, t.A)
        for p in a[17:]:
            for st0, st in zip(PAPER.plant.stages, p.stages, strict=True):
                assert 0.8 - 1e-12 <= dc_gain(st) / dc_gain(st0) <= 1.2 + 1e-12

    def test_bad_ranges(self):
        with pytest.raises(DesignError, match="gain must be a relative range in"):
            uncertain_plants(PAPER.plant, 1.5, 0.5)


def test_tuned_filter_is_reanalysed_and_simulated():
    sc = short_paper()
    plants = uncertain_plants(sc.plant, 0.2, 0.5, draws=4, seed=0)
    res = tune(sc, plants, cutoffs=[0.3, 0.8, 1.47, 2.5], search=400, verify=3000)
    assert res.learning_filter is not None
    assert res.verified["converged"] == len(plants) and not res.verified["failed"]
    design = replace(make_design(sc, "solution2"), filter=res.learning_filter)
    # re-analysed: every plant of the set converges by the window-independent verdict
    for p in plants:
        v = analyze(design, p, sc.reference, sc.disturbances, batches=5, transient=False).verdict
        assert v.kind == "converges", v.reason
    # simulated again, longer than the check: final SAE within 1.5x of each plant's best
    K = 6000
    d = np.stack([s.repeatable(sc.T) for s in sc.disturbances])
    dist = Disturbances(list(np.repeat(d[:, None, :], K, axis=1)))
    sae = np.asarray(simulate_fast_ensemble(design, sc.reference, plants, dist, keep="sae").sae)
    assert np.all(sae[:, -1] <= 1.5 * sae.min(axis=1))
    # the chosen cut-off has the smallest worst final SAE among the admissible ones
    assert res.learning_filter.cutoff == res.cutoffs[int(np.argmin(res.worst_final))]


def test_scenario_toml_reads_back():
    data = PAPER.to_dict()
    data["design"]["learning_filter"] = {"cutoff": 1.2, "order": 2}
    sc = scenario_from_dict(tomllib.loads(scenario_toml(data)))
    assert sc.learning_filter.cutoff == 1.2
    np.testing.assert_array_equal(sc.reference, PAPER.reference)


def test_cli_tune_writes_a_scenario_that_loads(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text(scenario_toml(short_paper().to_dict()), encoding="utf-8")
    out = tmp_path / "tuned"
    code = main(["tune", str(path), "--uncertainty", "gain=0.2,tau=0.5", "--draws", "2",
                 "--batches", "1000", "--out", str(out)])  # fmt: skip
    assert code == 0
    assert "plants converge" in capsys.readouterr().out
    tuned = load_scenario(out / "tuned.toml")
    assert tuned.learning_filter is not None
