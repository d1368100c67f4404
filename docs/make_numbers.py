"""The numbers the README and the docs quote, computed from the code.

A quoted number stands in a markdown file between markers::

    Solution 2's SAE falls from <!-- number:paper.s2_sae1 -->15255<!-- /number --> ...

(an HTML comment: invisible once rendered). A marker may hold a whole table: the opening
and closing markers then stand on lines of their own, with blank lines around the table so
that it renders (``_table``). A code block cannot hold a marker: its comments quote no
number. Each group below computes its keys; this script
writes them to ``docs/numbers.json`` and fills every marker of ``README.md`` and
``docs/*.md`` with them::

    python docs/make_numbers.py          # compute every group, write numbers.json, fill markers
    python docs/make_numbers.py --check  # compute every group, exit 1 if a number is stale
    python docs/make_numbers.py --only supervisor   # one group; the others as stored

``tests/test_docs_numbers.py`` checks that every marker holds the value of ``numbers.json``
and recomputes the fast groups; the slow ones (a constrained three-stage campaign, the
reactor's runs, 10^4-batch runs of the examples, the supervisor's runs, the identification
example, the learning filter's placements and choice, the long-run verdicts of the tests'
cases, the analyses at ``T = 60 .. 1000``: about 20 minutes on a loaded 2-core machine, 11
of them the ``T = 1000`` analysis, ``long_batch``) are checked by ``--check``
(``make numbers``). A figure no code here can recompute (a simulation of 10^5 batches, a
40-digit eigenvalue, a behaviour the code no longer has) stays unmarked and says where and
when it was measured. The scenarios are the shipped ones
(``paper_scenario()``, ``examples/*.toml``) with their own seeds. Every closed loop run
here goes through ``_simulate`` (``run_scenario`` and ``run_campaign`` apart).

Timings are not here: they depend on the machine and its load. A document quoting one says
which benchmark measured it (``bench/*.py``, ``make bench``, whose output is ``out/bench.json``)
and on what machine.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
JSON = ROOT / "docs" / "numbers.json"
MARKER = re.compile(r"<!-- number:([\w.-]+) -->(.*?)<!-- /number -->", re.DOTALL)
_SUPER = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")

#: name -> (fast, function returning {key: quoted text}); keys are "<group>.<name>".
GROUPS: dict[str, tuple[bool, Callable[[], dict[str, str]]]] = {}


def group(name: str, *, fast: bool) -> Callable:
    """Register a function computing the numbers of one group."""

    def register(f: Callable[[], dict[str, str]]) -> Callable[[], dict[str, str]]:
        GROUPS[name] = (fast, lambda: {f"{name}.{k}": v for k, v in f().items()})
        return f

    return register


def sci(x: float, digits: int = 1) -> str:
    """``x`` as ``m·10ᵉ`` with ``digits`` significant digits (``3·10¹⁷``, ``1.44·10⁴``)."""
    e = math.floor(math.log10(abs(x)))
    m = round(x / 10**e, digits - 1)
    if abs(m) >= 10:
        m, e = m / 10, e + 1
    mant = f"{m:.{digits - 1}f}" if digits > 1 else f"{m:.0f}"
    return f"{mant}·10{str(e).translate(_SUPER)}"


def near(x: float, step: float) -> str:
    """``x`` rounded to a multiple of ``step`` ("about 3400")."""
    return f"{round(x / step) * step:.0f}"


# -- running closed loops --------------------------------------------------------------------


def _simulate(design, scenario, batches: int, seeds, *, supervisor=None, keep=None):
    """The one place that runs closed loops here (SAE kept), on the scenario's plant.

    ``seeds`` an int: one run (with a ``supervisor``, which acts between batches; ``keep``
    "all" keeps every batch); a tuple: an ensemble of those noise seeds. The compiled engine
    runs both.
    """
    from cascade_ilc import (
        BaselineController,
        CascadeDesign,
        IntegratedController,
        simulate,
        simulate_ensemble,
    )
    from cascade_ilc.engine import DisturbanceDraw

    if isinstance(design, CascadeDesign):
        ctrl = IntegratedController(design, scenario.reference)
    else:
        ctrl = BaselineController(design, scenario.reference, stages=len(scenario.plant.stages))
    if isinstance(seeds, tuple):
        draw = DisturbanceDraw(scenario.disturbances, batches=batches, seeds=seeds)
        return simulate_ensemble(ctrl, scenario.plant, draw, keep="sae")
    draw = DisturbanceDraw(scenario.disturbances, batches=batches, seeds=(seeds,))
    keep = keep or ("all" if supervisor is not None else "sae")
    return simulate(ctrl, scenario.plant, draw, keep=keep, supervisor=supervisor)


def _example(name: str):
    """``examples/<name>.toml``."""
    from cascade_ilc.scenarios import load_scenario

    return load_scenario(ROOT / "examples" / f"{name}.toml")


# -- the groups ---------------------------------------------------------------------------


@group("paper", fast=True)
def _paper() -> dict[str, str]:
    # README, "The paper's study": 20 batches of both solutions, seed 0 (the step-by-step path)
    from cascade_ilc.scenarios import paper_scenario, run_scenario

    r = run_scenario(paper_scenario(), engine="python")
    s1, s2 = r["solution1"].sae, r["solution2"].sae
    floor = s2[5:]  # after batch 5: the noise floor, to the nearest hundred
    return {
        "s1_sae1": sci(s1[0]),
        "s1_sae1_2": sci(s1[0], 2),
        "s2_sae1": f"{s2[0]:.0f}",
        "s2_sae5": f"{s2[4]:.0f}",
        "s2_floor": f"{near(floor.min(), 100)}-{near(floor.max(), 100)}",
    }


@group("paper_analysis", fast=True)
def _paper_analysis() -> dict[str, str]:
    # README, "Will it converge?" and docs/analysis.md: poles, learning-gain bands, and the
    # noise-free SAE over 300 batches that the analysis predicts (exact for a linear plant)
    from cascade_ilc import analyze_scenario, design_cascade, paper_scenario, time_direction

    sc = paper_scenario()
    a1 = analyze_scenario(sc, "solution1", batches=20, transient=False)
    # an exact model unstable in time: Solution 2, N = 2, M = 1, beta = 0, gamma = 10
    exact = time_direction(design_cascade(sc.model, 2, 1, 1.0, 0.0, 10.0), sc.model)
    a2 = analyze_scenario(sc, "solution2", batches=300, transient=False)
    p = a2.batch.predicted_sae
    best = int(p.argmin())
    out = {
        "s1_pole": f"{a1.time.radius:.3f}",
        "s1_pole4": f"{a1.time.radius:.4f}",
        "s1_pole_power": sci(a1.time.radius**sc.T),
        "s1_sae1_noise_free": sci(a1.batch.predicted_sae[0], 2),
        "exact_unstable_pole": f"{exact.radius:.3f}",
        "s2_pole": f"{a2.time.radius:.4f}",
        "s2_radius": f"{a2.batch.spectral_radius:.5f} ± {a2.batch.spectral_radius_error:.2g}",
        "s2_bands": " and ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in a2.frequency.growing),
        "s2_best": near(p[best], 10),
        "s2_best_batch": f"{best + 1}",
        "s2_sae100": f"{p[99]:.0f}",
        "s2_sae300": f"{p[299]:.0f}",
        "s2_sae1_noise_free": f"{p[0]:.0f}",
        "s2_best1": f"{p[best]:.1f}",
        "s2_sae200": f"{p[199]:.0f}",
        "s2_gain_peak": f"{a2.frequency.peak:.4f}",
        "s2_gain_peak_w": f"{a2.frequency.peak_frequency:.2f}",
        "s2_wave_period": f"{2 * math.pi / a2.frequency.peak_frequency:.1f}",
    }
    return out


@group("three_stage", fast=False)
def _three_stage() -> dict[str, str]:
    # README, "Chains of more than two stages": examples/three_stage.toml with its seed
    from cascade_ilc import analyze_scenario
    from cascade_ilc.scenarios import run_scenario

    sc = _example("three_stage")
    r = run_scenario(sc)
    s1 = r["solution1"].sae
    out = {
        "s2_settled": near(r["solution2"].sae[2:].mean(), 50),
        "two_stage_settled": near(r["solution2-two-stage"].sae[2:].mean(), 50),
        "s1_low": sci(s1.min(), 3),
        "s1_high": sci(s1.max(), 3),
        "batches": f"{len(s1)}",
        "s1_pole": f"{analyze_scenario(sc, 'solution1', transient=False).time.radius:.3f}",
    }
    for key, solution in (("s2", "solution2"), ("two_stage", "solution2-two-stage")):
        v = analyze_scenario(sc, solution, batches=sc.batches).verdict
        out |= {
            f"{key}_growth": f"{v.growth_rate:.3f}",
            f"{key}_limit": f"{v.sae_limit:.0f}",
            f"{key}_within": f"{v.horizon_batch}",
        }
    return out


@group("reactor", fast=False)
def _reactor() -> dict[str, str]:
    # README, "Your own process": examples/reactor.toml with seed 1
    from cascade_ilc import analyze_scenario
    from cascade_ilc.scenarios import run_scenario

    sc = _example("reactor")
    r = run_scenario(sc, batches=max(sc.batches, 5), seed=1)
    s1, s2 = r["solution1"].sae, r["solution2"].sae
    growth = {s: analyze_scenario(sc, s).verdict.growth_rate for s in ("solution1", "solution2")}
    return {
        "s2_sae1": f"{s2[0]:.0f}",
        "s2_sae5": near(s2[4], 5),
        "s1_low": near(s1.min(), 10),
        "s1_high": near(s1.max(), 10),
        "s2_growth": f"{growth['solution2']:.4f}",
        "s1_growth": f"{growth['solution1']:.5f}",
    }


@group("long_run", fast=False)
def _long_run() -> dict[str, str]:
    # README, "Your own process" and "Learning left running", docs/supervisor.md, analysis.md:
    # 10^4 batches of the shipped examples (2·10^4 of the paper's) with the noise and seed of
    # their files (the compiled engine)
    from dataclasses import replace

    from cascade_ilc import SignalSpec
    from cascade_ilc.scenarios import make_design

    sae = {}
    for name, batches in (("paper", 20_000), ("reactor", 10_000)):
        sc = _example(name)
        for solution in ("solution1", "solution2"):
            res = _simulate(make_design(sc, solution), sc, batches, sc.seed)
            sae[name, solution] = np.asarray(res.sae)
    paper, r2 = sae["paper", "solution2"], sae["reactor", "solution2"]
    after_best = paper.size - int(paper.argmin()) - 1  # batches from the best to the last
    # docs/store.md: the paper's Solution 2 with no disturbance at all (deterministic)
    sc = _example("paper")
    still = replace(sc, disturbances=tuple(SignalSpec() for _ in sc.disturbances))
    free = np.asarray(_simulate(make_design(still, "solution2"), still, 800, 0).sae)
    best = int(free.argmin())
    return {
        "free_best": f"{free.min():.1f}",
        "free_best_batch": f"{best + 1}",
        "free_doubled": f"{best + int(np.argmax(free[best:] > 2 * free[best])) + 1}",
        "free_sae50": f"{free[49]:.0f}",
        "free_sae200": sci(free[199], 2),
        "free_sae400": sci(free[399], 2),
        "free_sae800": sci(free[799], 2),
        "paper_s2_best": f"{np.nanmin(paper):.0f}",
        "paper_s2_best_batch": f"{int(np.nanargmin(paper)) + 1}",
        "paper_s2_sae1000": sci(paper[999], 2),
        "paper_s2_sae10000": sci(paper[9999], 2),
        "paper_s2_sae20000": sci(paper[19999], 2),
        "paper_s2_rate": f"{(paper[-1] / paper.min()) ** (1 / after_best):.3f}",
        "reactor_s2_sae1000": f"{r2[999]:.0f}",
        "reactor_s2_sae3000": near(r2[2999], 10),
        "reactor_s2_sae10000": sci(r2[-1], 2),
        "reactor_s1_sae10000": near(sae["reactor", "solution1"][-1], 100),
    }


def _trend(sae: np.ndarray, window: int) -> np.ndarray:
    """The supervisor's trend: the median SAE of the last ``window`` batches at every batch."""
    return np.array([np.median(sae[max(0, j - window + 1) : j + 1]) for j in range(sae.size)])


class _Still:
    """A controller stand-in for judging a recorded SAE alone (drift not watched)."""

    class memory:
        u = np.zeros(1)

    def state(self):
        return None


@group("supervisor", fast=False)
def _supervisor() -> dict[str, str]:
    # README, "Learning left running", and docs/supervisor.md: the paper's unfiltered
    # Solution 2 with its noise (seed 1) under the default settings, step by step (the
    # freeze comes near batch 160: 300 batches suffice); then false alarms: the design with a
    # learning filter at 1.47 rad/sample, 20 seeds x 10^4 noisy batches, judged by a supervisor
    from dataclasses import replace

    from cascade_ilc.learning_filter import LearningFilter
    from cascade_ilc.scenarios import make_design, paper_scenario
    from cascade_ilc.supervisor import Supervisor, SupervisorSettings

    sc, settings = paper_scenario(), SupervisorSettings()
    res = _simulate(make_design(sc, "solution2"), sc, 300, 1, supervisor=Supervisor(settings))
    first = {a.kind: a for a in reversed(res.supervisor_actions)}
    freeze = first["freeze"].detail
    filtered = replace(make_design(sc, "solution2"), learning_filter=LearningFilter(1.47, 2))
    free = np.asarray(_simulate(make_design(sc, "solution2"), sc, 10_000, 1).sae)
    actions, worst = 0, 0.0
    for sae in np.asarray(_simulate(filtered, sc, 10_000, tuple(range(100, 120))).sae):
        sup = Supervisor(settings)
        actions += sum(sup.after_batch(_Still(), k, v) is not None for k, v in enumerate(sae, 1))
        trend = _trend(sae, settings.window)[settings.window :]
        worst = max(worst, float(trend.max() / trend.min()))
    return {
        "warn_at": f"{first['warn'].k}",
        "frozen_at": f"{first['freeze'].k}",
        "ratio": f"{freeze['trend'] / freeze['best']:.1f}",
        "ratio2": f"{freeze['trend'] / freeze['best']:.2f}",
        "best_trend": f"{freeze['best']:.1f}",
        "best_trend_near": near(freeze["best"], 10),
        "best_batch": f"{freeze['best_batch']}",
        "false_alarm_actions": "no action" if actions == 0 else f"{actions} actions",
        "false_alarm_worst": f"{worst:.2f}",
        "unsupervised_sae10000": sci(free[-1], 2),
    }


@group("paper_law", fast=True)
def _paper_law() -> dict[str, str]:
    # docs/analysis.md, sections 3 and 6: the blind spots of the paper's horizon (roots of the
    # first row of E, as a polynomial in q^-1), what they leave of the noise-free error at
    # batch 40 (the repeatable disturbances, noise removed), and the outer stage's poles (also
    # docs/identification.md)
    from dataclasses import replace

    from cascade_ilc.scenarios import make_design, paper_scenario

    sc = paper_scenario()
    design = make_design(sc, "solution2")
    roots = np.abs(np.roots(np.trim_zeros(design.law.error[0][::-1], "f")))
    moduli = sorted({round(float(r), 3) for r in roots if r > 1e-12})
    twice = [m for m in moduli if np.sum(np.isclose(roots, m, atol=5e-4)) > 1]
    still = replace(sc, disturbances=tuple(replace(d, noise=0.0) for d in sc.disturbances))
    res = _simulate(design, still, 40, 0, keep="all")
    e = res.reference - np.asarray(res.y)[0, -1]  # e(0) is uncontrollable, outside the SAE
    a = sc.plant.stages[0].A  # A(1) = 0 puts a pole at 1: a_1 moved by A(1) / |a_1|
    return {
        "e0_roots": " and ".join(f"{m:.3f}" + (" (twice)" if m in twice else "") for m in moduli),
        "head_of_sae40": f"{np.abs(e[1:6]).sum():.0f}",
        "sae40": f"{np.asarray(res.sae)[-1]:.0f}",
        "outer_pole": f"{np.abs(np.roots(a)).max():.4f}",
        "outer_poles": " and ".join(f"{p:.3f}" for p in sorted(np.abs(np.roots(a)))[::-1]),
        "outer_pole_margin": f"{100 * a.sum() / abs(a[1]):.1f} %",
    }


@group("store", fast=True)
def _store() -> dict[str, str]:
    # docs/store.md: the campaign's own noise (drawn per batch) against run's (one stream),
    # batch 1 of the paper's Solution 2 with seed 0; the error bins of a batch of 300 samples
    import tempfile

    from cascade_ilc import LearningStore
    from cascade_ilc.campaign import run_campaign
    from cascade_ilc.scenarios import paper_scenario, run_scenario
    from cascade_ilc.store import error_bins

    sc = paper_scenario()
    with tempfile.TemporaryDirectory() as tmp:
        run_campaign(sc, Path(tmp) / "learn.db", 1, seed=0, solutions=["solution2"])
        with LearningStore(Path(tmp) / "learn.db", readonly=True) as store:
            campaign = float(store.history("solution2").sae[0])
    run = run_scenario(sc, batches=1, seed=0, engine="python")["solution2"].sae[0]
    width = np.diff(error_bins(300))
    return {
        "campaign_sae1": f"{campaign:.2f}",
        "run_sae1": f"{run:.2f}",
        "bins_of_2": f"{np.sum(width == 2)}",
        "bins_of_3": f"{np.sum(width == 3)}",
    }


def _identify_example():
    """``examples/identify/identify_paper.py`` as a module (its recording, tables and runs)."""
    import importlib.util

    path = ROOT / "examples" / "identify" / "identify_paper.py"
    spec = importlib.util.spec_from_file_location("identify_paper", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _table(lines: list[str]) -> str:
    """A markdown table as a marker's value: blank lines around it, so that it renders."""
    return "\n\n" + "\n".join(lines) + "\n\n"


def _rounding(row: str) -> str:
    """``row`` with every number below 1e-12 written ``< 1e-12`` (rounding differs by machine)."""
    tiny = re.compile(r"(?<![\w.])[+-]?\d(?:\.\d+)?e-(?:1[3-9]|[2-9]\d|\d{3})(?![\w.])")
    return tiny.sub("< 1e-12", row)


def _identified(example):
    """The example's recorded batches and the model identified from them (its step 2)."""
    from cascade_ilc.identification import identify, read_batches

    read = read_batches(example.HERE / "recorded.csv", columns=example._columns())
    return read, identify(read, orders=[(2, 2, 1), (1, 1, 0)])  # the orders BIC picks


def _relative_error(ident, true: dict[str, list[float]]) -> list[float]:
    """Every identified parameter's relative error against the true process's (``theta``)."""
    pairs = zip(ident.stages, true.values(), strict=True)
    return [abs(e / t - 1) for stage, ts in pairs for e, t in zip(stage.theta, ts, strict=True)]


@group("identification", fast=False)
def _identification() -> dict[str, str]:
    # docs/identification.md: the tables of examples/identify/identify_paper.py, from the
    # recorded batches it wrote (examples/identify/recorded.csv) and its seeds
    from cascade_ilc.scenarios import paper_scenario

    ex, sc = _identify_example(), paper_scenario()
    read, ident = _identified(ex)
    models = {"identified": ident.model, "paper": sc.model, "true": sc.plant}
    sae = ex.sae_runs(models, seed=1)
    ide, paper, true = (np.asarray(sae[key]) for key in models)
    rows = ["| batch | identified model | paper's models (46)-(47) | true model |"]
    rows.append("|---|---|---|---|")
    for k in (1, 2, 3, 5, 10, 15, 20, 25, 30):
        rows.append(f"| {k} | " + " | ".join(f"{s[k - 1]:.1f}" for s in sae.values()) + " |")
    rows.append("| mean 10..30 | " + " | ".join(f"{s[9:].mean():.1f}" for s in sae.values()) + " |")
    return {
        "closed_loop_bias": _table([_rounding(line) for line in ex.closed_loop_bias()]),
        "handlings": _table(ex.handling_table(read)),
        "sae": _table(rows),
        # the prose under the SAE table: identified against true, batch for batch; the
        # paper's models against the true one over batches 1-3 and from batch 10 on
        "sae_identified": f"{100 * np.max(np.abs(ide / true - 1)):.1f} %",
        "params_identified": f"{100 * max(_relative_error(ident, ex.TRUE)):.1f} %",
        "sae_paper_first3": f"{paper[:3].sum() / true[:3].sum():.1f}",
        "sae_paper_from10": f"{100 * (paper[9:].mean() / true[9:].mean() - 1):.0f} %",
        "a1": f"{ident.stages[1].theta[0]:.4f} ± {ident.stages[1].stderr[0]:.4f}",
        "b1": f"{ident.stages[1].theta[1]:.4f} ± {ident.stages[1].stderr[1]:.4f}",
    }


@group("uncertainty", fast=False)
def _uncertainty() -> dict[str, str]:
    # docs/identification.md, step 3 of the example: Solution 2 designed on the identified
    # model over it and 10 plants drawn from its covariance (seed 0), and choose_filter's fix
    from cascade_ilc import design_cascade
    from cascade_ilc.identification import assess_uncertainty, plausible_plants
    from cascade_ilc.scenarios import paper_scenario

    ex, sc = _identify_example(), paper_scenario()
    ident, w = _identified(ex)[1], sc.design
    design = design_cascade(ident.model, w.N, w.M, w.alpha, w.beta, w.gamma)
    plants = plausible_plants(ident, 10, seed=ex.SEED)
    cutoffs = np.pi * np.array([0.05, 0.1, 0.2, 0.4, 0.8])  # the example's
    rep = assess_uncertainty(design, plants, sc.reference, sc.disturbances, cutoffs=cutoffs)
    return {
        "draws": f"{rep.plants - 1}",
        "rejected": "none" if rep.rejected == 0 else f"{rep.rejected}",
        "share": f"{100 * rep.share:.0f} %",
        "worst": f"{rep.worst_plant}",
        "worst_radius": f"{rep.worst_spectral_radius:.5f}",
        "cutoff": f"{rep.learning_filter.cutoff:.2f}" if rep.learning_filter else "none",
        "order": f"{rep.learning_filter.order}" if rep.learning_filter else "none",
        "filtered_share": f"{100 * rep.filtered_share:.0f} %",
    }


def _placement_row(design, scenario, cutoff: float, on: str) -> tuple[str, object]:
    """analysis.md's table row for the learning filter at ``cutoff`` on ``on``, and the verdict."""
    from dataclasses import replace

    from cascade_ilc import analyze
    from cascade_ilc.learning_filter import LearningFilter

    d = np.stack([spec.repeatable(scenario.T) for spec in scenario.disturbances])
    filtered = replace(design, learning_filter=LearningFilter(cutoff, 2))
    a = analyze(filtered, scenario.plant, scenario.reference, d, batches=100, filter_on=on)
    v, worst = a.verdict, a.batch.transient_growth
    radius = f"{v.spectral_radius:.{6 if abs(v.spectral_radius - 1) < 1e-4 else 5}f}"
    worst_text = f"{worst:.2f}" if worst < 1000 else f"{worst:.1e}".replace("e+", "e")
    limit = "" if v.sae_limit is None else f"{v.sae_limit:.1f}"
    cells = [f"{cutoff}", on, v.kind, radius, f"{v.learning_gain_peak:.4f}", worst_text, limit]
    return "| " + " | ".join(cells) + " |", v


@group("filter", fast=False)
def _filter() -> dict[str, str]:
    # docs/analysis.md, section 5: where the learning filter is applied (the analysis of the
    # paper's scenario, noise-free, 100 batches), and 1000 noisy batches (seed 0) with it
    from dataclasses import replace

    from cascade_ilc.learning_filter import LearningFilter
    from cascade_ilc.scenarios import make_design, paper_scenario

    sc = paper_scenario()
    design = make_design(sc, "solution2")
    rows = [
        "| cut-off | filter on | verdict | spectral radius | peak `|G|` "
        "| `max_k ||Φ^k||` (100 batches) | SAE limit |",
        "|---|---|---|---|---|---|---|",
    ]
    vs = {}
    for cutoff, places in (
        (0.3, ("record", "input", "outputs", "error")),
        (1.0, ("record", "input", "outputs")),
        (1.5, ("record", "input")),
    ):
        for on in places:
            row, vs[cutoff, on] = _placement_row(design, sc, cutoff, on)
            rows.append(row)
    last = {}
    for cutoff in (1.47, 1.0):
        filtered = replace(design, learning_filter=LearningFilter(cutoff, 2))
        last[cutoff] = np.asarray(_simulate(filtered, sc, 1000, sc.seed).sae)[-100:].mean()
    # the prose under the table: growth per batch, spectral radius - 1, in per cent
    outputs = [100 * (v.spectral_radius - 1) for (_, on), v in vs.items() if on == "outputs"]
    return {
        "placement": _table(rows),
        "error_0.3": vs[0.3, "error"].kind,
        "outputs_growth": f"{min(outputs):.0f}-{max(outputs):.0f} %",
        "input_growth_0.3": f"{100 * (vs[0.3, 'input'].spectral_radius - 1):.0f} %",
        "noisy_1.47": near(last[1.47], 10),
        "noisy_1.0": near(last[1.0], 10),
    }


def _tests(name: str):
    """``tests/<name>.py`` as a module: the cases the tests define, reused here."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _half(v) -> float:
    """Half the width of a verdict's bounds on its growth rate."""
    return 0.5 * (v.growth_rate_high - v.growth_rate_low)


def _rate(v) -> tuple[str, str]:
    """A verdict's growth rate to the digit its bounds resolve, and their half-width."""
    half = _half(v)
    digits = max(4, 1 - math.floor(math.log10(half)))
    return f"{v.growth_rate:.{digits}f}", f"{half:.1e}".replace("e-0", "e-")


#: docs/analysis.md's label of each case of tests/test_long_run.py (and of bench_verdicts')
_LONG_CASES = {
    "rate 1+5e-5": "paper plant exact, N = M = 3, T = 40, γ = 74.32",
    "exact N=M=3 T=40": "same, γ = 100",
    "exact N=M=3 T=60": "same, T = 60 (the issue's kind of edge)",
    "paper T=40": "paper model, T = 40",
    "three stages": "three stages, mismatched",
    "baseline exact": "Solution 1, exact model",
    "paper T=40 filter": "paper model + filter 1.47, T = 40",
    "three stages filter": "three stages + filter 1.0",
    "exact N=10 T=40": "paper plant exact, N = 10, T = 40",
    "exact N=6 T=30": "paper plant exact, N = 6, T = 30",
    "three stages exact": "three stages exact, T = 20",
    "rate 1-5e-5": "paper plant exact, N = M = 3, T = 40, γ = 52.84",
}


@group("long_verdicts", fast=False)
def _long_verdicts() -> dict[str, str]:
    # docs/analysis.md, "Measured long runs": the verdicts of tests/test_long_run.py's cases
    # and bench_verdicts' gamma = 52.84 one, from the batch map alone (window-independent:
    # bench/bench_verdicts.py runs the same analysis, batches=50, beside its simulations)
    from cascade_ilc import analyze

    t = _tests("test_long_run")
    cases = {**t.CASES, "rate 1-5e-5": (*t.paper_exact(40, 3, 3, 52.8446), 0)}
    rows = ["| case | verdict | growth rate | ± | horizon | best SAE |", "|---" * 6 + "|"]
    for name, label in _LONG_CASES.items():
        design, plant, ref, _ = cases[name]
        v = analyze(design, plant, ref, batches=50).verdict
        if v.kind == "converges" and v.worst_transient > 10:  # a transient far beyond any window
            peak = f"{v.worst_transient:.3g}".replace("e+0", "e")
            label += f" (max ‖Φ^k‖ {peak} at batch {v.worst_transient_batch})"
        kind = "diverges" if v.kind.startswith("diverges") else v.kind
        best = "(limit 0)" if v.sae_limit == 0 else f"{v.best_sae:.4g}"
        cells = [label, kind, *_rate(v), f"{v.horizon_batch}", best]
        rows.append("| " + " | ".join(cells) + " |")
    return {"table": _table(rows)}


@group("far_from_normal", fast=False)
def _far_from_normal() -> dict[str, str]:
    # docs/analysis.md, "Eigenvalues alone do not predict transients": tests/test_analysis.py's
    # delay-1 model of a delay-2 plant (T = 24, its repeatable disturbances), analysed over
    # 200 batches and run noise-free for 600
    from types import SimpleNamespace

    from cascade_ilc import SignalSpec, analyze, design_cascade

    t = _tests("test_analysis")
    design, ref = design_cascade(t.ONE_MODEL, 3, 2, 1.0, 0.1, 0.1), t.step_reference(24)
    a = analyze(design, t.TWO_PLANT, ref, t.repeatable(2, 24), batches=200)
    v = a.verdict
    # the same disturbances as SignalSpecs: 0.3 sin(0.2 t) outside, 0.1 inside
    specs = (SignalSpec(sinusoids=((0.3, 0.2, 0.0),)), SignalSpec(offset=0.1))
    sc = SimpleNamespace(reference=ref, plant=t.TWO_PLANT, disturbances=specs)
    sae = np.asarray(_simulate(design, sc, 600, 0).sae)
    return {
        "radius": f"{v.spectral_radius:.4f}",
        "limit": f"{v.sae_limit:.1f}",
        "peak": f"{a.batch.transient_growth:.1e}".replace("e+0", "e"),
        "peak_reason": f"{a.batch.transient_growth:.3e}",
        "peak_batch": f"{a.batch.peak_batch}",
        "sae1": f"{sae[0]:.0f}",
        "sae100": f"{sae[99]:.1e}".replace("e+0", "e"),
        "sae200": f"{sae[199]:.0f}",
        "sae600": f"{sae[599]:.1f}",
        "drift": f"{v.input_drift:.0f}",
    }


def _paper_at(T: int, design=None, *, batches: int = 300, transient: bool = True):
    """The analysis of the paper's Solution 2 over a batch of ``T`` (step at ``T/2``, (44))."""
    from cascade_ilc import analyze
    from cascade_ilc.scenarios import make_design, paper_scenario

    sc = paper_scenario()
    t = np.arange(T + 1)
    ref = np.where(t < (T + 1) // 2, 200.0, 300.0) if T != sc.T else sc.reference
    d = np.stack([5.0 * np.sin(0.05 * t), np.zeros(T + 1)])
    design = make_design(sc, "solution2") if design is None else design
    return analyze(design, sc.plant, ref, d, batches=batches, transient=transient)


def _radius(a, digits: int) -> str:
    """The spectral radius of an analysis with ``digits`` decimals, ± its error."""
    error = f"{a.verdict.spectral_radius_error:.0e}".replace("e-0", "e-")
    return f"{a.verdict.spectral_radius:.{digits}f} ± {error}"


@group("paper_batches", fast=False)
def _paper_batches() -> dict[str, str]:
    # docs/analysis.md, sections 3 and 4: the paper's Solution 2 over batches of T = 60, 100
    # and 200 samples (norms over 300 batches), and on its own exact model (N = 5 and 10)
    from cascade_ilc.scenarios import paper_scenario

    T, exact = paper_scenario().T, _tests("test_long_run").paper_exact  # the plant as model
    a200 = _paper_at(T)
    ax = _paper_at(T, exact(T, 5, 2, 100.0)[0])
    a10 = _paper_at(T, exact(T, 10, 2, 100.0)[0], transient=False)
    v200, vx, v10 = a200.verdict, ax.verdict, a10.verdict
    return {
        "t60_radius": _radius(_paper_at(60, transient=False), 7),
        "t100_radius": _radius(_paper_at(100, transient=False), 5),
        "norm_growth": f"{v200.norm_growth:.4f}",
        "norm300": f"{a200.batch.norms[-1]:.0f}",
        "growth": f"{v200.growth_rate:.4f} ± {_half(v200):.1g}",
        "exact_peak": f"{ax.frequency.peak:.3f}",
        "exact_peak_w": f"{ax.frequency.peak_frequency:.2f}",
        "exact_norm_growth": f"{vx.norm_growth:.4f}",
        "exact_growth": f"{vx.growth_rate:.4f}",
        "exact_kind": vx.kind,
        "exact10_rate": f"{v10.growth_rate:.5f} ± {_half(v10):.0e}".replace("e-0", "e-"),
        "exact10_kind": v10.kind,
    }


@group("long_batch", fast=False)
def _long_batch() -> dict[str, str]:
    # docs/analysis.md, section 4: the paper's Solution 2 over a batch of T = 1000 (norms
    # over 300 batches): the eigenvalues cannot decide, the norms and the long run do
    a = _paper_at(1000)
    return {
        "t1000_radius": _radius(a, 3),
        "t1000_norm_growth": f"{a.verdict.norm_growth:.4f}",
        "t1000_growth": f"{a.verdict.growth_rate:.4f}",
    }


@group("choose_filter", fast=False)
def _choose_filter() -> dict[str, str]:
    # docs/analysis.md, section 5: choose_filter over the paper's plant and 8 draws within
    # ±0.2 % (uncertainty_set(plant, 0.002, samples=8), seed 0), its default grid
    from cascade_ilc import verdict
    from cascade_ilc.analysis import choose_filter, uncertainty_set
    from cascade_ilc.scenarios import make_design, paper_scenario

    sc = paper_scenario()
    d = np.stack([spec.repeatable(sc.T) for spec in sc.disturbances])
    plants = list(uncertainty_set(sc.plant, 0.002, samples=8))
    choice = choose_filter(make_design(sc, "solution2"), plants, sc.reference, d)
    vs = [verdict(choice.design, p, sc.reference, d, batches=2) for p in plants]
    return {
        "cutoff": f"{choice.learning_filter.cutoff:.2f}",
        "worst_radius": f"{max(v.spectral_radius for v in vs):.2f}",
        "nominal_limit": f"{vs[0].sae_limit:.1f}",
    }


@group("hold_edge", fast=False)
def _hold_edge() -> dict[str, str]:
    # docs/analysis.md, section 5, "The ends of the batch": the filter on the record, the
    # nominal plant, cut-offs 1.0-2.0 rad/sample in steps of 0.05 (choose_filter, margin 0)
    from cascade_ilc.analysis import choose_filter
    from cascade_ilc.scenarios import make_design, paper_scenario

    sc = paper_scenario()
    d = np.stack([spec.repeatable(sc.T) for spec in sc.disturbances])
    grid = np.round(np.arange(1.0, 2.0001, 0.05), 2)
    choice = choose_filter(make_design(sc, "solution2"), [sc.plant], sc.reference, d,
                           cutoffs=grid, margin=0.0)  # fmt: skip
    finite = np.isfinite(choice.sae_limit)
    best = int(np.argmin(choice.sae_limit))
    return {
        "edge": f"{grid[finite].max():.2f}",
        "best_limit": f"{choice.sae_limit[best]:.0f}",
        "best_cutoff": f"{grid[best]:.2f}",
    }


# -- computing, filling, checking -----------------------------------------------------------


def compute(*, fast_only: bool = False, only: list[str] | None = None) -> dict[str, str]:
    """Every key of every group (or of the fast groups, or of the groups named in ``only``)."""
    numbers: dict[str, str] = {}
    for name, (fast, f) in GROUPS.items():
        if (only is None and (fast or not fast_only)) or (only is not None and name in only):
            numbers |= f()
    return numbers


def documents() -> list[Path]:
    """The markdown files that may quote numbers."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def fill(text: str, numbers: dict[str, str]) -> str:
    """``text`` with every marker holding its number; KeyError for an unknown key."""
    return MARKER.sub(lambda m: f"<!-- number:{m[1]} -->{numbers[m[1]]}<!-- /number -->", text)


def quoted() -> dict[str, set[str]]:
    """Key -> the values the documents quote for it now."""
    found: dict[str, set[str]] = {}
    for path in documents():
        for m in MARKER.finditer(path.read_text(encoding="utf-8")):
            found.setdefault(m[1], set()).add(m[2])
    return found


def stale(numbers: dict[str, str], stored: dict[str, str]) -> dict[str, tuple]:
    """Key -> (stored, computed) for every key of ``numbers`` whose stored value differs."""
    return {k: (stored.get(k), v) for k, v in numbers.items() if stored.get(k) != v}


def write(numbers: dict[str, str]) -> None:
    """Fill every marker of the documents and write ``numbers.json``; none if a key is unknown."""
    texts = {path: path.read_text(encoding="utf-8") for path in documents()}
    filled = {path: fill(text, numbers) for path, text in texts.items()}  # KeyError first
    JSON.write_text(json.dumps(numbers, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    for path, text in filled.items():
        if text != texts[path]:
            path.write_text(text, encoding="utf-8")
            print(f"filled {path.relative_to(ROOT)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Compute the numbers; write and fill them, or (``--check``) compare."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, write nothing")
    parser.add_argument(
        "--only", nargs="+", choices=sorted(GROUPS), help="these groups only (the rest as stored)"
    )
    args = parser.parse_args(argv)
    stored = json.loads(JSON.read_text(encoding="utf-8")) if JSON.exists() else {}
    numbers = compute(only=args.only)
    if args.check:
        bad = stale(numbers, stored)
        if args.only is None:
            bad |= {k: (v, None) for k, v in stored.items() if k not in numbers}
        for k, (old, new) in sorted(bad.items()):
            print(f"{k}: numbers.json has {old!r}, the code gives {new!r}", file=sys.stderr)
        return 1 if bad else 0
    if args.only is not None:
        groups = tuple(f"{name}." for name in args.only)
        numbers = {k: v for k, v in stored.items() if not k.startswith(groups)} | numbers
        order = list(GROUPS)  # numbers.json in the groups' order, as a full run writes it
        numbers = dict(sorted(numbers.items(), key=lambda kv: order.index(kv[0].split(".")[0])))
    write(numbers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
