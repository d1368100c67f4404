"""Tests of cascade_ilc.scenarios: the paper's scenario, scenario files, running them."""

import copy
import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cascade_ilc.exceptions import ScenarioError
from cascade_ilc.scenarios import (
    PAPER_NOTES,
    load_scenario,
    make_controller,
    make_design,
    paper_scenario,
    run_scenario,
    scenario_from_dict,
)
from cascade_ilc.simulation import SignalSpec

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE = EXAMPLES / "paper.toml"


def example_dict():
    return tomllib.loads(EXAMPLE.read_text())


class TestPaperScenario:
    def test_section_5(self):
        sc = paper_scenario()
        # (42)-(43) plant, (46)-(47) models
        np.testing.assert_array_equal(sc.plant.outer.A, [1, -1.607, 0.6086])
        np.testing.assert_array_equal(sc.plant.outer.B, [0, 1.239, -0.9282])
        np.testing.assert_array_equal(sc.plant.inner.A, [1, -0.85])
        np.testing.assert_array_equal(sc.plant.inner.B, [1])
        np.testing.assert_array_equal(sc.model.outer.A, [1, -0.995])
        np.testing.assert_array_equal(sc.model.outer.B, [0, 0, 1])
        np.testing.assert_array_equal(sc.model.inner.A, [1, -0.8])
        # Table 1
        assert (sc.design.N, sc.design.M) == (5, 2) == (sc.baseline.N, sc.baseline.M)
        np.testing.assert_array_equal(sc.design.alpha, 1.0)
        np.testing.assert_array_equal(sc.design.beta, 10.0)
        np.testing.assert_array_equal(sc.design.gamma, 100.0)
        np.testing.assert_array_equal(sc.baseline.gamma, 100.0)
        # (44)-(45)
        assert sc.d0 == SignalSpec(sinusoids=((5.0, 0.05, 0.0),))
        assert sc.d1 == SignalSpec(noise=2.0)
        # docs/conventions.md: T = 200, y_r = 200 for t < 100, 300 from t = 100 (not in the paper)
        assert sc.T == 200
        assert sc.reference[99] == 200.0 and sc.reference[100] == 300.0
        assert sc.batches == 20
        assert "neither T nor the reference" in sc.notes[0]

    def test_example_file_is_the_paper_scenario(self):
        assert load_scenario(EXAMPLE).to_dict() == paper_scenario().to_dict()

    def test_solution_1_explodes_solution_2_learns(self):
        # Section 5: Solution 1 "totally unstable" (Fig. 4); Solution 2 tracks after two or
        # three batches (Figs. 5-6). The thresholds: SAE_1(1) > 1e6 and
        # SAE_2(5) < SAE_2(1) / 5.
        res = run_scenario(paper_scenario(), batches=5, seed=0)
        assert res["solution1"].sae[0] > 1e6
        s2 = res["solution2"].sae
        assert s2[4] < s2[0] / 5

    def test_exact_model_never_gets_worse(self):
        # Plant equal to the model, no disturbance: SAE of Solution 2 does not increase
        # over 30 batches.
        sc = paper_scenario()
        d = sc.to_dict()
        d["plant"] = d["model"]
        d["disturbance"] = {}
        d["solutions"] = ["solution2"]
        sae = run_scenario(scenario_from_dict(d), batches=30)["solution2"].sae
        assert np.all(np.diff(sae) <= 1e-9 * sae[:-1])

    def test_seeds(self):
        sc = paper_scenario()
        a = run_scenario(sc, batches=3, seed=4)["solution2"]
        b = run_scenario(sc, batches=3, seed=4)["solution2"]
        c = run_scenario(sc, batches=3, seed=5)["solution2"]
        np.testing.assert_array_equal(a.sae, b.sae)
        np.testing.assert_array_equal(a.d1, b.d1)
        assert not np.array_equal(a.d1, c.d1)
        assert not np.array_equal(a.sae, c.sae)

    def test_common_disturbances(self):
        res = run_scenario(paper_scenario(), batches=2)
        np.testing.assert_array_equal(res["solution1"].d1, res["solution2"].d1)

    def test_three_loop_solution_key(self):
        d = paper_scenario().to_dict()
        d["solutions"] = ["solution2", "solution2-loops"]
        res = run_scenario(scenario_from_dict(d), batches=3)
        gap = np.max(np.abs(res["solution2"].u - res["solution2-loops"].u))
        assert gap <= 1e-9 * np.max(np.abs(res["solution2"].u))

    def test_notes_constant(self):
        assert paper_scenario().notes == PAPER_NOTES


class TestScenarioFiles:
    def test_round_trip(self):
        sc = scenario_from_dict(example_dict())
        again = scenario_from_dict(json.loads(json.dumps(sc.to_dict())))
        assert again.to_dict() == sc.to_dict()

    def test_higher_orders_and_vectors(self):
        d = example_dict()
        d["plant"]["stages"][0] = {"A": [1, -1.2, 0.35], "B": [0, 0.5, 0.3, -0.1]}
        d["model"]["stages"][1] = {"A": [1, -0.9, 0.2], "B": [0.8, 0.4]}
        d["design"] = {"N": 3, "M": 2, "alpha": [1, 2, 3], "beta": 0.5, "gamma": [10, 20]}
        sc = scenario_from_dict(d)
        np.testing.assert_array_equal(sc.design.alpha, [1, 2, 3])
        np.testing.assert_array_equal(sc.design.gamma, [10, 20])
        assert sc.baseline.N == 5  # [baseline] of the example keeps its own horizons

    def test_baseline_defaults_to_design(self):
        d = example_dict()
        del d["baseline"]
        d["design"]["N"] = 7
        sc = scenario_from_dict(d)
        assert (sc.baseline.N, sc.baseline.M) == (7, 2)
        np.testing.assert_array_equal(sc.baseline.gamma, 100.0)

    def test_reference_steps_and_ramps(self):
        d = example_dict()
        d["T"] = 10
        d["reference"] = {
            "initial": 1.0,
            "ramps": [{"start": 2, "stop": 4, "to": 3.0}],
            "steps": [{"at": 7, "value": -1.0}],
        }
        ref = scenario_from_dict(d).reference
        # 1 until t = 2, linear to 3 at t = 4, held, then -1 from t = 7.
        np.testing.assert_allclose(ref, [1, 1, 1, 2, 3, 3, 3, -1, -1, -1, -1])

    def test_reference_values(self):
        d = example_dict()
        d["T"] = 3
        d["reference"] = {"values": [0, 1, 2, 3]}
        np.testing.assert_array_equal(scenario_from_dict(d).reference, [0, 1, 2, 3])

    def test_defaults(self):
        d = example_dict()
        for key in ("batches", "seed", "solutions", "name", "notes", "description", "disturbance"):
            d.pop(key)
        sc = scenario_from_dict(d)
        assert sc.batches == 20 and sc.seed == 0
        assert sc.solutions == ("solution1", "solution2")
        assert sc.d1 == SignalSpec()


def mutate(path, value):
    """The example as a dict with the key at ``path`` set to ``value`` (or removed)."""
    d = copy.deepcopy(example_dict())
    node = d
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


BAD = [
    (("T",), KeyError, "missing key 'T'"),
    (("T",), 0, "T must be an integer >= 1, got 0"),
    (("T",), "200", r"T must be an integer, got '200' \(str\)"),
    (("T",), True, "T must be an integer"),
    (("batches",), 0, "batches must be an integer >= 1"),
    (("seed",), -1, "seed must be an integer >= 0"),
    (("colour",), "red", "unknown key 'colour'"),
    (("solutions",), ["solution3"], r"solutions\[0\] must be one of"),
    (("solutions",), [], "at least one solution"),
    (("solutions",), "solution1", "solutions must be a list"),
    (("plant",), KeyError, "missing key 'plant'"),
    (
        ("plant", "stages"),
        [{"A": [1], "B": [1]}],
        "plant.stages must list at least 2 stages, outermost",
    ),
    (("plant", "stages", 0, "C"), [1], r"unknown key 'plant.stages\[0\].C'"),
    (("plant", "stages", 0, "A"), KeyError, r"missing key 'plant.stages\[0\].A'"),
    (("plant", "stages", 0, "A"), [2, 1], r"plant.stages\[0\].*A must be monic.*is 2, expected 1"),
    (("plant", "stages", 0, "B"), [0.3, 1], r"B0 .* must be strictly proper.*is 0.3, expected 0"),
    (("plant", "stages", 0, "B"), [0, "x"], r"plant.stages\[0\].B\[1\] must be a finite number"),
    (("plant", "stages", 0, "B"), [], r"plant.stages\[0\].B must be a non-empty list"),
    (("model", "stages", 1, "B"), [0.0], "B must have a non-zero coefficient"),
    (("design", "N"), 0, "design.N must be an integer >= 1"),
    (("design", "M"), 9, r"design: M must satisfy 1 <= M <= N = 5"),
    (("design", "M"), KeyError, "missing key 'design.M'"),
    (("design", "gamma"), 0, r"gamma must be > 0"),
    (("design", "beta"), -1, r"beta must be >= 0"),
    (("design", "alpha"), [1, 1], "alpha must have 5 entries, got 2"),
    (("design", "alpha"), "one", "design.alpha must be a number"),
    (("design", "rho"), 1, "unknown key 'design.rho'"),
    (("baseline", "beta"), 1, "unknown key 'baseline.beta'"),
    (("reference",), {"values": [1, 2]}, "reference.values must have T \\+ 1 = 201 values, got 2"),
    (("reference",), {}, "needs 'values', or 'initial'"),
    (("reference", "steps"), [{"at": 300, "value": 1}], r"reference.steps\[0\] ends at t = 300"),
    (("reference", "steps"), [{"at": 3}], r"missing key 'reference.steps\[0\].value'"),
    (("reference", "ramps"), [{"start": 5, "stop": 5, "to": 1}], r"stop must be an integer >= 6"),
    (("reference", "values"), [1.0] * 201, "reference.values excludes reference.initial"),
    (("disturbance", "d2"), {}, "unknown key 'disturbance.d2'"),
    (("disturbance", "d1", "noise"), -2, "disturbance.d1: noise must be >= 0"),
    (("disturbance", "d1", "noise_kind"), "pink", "noise_kind must be 'uniform' or 'gaussian'"),
    (("disturbance", "d0", "sinusoids"), [{"amplitude": 1}], "missing key.*frequency"),
    (
        ("disturbance", "d0", "sinusoids"),
        [{"amplitude": "big", "frequency": 1}],
        "amplitude must be a number",
    ),
    (("notes",), [1], "notes must be a list of strings"),
    (("design", "beta"), float("inf"), "design.beta must be finite, got inf"),
]


class TestBadScenarios:
    @pytest.mark.parametrize(
        ("path", "value", "match"), BAD, ids=[".".join(map(str, b[0])) for b in BAD]
    )
    def test_message_names_the_key(self, path, value, match):
        with pytest.raises(ScenarioError, match=match):
            scenario_from_dict(mutate(path, value))

    def test_not_a_table(self):
        with pytest.raises(ScenarioError, match="plant must be a table"):
            scenario_from_dict(mutate(("plant",), [1, 2]))

    def test_empty_file(self, tmp_path):
        f = tmp_path / "empty.toml"
        f.write_text("  \n")
        with pytest.raises(ScenarioError, match=r"empty\.toml: the scenario file is empty"):
            load_scenario(f)

    def test_not_utf8(self, tmp_path):
        f = tmp_path / "latin1.toml"
        f.write_bytes(EXAMPLE.read_bytes().replace(b'name = "paper"', b'name = "caf\xe9"'))
        with pytest.raises(ScenarioError, match=r"latin1\.toml: the scenario file must be UTF-8"):
            load_scenario(f)

    @pytest.mark.parametrize("key", ["alpha", "beta", "gamma"])
    def test_design_weights_are_required(self, key):
        with pytest.raises(ScenarioError, match=f"missing key 'design.{key}'"):
            scenario_from_dict(mutate(("design", key), KeyError))

    def test_not_toml(self, tmp_path):
        f = tmp_path / "bad.toml"
        f.write_text("T = = 3\n")
        with pytest.raises(ScenarioError, match=r"bad\.toml: not valid TOML"):
            load_scenario(f)

    def test_missing_file(self, tmp_path):
        with pytest.raises(ScenarioError, match="cannot read the scenario file"):
            load_scenario(tmp_path / "nope.toml")

    def test_file_name_in_message(self, tmp_path):
        f = tmp_path / "s.toml"
        f.write_text(EXAMPLE.read_text().replace("T = 200", "T = -4"))
        with pytest.raises(ScenarioError, match=r"s\.toml: T must be an integer >= 1, got -4"):
            load_scenario(f)

    @pytest.mark.parametrize(("kw", "match"), [({"batches": 0}, "batches"), ({"seed": -3}, "seed")])
    def test_run_overrides(self, kw, match):
        with pytest.raises(ScenarioError, match=match):
            run_scenario(paper_scenario(), **kw)


class TestExplicitDisturbances:
    def test_inline_values(self):
        d = example_dict()
        d["T"] = 3
        d["reference"] = {"values": [1, 1, 1, 1]}
        d["disturbance"] = {
            "d0": {"values": [0, 1, 2, 3]},
            "d1": {"values": [[1, 1, 1, 1], [2, 2, 2, 2]]},
        }
        res = run_scenario(scenario_from_dict(d), batches=2)["solution2"]
        np.testing.assert_array_equal(res.d0, [[0, 1, 2, 3], [0, 1, 2, 3]])
        np.testing.assert_array_equal(res.d1, [[1, 1, 1, 1], [2, 2, 2, 2]])
        with pytest.raises(ScenarioError, match=r"disturbance\.d1: .* 2 rows .* fewer than the 3"):
            run_scenario(scenario_from_dict(d), batches=3)

    def test_file_relative_to_scenario(self, tmp_path):
        rng = np.random.default_rng(0)
        table = rng.normal(size=(2, 201))
        np.savetxt(tmp_path / "d1.csv", table, delimiter=",")
        np.save(tmp_path / "d0.npy", table[0])
        text = (
            EXAMPLE.read_text()
            .replace('noise = 2\nnoise_kind = "uniform"', 'file = "d1.csv"')
            .replace("[disturbance.d0]\n", '[disturbance.d0]\nfile = "d0.npy"\n')
        )
        (tmp_path / "s.toml").write_text(text)
        sc = load_scenario(tmp_path / "s.toml")
        res = run_scenario(sc, batches=2)["solution2"]
        sinus = 5 * np.sin(0.05 * np.arange(201))  # (44) is kept and the file is added
        np.testing.assert_allclose(res.d0, np.broadcast_to(sinus + table[0], (2, 201)))
        np.testing.assert_allclose(res.d1, table)
        assert (
            load_scenario(tmp_path / "s.toml").to_dict()
            == scenario_from_dict(sc.to_dict()).to_dict()
        )

    @pytest.mark.parametrize(
        ("d1", "match"),
        [
            ({"values": [1, 2]}, "need T \\+ 1 = 201 samples per batch, got 2"),
            ({"values": [[1] * 201, [1] * 200]}, "rows must all have the same length"),
            ({"values": [1, "a"]}, r"values\[0\]\[1\] must be a finite number"),
            ({"values": [1] * 201, "file": "x.csv"}, "excludes"),
            ({"file": "missing.csv"}, "disturbance.d1.file: .*missing.csv: cannot read"),
            ({"file": "nan.csv"}, "nan.csv: line 1, column 2: expected a finite number"),
        ],
    )
    def test_bad(self, d1, match, tmp_path):
        (tmp_path / "nan.csv").write_text("1, nan, 2\n")
        with pytest.raises(ScenarioError, match=match):
            scenario_from_dict(mutate(("disturbance", "d1"), d1), base_dir=tmp_path)


class TestScenarioConsistency:
    """Checks that need several keys at once; the message still names the table."""

    def test_baseline_cannot_inherit_a_vector_of_another_length(self):
        d = example_dict()
        d["design"].update(N=6, alpha=[1, 2, 3, 1, 2, 3])
        d["baseline"] = {"N": 4, "M": 2}
        with pytest.raises(
            ScenarioError, match=r"baseline.alpha must be given: design.alpha has 6"
        ):
            scenario_from_dict(d)
        d["baseline"]["alpha"] = 1.0
        assert scenario_from_dict(d).baseline.N == 4

    def test_design_errors_name_the_table(self):
        d = example_dict()
        d["baseline"] = {"N": 1, "M": 1}  # the series model (48) has a delay of 2
        with pytest.raises(ScenarioError, match=r"baseline: the input has no effect .* N = 1"):
            scenario_from_dict(d)

    def test_three_loop_form_needs_nonsingular_p(self):
        d = example_dict()
        d["design"]["beta"] = 0  # with B0 = q^-2, G0'QG0 + R is singular
        d["solutions"] = ["solution2-loops"]
        with pytest.raises(
            ScenarioError, match=r"loop form .* needs G0'QG0 \+ R \(every P_j\) non-singular"
        ):
            scenario_from_dict(d)
        d["solutions"] = ["solution2"]
        scenario_from_dict(d)  # the integrated law exists

    def test_duplicate_solution(self):
        with pytest.raises(ScenarioError, match=r"solutions\[1\] repeats 'solution2'"):
            scenario_from_dict(mutate(("solutions",), ["solution2", "solution2"]))

    @pytest.mark.parametrize(
        "reference",
        [
            {
                "initial": 0,
                "ramps": [{"start": 2, "stop": 60, "to": 8}],
                "steps": [{"at": 5, "value": 1}],
            },
            {"initial": 0, "steps": [{"at": 5, "value": 1}, {"at": 5, "value": 2}]},
        ],
    )
    def test_overlapping_reference_events(self, reference):
        with pytest.raises(ScenarioError, match="overlaps"):
            scenario_from_dict(mutate(("reference",), reference))

    def test_step_at_the_end_of_a_ramp(self):
        d = mutate(
            ("reference",),
            {
                "initial": 0,
                "ramps": [{"start": 0, "stop": 2, "to": 2}],
                "steps": [{"at": 2, "value": 5}],
            },
        )
        d["T"] = 3
        np.testing.assert_allclose(scenario_from_dict(d).reference, [0, 1, 5, 5])

    def test_three_stages(self):
        d = example_dict()
        stages = d["plant"]["stages"]
        mid = {"A": [1, -0.5], "B": [0, 0.8]}
        d["plant"]["stages"] = d["model"]["stages"] = [stages[0], mid, stages[1]]
        d["design"]["beta"] = [[10], [5]]  # one row per stage below the outermost
        d["disturbance"]["d2"] = {"noise": 1}
        sc = scenario_from_dict(d)
        assert sc.stages == 3 and len(sc.disturbances) == 3
        assert sc.disturbances[2] == SignalSpec(noise=1.0)
        np.testing.assert_array_equal(sc.design.betas(2), [[10.0] * 5, [5.0] * 5])
        res = run_scenario(sc, batches=2)
        assert res["solution2"].y.shape == (3, 2, 201)
        assert scenario_from_dict(sc.to_dict()).to_dict() == sc.to_dict()

    def test_two_stage_key_needs_a_longer_chain(self):
        with pytest.raises(ScenarioError, match="solution2-two-stage drops the intermediate"):
            scenario_from_dict(mutate(("solutions",), ["solution2-two-stage"]))

    def test_two_stage_key_on_three_stages(self):
        sc = load_scenario(EXAMPLES / "three_stage.toml")
        design = make_design(sc, "solution2-two-stage")
        assert design.stages == 2
        # the outer stage of the reduced design is cavity x nozzle, (48)
        np.testing.assert_allclose(
            design.model.outer.A, np.convolve(sc.model.stages[0].A, sc.model.stages[1].A)
        )
        assert design.model.inner is sc.model.inner
        ctrl = make_controller(sc, "solution2-two-stage")
        assert ctrl.observed == (0, 2) and ctrl.stages == 3

    def test_stage_counts_must_match(self):
        d = example_dict()
        stages = d["plant"]["stages"]
        d["plant"]["stages"] = [stages[0], stages[0], stages[1]]
        with pytest.raises(ScenarioError, match=r"model\.stages lists 2 stages, plant\.stages 3"):
            scenario_from_dict(d)

    def test_disturbance_beyond_the_stages(self):
        with pytest.raises(ScenarioError, match=r"unknown key 'disturbance.d2'"):
            scenario_from_dict(mutate(("disturbance", "d2"), {"noise": 1}))

    def test_beta_rows_must_match_the_stages(self):
        with pytest.raises(ScenarioError, match="design: beta has 3 rows, expected 1"):
            scenario_from_dict(mutate(("design", "beta"), [[1], [2], [3]]))

    def test_disturbance_rows_name_the_signal(self):
        d = mutate(("disturbance", "d1", "values"), [[0.0] * 201])
        with pytest.raises(
            ScenarioError, match=r"disturbance\.d1: the explicit values have 1 rows"
        ):
            run_scenario(scenario_from_dict(d), batches=2)


class TestScenarioObject:
    def test_constructor_checks_its_parts(self):
        sc = paper_scenario()
        with pytest.raises(ScenarioError, match="plant must be a Cascade, got SubProcess"):
            dataclasses.replace(sc, plant=sc.plant.outer)
        with pytest.raises(ScenarioError, match="batches must be an integer >= 1"):
            dataclasses.replace(sc, batches=0)
        with pytest.raises(ScenarioError, match="solutions must be distinct keys"):
            dataclasses.replace(sc, solutions=("solution2", "solution2"))
        with pytest.raises(ScenarioError, match="reference: reference must be finite"):
            dataclasses.replace(sc, reference=[0.0, np.nan])
