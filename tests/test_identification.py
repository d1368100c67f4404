"""Tests of cascade_ilc.identification: least squares on recorded batches, per stage."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from cascade_ilc import (
    Cascade,
    IntegratedController,
    SubProcess,
    design_cascade,
    load_scenario,
    paper_scenario,
    robustness,
    run_scenario,
    simulate,
    uncertainty_set,
)
from cascade_ilc.cli import main
from cascade_ilc.identification import (
    BatchData,
    Identification,
    IdentificationError,
    PlantSet,
    assess_uncertainty,
    identify,
    plausible_plants,
    read_batches,
    scenario_toml,
)
from cascade_ilc.simulation import Disturbances

# Known stages (A, B by lag) of several orders and delays; the first is strictly proper.
SYSTEMS = {
    "2nd order, delay 1": ([1, -1.5, 0.7], [0, 1.0, 0.5]),
    "1st order, delay 0": ([1, -0.8], [1.0]),
    "1st order, delay 2": ([1, -0.6], [0, 0, 0.5, 0.3]),
}


def orders_of(A, B):
    """(na, nb, delay) of a known stage."""
    d = int(np.flatnonzero(B)[0])
    return (len(A) - 1, len(B) - d, d)


def carma_batches(A, B, seed, *, K=20, T=100, sd=0.1, lengths=None, d=None):
    """K open-loop batches of ``A y = B u + d + e`` from rest, PRBS-like u, white e."""
    rng = np.random.default_rng(seed)
    ys, us = [], []
    for k in range(K):
        L = T + 1 if lengths is None else lengths[k]
        u = rng.choice([-1.0, 1.0], L)
        e = sd * rng.standard_normal(L) + (0 if d is None else d[:L])
        ys.append(lfilter(B, A, u) + lfilter([1.0], A, e))
        us.append(u)
    return BatchData((("y0", "u")), tuple(np.array([y, u]) for y, u in zip(ys, us, strict=True)))


def theta_of(A, B):
    o = orders_of(A, B)
    return np.concatenate([A[1:], B[o[2] :]])


class TestLeastSquares:
    @pytest.mark.parametrize("name", list(SYSTEMS))
    @pytest.mark.parametrize("handling", ["none", "profile", "difference"])
    def test_true_parameters_within_3_se(self, name, handling):
        # 60 seeds x 20 batches: with correct standard errors all parameters of a seed lie
        # within 3 SE with probability 0.9973^p >= 0.989, so >= 95 % of seeds must.
        A, B = SYSTEMS[name]
        # (measured over 150 seeds: z-scores of std 0.92..1.09, 98-100 % of seeds inside)
        inside = []
        for seed in range(60):
            data = carma_batches(A, B, seed)
            s = identify(data, orders=[orders_of(A, B)], disturbance=handling, validate="last")
            s = s.stages[0]
            inside.append(np.all(np.abs(s.theta - theta_of(A, B)) <= 3 * s.stderr))
        assert np.mean(inside) >= 0.95

    def test_unequal_lengths_and_no_regressor_across_batches(self):
        # Batch lengths 30..129; the noise-free fit is exact (to rounding) only if no row
        # mixes two batches (each batch starts from rest).
        A, B = SYSTEMS["2nd order, delay 1"]
        lengths = list(range(30, 130, 5))
        data = carma_batches(A, B, 0, lengths=lengths, sd=0.0)
        s = identify(data, orders=[(2, 2, 1)], disturbance="none").stages[0]
        np.testing.assert_allclose(s.theta, theta_of(A, B), atol=1e-10)
        # the same batches joined two by two are no longer exact
        joined = BatchData(
            ("y0", "u"), tuple(np.hstack(data.records[k : k + 2]) for k in range(0, 20, 2))
        )
        j = identify(joined, orders=[(2, 2, 1)], disturbance="none", validate="last")
        assert np.max(np.abs(j.stages[0].theta - theta_of(A, B))) > 1e-3

    def test_covariance_is_symmetric_and_gives_the_stderr(self):
        A, B = SYSTEMS["1st order, delay 0"]
        s = identify(carma_batches(A, B, 3), orders=[(1, 1, 0)]).stages[0]
        np.testing.assert_allclose(s.covariance, s.covariance.T, rtol=1e-12)
        np.testing.assert_allclose(np.sqrt(np.diag(s.covariance)), s.stderr)
        # noise variance: sd = 0.1 -> 0.01, within a few percent for 2000 samples
        assert s.noise_variance == pytest.approx(0.01, rel=0.1)

    def test_poles_zeros_gain(self):
        A, B = SYSTEMS["2nd order, delay 1"]
        s = identify(carma_batches(A, B, 1, sd=0.0), orders=[(2, 2, 1)]).stages[0]
        np.testing.assert_allclose(np.sort_complex(s.poles), np.sort_complex(np.roots(A)))
        np.testing.assert_allclose(s.zeros, [-0.5])  # B = z^-1 (1 + 0.5 z^-1)
        assert s.gain == pytest.approx(1.5 / 0.2)  # B(1) / A(1)


class TestOrderSelection:
    @pytest.mark.parametrize("name", list(SYSTEMS))
    def test_bic_picks_the_true_orders(self, name):
        A, B = SYSTEMS[name]
        right = [
            identify(carma_batches(A, B, seed, K=10), validate="last").stages[0].orders
            == orders_of(A, B)
            for seed in range(20)
        ]
        assert np.mean(right) >= 0.9

    def test_criterion_table_covers_the_grid(self):
        A, B = SYSTEMS["1st order, delay 0"]
        ident = identify(carma_batches(A, B, 0, K=6), max_orders=(2, 2, 1), criterion="lobo")
        table = ident.stages[0].criterion
        assert len(table) == 2 * 2 * 2  # na 1..2, nb 1..2, delay 0..1 (innermost stage)
        assert all(r["lobo"] is not None and r["bic"] is not None for r in table)
        assert ident.stages[0].orders[2] == 0  # delay 1 would lose b0 = 1

    def test_outer_stage_is_strictly_proper(self):
        # Two stages: the outer one's delay is searched from 1 ((4)).
        data = two_stage_open_loop(0)
        ident = identify(data, max_orders=(2, 2, 1))
        assert {r["delay"] for r in ident.stages[0].criterion} == {1}
        assert ident.stages[0].B[0] == 0.0


class TestWhiteness:
    def test_true_model_passes_and_under_ordered_fails(self):
        A, B = SYSTEMS["2nd order, delay 1"]
        passed, failed = [], []
        for seed in range(20):
            data = carma_batches(A, B, seed)
            ok = identify(data, orders=[(2, 2, 1)], validate="last").stages[0]
            low = identify(data, orders=[(1, 2, 1)], validate="last").stages[0]
            passed.append(ok.ljung_box["p_value"] > 0.01)
            failed.append(low.ljung_box["p_value"] < 0.01)
        assert np.mean(passed) >= 0.9  # a 1 % test rejects a white residual 1 time in 100
        assert all(failed)

    def test_cross_correlation_band(self):
        A, B = SYSTEMS["1st order, delay 0"]
        s = identify(carma_batches(A, B, 0), orders=[(1, 1, 0)]).stages[0]
        assert s.band == pytest.approx(2.5758 / np.sqrt(20 * 101), rel=1e-4)  # 99 %, n = 2020
        assert s.autocorrelation[0] == pytest.approx(1.0)
        # LS makes the residual orthogonal to x(t) itself: lag 0 is zero to rounding
        assert abs(s.cross_correlation[0]) < 1e-8


def two_stage_open_loop(seed, K=8, T=100):
    """Paper's true process (42)-(43), PRBS valve, repeatable d0 and noisy d1."""
    rng = np.random.default_rng(seed)
    sc = paper_scenario()
    outer, inner = sc.plant.stages
    t = np.arange(T + 1)
    batches = []
    for _ in range(K):
        u = rng.choice([5.0, 15.0], T + 1)
        y1 = lfilter(inner.B, inner.A, u) + lfilter([1], inner.A, 2 * rng.uniform(-1, 1, T + 1))
        y0 = lfilter(outer.B, outer.A, y1) + lfilter([1], outer.A, 5 * np.sin(0.05 * t))
        batches.append(np.array([y0, y1, u]))
    return BatchData(("y0", "y1", "u"), tuple(batches))


@pytest.fixture(scope="module")
def data():
    """30 closed-loop batches of Solution 2 (design on (46)-(47)) on (42)-(43), seed 0."""
    sc = replace(paper_scenario(), solutions=("solution2",))
    res = run_scenario(sc, batches=30, seed=0)["solution2"]
    return BatchData.from_arrays([res.y[0], res.y[1]], res.u)


@pytest.fixture(scope="module")
def ident():
    """Both stages of the paper's process from 8 open-loop batches."""
    return identify(two_stage_open_loop(0), orders=[(2, 2, 1), (1, 1, 0)])


class TestClosedLoopRepeatable:
    """Closed-loop data of Solution 2 on the paper's process, with the repeatable d0 (44)."""

    def test_profile_recovers_both_stages(self, data):
        ident = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance="profile")
        outer, inner = ident.stages
        # the outer stage has no noise, only d0: exact to rounding
        np.testing.assert_allclose(outer.theta, [-1.607, 0.6086, 1.239, -0.9282], atol=1e-8)
        assert np.all(np.abs(inner.theta - [-0.85, 1.0]) <= 3 * inner.stderr)

    def test_plain_fit_is_biased(self, data):
        plain = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance="none")
        a1 = plain.stages[0].theta[0]
        # measured: a1 = -1.88 instead of -1.607 (an error of 0.27, about 100 SE), so the
        # fitted A0 has a pole near 0.99 instead of 0.83, 0.77
        assert abs(a1 - -1.607) > 0.2
        assert abs(a1 - -1.607) > 50 * plain.stages[0].stderr[0]

    def test_offsets_do_not_remove_a_sinusoid(self, data):
        for h in ("offset", "batch-offset"):
            s = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance=h).stages[0]
            assert abs(s.theta[0] - -1.607) > 0.2  # measured 0.27, as the plain fit

    def test_difference_is_exact_on_the_outer_stage(self, data):
        s = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance="difference").stages[0]
        np.testing.assert_allclose(s.theta, [-1.607, 0.6086, 1.239, -0.9282], atol=1e-8)


class TestDesignOnIdentifiedModel:
    def test_sae_within_1_5x_of_the_design_on_the_true_model(self):
        # 4 PRBS batches of the valve, then 16 closed-loop batches of Solution 2 on the
        # paper's models (46)-(47); identify; design on the identified model; run it on the
        # true process (42)-(43) and compare with the design on the true model itself.
        sc = paper_scenario()
        exp = identification_experiment(sc, seed=0)
        ident = identify(exp, max_orders=(2, 2, 2))
        assert [s.orders for s in ident.stages] == [(2, 2, 1), (1, 1, 0)]
        w = sc.design
        K = 30
        dist = Disturbances.draw(sc.disturbances, K, sc.T, 1)

        def sae(model):
            d = design_cascade(model, w.N, w.M, w.alpha, w.beta, w.gamma)
            return simulate(IntegratedController(d, sc.reference), sc.plant, dist).sae

        ident_sae, true_sae = sae(ident.model), sae(sc.plant)
        assert np.mean(ident_sae[9:]) <= 1.5 * np.mean(true_sae[9:])
        assert np.all(ident_sae[9:] <= 1.5 * true_sae[9:])


def identification_experiment(sc, seed, prbs=4, closed=16):
    """PRBS valve batches, then closed loop on the paper's design models (docs)."""
    rng = np.random.default_rng(seed)
    outer, inner = sc.plant.stages
    T = sc.T
    t = np.arange(T + 1)
    batches = []
    for _ in range(prbs):
        u = np.repeat(rng.choice([5.0, 25.0], (T + 1) // 5 + 1), 5)[: T + 1]
        y1 = lfilter(inner.B, inner.A, u) + lfilter([1], inner.A, 2 * rng.uniform(-1, 1, T + 1))
        y0 = lfilter(outer.B, outer.A, y1) + lfilter([1], outer.A, 5 * np.sin(0.05 * t))
        batches.append(np.array([y0, y1, u]))
    res = run_scenario(replace(sc, solutions=("solution2",)), batches=closed, seed=seed)
    r = res["solution2"]
    batches += [np.array([r.y[0][k], r.y[1][k], r.u[k]]) for k in range(closed)]
    return BatchData(("y0", "y1", "u"), tuple(batches))


class TestUncertainty:
    def test_draws_are_stable_and_counted(self, ident):
        plants = plausible_plants(ident, 20, seed=0)
        assert isinstance(plants, PlantSet) and len(plants) == 21  # nominal + 20
        assert plants.drawn == 20 + plants.rejected
        for p in plants:
            for st in p.stages:
                assert np.all(np.abs(np.roots(st.A)) < 1)
        assert plants[0].stages[0].A.tolist() == ident.stages[0].A.tolist()
        # same seed, same draws; analysis.uncertainty_set reaches the same function
        again = uncertainty_set(ident, 20, seed=0)
        assert [p.stages[0].A.tolist() for p in again] == [p.stages[0].A.tolist() for p in plants]

    def test_unstable_draws_are_rejected(self, ident):
        # A pole at 0.95 with a standard error of 0.05: about 16 % of draws are unstable.
        s = ident.stages[1]
        wide = replace(
            ident,
            stages=(ident.stages[0], replace(s, theta=np.array([-0.95, 1.0]),
                                             covariance=np.diag([0.05**2, 1e-4]))),
        )  # fmt: skip
        plants = plausible_plants(wide, 200, seed=1)
        assert 0.08 < plants.rejected / plants.drawn < 0.25  # P(N(0.95, 0.05) >= 1) = 0.159

    def test_draws_spread_as_the_covariance(self, ident):
        plants = plausible_plants(ident, 400, seed=2)
        a = np.array([p.stages[1].A[1] for p in plants[1:]])
        se = ident.stages[1].stderr[0]
        assert np.std(a) == pytest.approx(se, rel=0.15)

    def test_robustness_and_filter_accept_the_draws(self, ident):
        sc = paper_scenario()
        w = sc.design
        design = design_cascade(ident.model, w.N, w.M, w.alpha, w.beta, w.gamma)
        plants = plausible_plants(ident, 5, seed=0)
        ref = sc.reference[:41]  # T = 40 keeps the analyses small
        rob = robustness(design, plants, ref, transient=False)
        assert len(rob.verdicts) == 6
        rep = assess_uncertainty(design, plants, ref)
        assert 0.0 <= rep.share <= 1.0 and rep.plants == 6
        assert rep.to_dict()["rejected_unstable_draws"] == plants.rejected

    def test_json_round_trip(self, ident, tmp_path):
        path = tmp_path / "identification.json"
        path.write_text(json.dumps(ident.to_dict()), encoding="utf-8")
        back = Identification.load(path)
        np.testing.assert_array_equal(back.stages[0].covariance, ident.stages[0].covariance)
        assert back.model == ident.model


class TestReaders:
    def test_csv_with_column_mapping(self, tmp_path):
        data = two_stage_open_loop(0, K=3, T=20)
        rows = ["cycle,sample,cavity,hydraulic,valve"]
        for k, b in enumerate(data.records):
            rows += [f"{k + 7},{t},{b[0, t]:.17g},{b[1, t]:.17g},{b[2, t]:.17g}" for t in range(21)]
        (tmp_path / "d.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
        cols = {"batch": "cycle", "t": "sample", "y0": "cavity", "y1": "hydraulic", "u": "valve"}
        back = read_batches(tmp_path / "d.csv", columns=cols)
        assert back.labels == ("7", "8", "9")
        for a, b in zip(back.records, data.records, strict=True):
            np.testing.assert_array_equal(a, b)

    def test_column_map_file(self):
        from cascade_ilc.cli import _column_map

        # examples/identify/columns.toml maps the roles to recorded.csv's column names
        cols = _column_map(str(Path(__file__).parents[1] / "examples/identify/columns.toml"))
        assert cols == {
            "batch": "cycle", "t": "sample", "y0": "cavity", "y1": "hydraulic", "u": "valve"
        }  # fmt: skip

    def test_hostile_files_never_show_their_content(self, tmp_path):
        secret = "root:x:0:0:SECRET-TEXT"
        (tmp_path / "a.csv").write_text(f"batch,t,y0,u\n1,0,{secret},1\n", encoding="utf-8")
        (tmp_path / "b.csv").write_text(f"{secret}\n1\n", encoding="utf-8")
        (tmp_path / "c.npz").write_text(secret, encoding="utf-8")
        (tmp_path / "d.json").write_text(secret, encoding="utf-8")
        np.savez(tmp_path / "e.npz", y0=np.zeros((1, 2)), u=np.array([[secret] * 2]))
        calls = {n: (lambda n=n: read_batches(tmp_path / n)) for n in ("a.csv", "b.csv", "c.npz")}
        calls["d.json"] = lambda: Identification.load(tmp_path / "d.json")
        calls["e.npz"] = lambda: read_batches(tmp_path / "e.npz")
        for name, call in calls.items():
            with pytest.raises(IdentificationError, match=name) as info:
                call()
            assert "SECRET" not in str(info.value)  # names the file, never shows what it holds

    def test_npz_wide_and_long(self, tmp_path):
        data = two_stage_open_loop(0, K=3, T=20)
        y0, y1, u = (np.array([b[i] for b in data.records]) for i in range(3))
        np.savez(tmp_path / "w.npz", y0=y0, y1=y1, u=u)
        wide = read_batches(tmp_path / "w.npz")
        np.testing.assert_array_equal(wide.records[2], data.records[2])
        long = {
            "batch": np.repeat([1, 2], [5, 3]),
            "t": np.r_[0:5, 0:3],
            "y0": np.arange(8.0),
            "u": np.ones(8),
        }
        np.savez(tmp_path / "l.npz", **long)
        back = read_batches(tmp_path / "l.npz")
        assert back.lengths == (5, 3) and back.signals == ("y0", "u")

    def test_signals_npz_of_the_cli(self, tmp_path):
        # the layout cli._write gives signals.npz: <solution>_y0, _y1, _u, _d0, _d1, reference
        sig = {"reference": np.ones(11)}
        for sol in ("solution1", "solution2"):
            for name in ("y0", "y1", "u", "d0", "d1"):
                sig[f"{sol}_{name}"] = np.full((3, 11), 2.0 if sol == "solution2" else 1.0)
        np.savez_compressed(tmp_path / "signals.npz", **sig)
        with pytest.raises(IdentificationError, match="several solutions"):
            read_batches(tmp_path / "signals.npz")
        data = read_batches(tmp_path / "signals.npz", solution="solution2")
        assert data.signals == ("y0", "y1", "u") and data.lengths == (11,) * 3
        assert np.all(data.records[0] == 2.0)


# -- bad data: one test each (also rows of tests/test_bad_input.py) ------------------------


def write_csv(tmp_path, lines):
    p = tmp_path / "bad.csv"
    p.write_text("batch,t,y0,u\n" + "\n".join(lines) + "\n", encoding="utf-8")
    return p


class TestBadData:
    def test_missing_sample(self, tmp_path):
        p = write_csv(tmp_path, ["1,0,0,1", "1,1,0,1", "1,3,0,1"])
        with pytest.raises(
            IdentificationError,
            match=r"batch 1, row 4: t goes from 1 to 3: samples 2..2 are missing",
        ):
            read_batches(p)

    def test_empty_cell(self, tmp_path):
        p = write_csv(tmp_path, ["1,0,0,1", "1,1,,1"])
        with pytest.raises(
            IdentificationError, match=r"row 3, column 'y0': an empty cell \(a missing sample\)"
        ):
            read_batches(p)

    def test_nan(self, tmp_path):
        p = write_csv(tmp_path, ["1,0,0,1", "2,0,0,1", "2,1,nan,1"])
        with pytest.raises(IdentificationError, match=r"batch 2, row 4: y0 is nan"):
            read_batches(p)

    def test_non_monotone_t(self, tmp_path):
        p = write_csv(tmp_path, ["1,0,0,1", "1,1,0,1", "1,2,0,1", "1,1,0,1"])
        with pytest.raises(
            IdentificationError, match=r"batch 1, row 5: t goes from 2 to 1: t is not increasing"
        ):
            read_batches(p)

    def test_unequal_signal_lengths(self, tmp_path):
        np.savez(tmp_path / "u.npz", y0=np.zeros((2, 5)), u=np.zeros((2, 4)))
        with pytest.raises(
            IdentificationError, match=r"unequal shapes \(y0 \(2, 5\), u \(2, 4\)\)"
        ):
            read_batches(tmp_path / "u.npz")

    def test_too_few_batches_for_the_orders(self):
        data = BatchData(("y0", "u"), (np.ones((2, 3)), np.ones((2, 3))))
        with pytest.raises(IdentificationError, match=r"too few batches for these orders"):
            identify(data, orders=[(3, 3, 0)], disturbance="none", validate="last")

    def test_batch_not_from_rest(self, tmp_path):
        p = write_csv(tmp_path, ["1,5,0,1"])
        with pytest.raises(IdentificationError, match=r"batch 1, row 2: the batch starts at t = 5"):
            read_batches(p)


class TestCli:
    def test_identify_writes_model_and_scenario(self, tmp_path):
        data = two_stage_open_loop(0, K=6)
        y0, y1, u = (np.array([b[i] for b in data.records]) for i in range(3))
        np.savez(tmp_path / "rec.npz", y0=y0, y1=y1, u=u)
        out = tmp_path / "id"
        code = main([
            "identify", str(tmp_path / "rec.npz"), "--out", str(out), "--orders", "2,2,1", "1,1,0",
            "--validate", "last", "--scenario", "examples/paper.toml",
        ])  # fmt: skip
        assert code == 0
        for name in ("model.toml", "identification.json", "y0_fit.png", "y1_residuals.png"):
            assert (out / name).is_file()
        sc = load_scenario(out / "scenario.toml")
        ident = Identification.load(out / "identification.json")
        assert sc.model == ident.model and sc.plant == paper_scenario().plant
        # model.toml pastes into a scenario
        text = (out / "model.toml").read_text()
        assert text.count("[[model.stages]]") == 2

    def test_bad_orders_exit_2(self, tmp_path, capsys):
        np.savez(tmp_path / "r.npz", y0=np.zeros((3, 5)), u=np.ones((3, 5)))
        assert (
            main(["identify", str(tmp_path / "r.npz"), "--out", str(tmp_path), "--orders", "x"])
            == 2
        )
        assert "--orders takes 'auto' or na,nb,delay" in capsys.readouterr().err


def test_scenario_toml_round_trip():
    sc = paper_scenario()
    model = Cascade.of(SubProcess([1, -0.9], [0, 1.0]), SubProcess([1, -0.8], [1.0]))
    import tomllib

    from cascade_ilc.scenarios import scenario_from_dict

    back = scenario_from_dict(tomllib.loads(scenario_toml(sc, model)))
    assert back.model == model and back.plant == sc.plant
    np.testing.assert_array_equal(back.reference, sc.reference)


SMALL = """
T = 30
batches = 5
solutions = ["solution2"]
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
steps = [{ at = 15, value = 300 }]
[disturbance.d0]
sinusoids = [{ amplitude = 5, frequency = 0.05, phase = 0 }]
[disturbance.d1]
noise = 2
"""


def test_cli_identify_then_analyze_with_the_uncertainty(tmp_path, capsys, monkeypatch):
    import cascade_ilc.cli as cli

    # the tuning maps and the perturbation margin of `analyze` are tested in test_cli.py
    # and take most of its time: left out here
    monkeypatch.setattr(cli, "_tuning_jobs", lambda scenario, key: {})
    monkeypatch.setattr(cli, "_margin", lambda scenario, key: None)
    (tmp_path / "small.toml").write_text(SMALL, encoding="utf-8")
    data = two_stage_open_loop(0, K=6)
    y0, y1, u = (np.array([b[i] for b in data.records]) for i in range(3))
    np.savez(tmp_path / "rec.npz", y0=y0, y1=y1, u=u)
    out = tmp_path / "id"
    args = ["identify", str(tmp_path / "rec.npz"), "--out", str(out), "--orders", "2,2,1", "1,1,0"]
    assert main([*args, "--scenario", str(tmp_path / "small.toml")]) == 0
    ana = tmp_path / "ana"
    assert main([
        "analyze", str(out / "scenario.toml"), "--out", str(ana), "--batches", "5",
        "--uncertainty", str(out / "identification.json"), "--draws", "3",
    ]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "Solution 2 over 4 plants plausible after" in text
    u = json.loads((ana / "analysis.json").read_text())["uncertainty"]
    assert u["plants"] == 4 and 0 <= u["share_converging"] <= 1
