"""End to end: record batches of the paper's process, identify it, design on the model.

1. Record 20 batches of the true process (42)-(43) with the paper's disturbances (44)-(45):
   4 identification batches with a PRBS valve profile (u switching between 5 and 25, held
   for 5 samples), then 16 closed-loop batches of Solution 2 designed on the paper's
   first-order models (46)-(47). Written to ``recorded.csv`` (columns cycle, sample,
   cavity, hydraulic, valve; ``columns.toml`` maps them).
2. ``cascade-ilc identify recorded.csv --columns columns.toml --scenario ../paper.toml``:
   both stages, orders by BIC, writes ``out/`` (model.toml, identification.json, figures,
   scenario.toml).
3. Analyse Solution 2 designed on the identified model over 50 plants drawn from the
   identified covariance.
4. Run, on the true process and with the same noise, Solution 2 designed on the identified
   model, on the paper's models (46)-(47), and on the true model itself; SAE (50) per batch.
5. Compare the disturbance handlings on the same recorded batches, and over 10 seeds of
   closed-loop data.

Seeded: running it again gives the same numbers. Run from this folder:
``python identify_paper.py`` (about a minute). Figures go to ``../../docs/figures/``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from cascade_ilc import (
    IntegratedController,
    design_cascade,
    paper_scenario,
    run_scenario,
    simulate,
)
from cascade_ilc.cli import main
from cascade_ilc.identification import (
    HANDLINGS,
    BatchData,
    Identification,
    assess_uncertainty,
    identify,
    plausible_plants,
    read_batches,
)
from cascade_ilc.plotting import save_figure
from cascade_ilc.simulation import Disturbances

HERE = Path(__file__).resolve().parent
FIGURES = HERE.parents[1] / "docs" / "figures"
SEED, PRBS, CLOSED, RUN = 0, 4, 16, 30
TRUE = {"y0": [-1.607, 0.6086, 1.239, -0.9282], "y1": [-0.85, 1.0]}


def record(seed: int) -> BatchData:
    """PRBS batches on the true process, then closed-loop batches on the paper's models."""
    sc = paper_scenario()
    rng = np.random.default_rng(seed)
    outer, inner = sc.plant.stages
    t = np.arange(sc.T + 1)
    batches = []
    for _ in range(PRBS):
        u = np.repeat(rng.choice([5.0, 25.0], sc.T // 5 + 1), 5)[: sc.T + 1]
        d1 = 2 * rng.uniform(-1, 1, sc.T + 1)  # (45)
        y1 = lfilter(inner.B, inner.A, u) + lfilter([1], inner.A, d1)
        y0 = lfilter(outer.B, outer.A, y1) + lfilter([1], outer.A, 5 * np.sin(0.05 * t))  # (44)
        batches.append(np.array([y0, y1, u]))
    r = run_scenario(replace(sc, solutions=("solution2",)), batches=CLOSED, seed=seed)
    r = r["solution2"]
    batches += [np.array([r.y[0][k], r.y[1][k], r.u[k]]) for k in range(CLOSED)]
    return BatchData(("y0", "y1", "u"), tuple(batches))


def write_csv(data: BatchData, path: Path) -> None:
    rows = ["cycle,sample,cavity,hydraulic,valve"]
    for k, b in enumerate(data.records):
        rows += [
            f"{k + 1},{t}," + ",".join(repr(float(v)) for v in b[:, t]) for t in range(b.shape[1])
        ]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def sae_runs(models: dict, seed: int) -> dict[str, np.ndarray]:
    sc = paper_scenario()
    w = sc.design
    dist = Disturbances.draw(sc.disturbances, RUN, sc.T, seed)
    out = {}
    for label, model in models.items():
        d = design_cascade(model, w.N, w.M, w.alpha, w.beta, w.gamma)
        out[label] = simulate(IntegratedController(d, sc.reference), sc.plant, dist).sae
    return out


def handling_table(data: BatchData) -> list[str]:
    lines = [
        "| handling | a0,1 (true -1.607) | b0,1 (true 1.239) | a1,1 (true -0.85) | b1,0 (true 1) |",
        "|---|---|---|---|---|",
    ]
    for h in HANDLINGS:
        ident = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance=h)
        o, i = ident.stages
        cell = lambda s, j: f"{s.theta[j]:.4f} ± {s.stderr[j]:.4f}"  # noqa: E731
        lines.append(f"| {h} | {cell(o, 0)} | {cell(o, 2)} | {cell(i, 0)} | {cell(i, 1)} |")
    return lines


def closed_loop_bias(seeds: int = 10) -> list[str]:
    """Mean error in standard errors of the inner stage over closed-loop data (30 batches)."""
    sc = replace(paper_scenario(), solutions=("solution2",))
    z = {h: [] for h in ("none", "difference", "profile")}
    err0 = {h: [] for h in z}
    for seed in range(seeds):
        r = run_scenario(sc, batches=30, seed=seed)["solution2"]
        data = BatchData.from_arrays([r.y[0], r.y[1]], r.u)
        for h in z:
            ident = identify(data, orders=[(2, 2, 1), (1, 1, 0)], disturbance=h)
            o, i = ident.stages
            z[h].append((i.theta - TRUE["y1"]) / i.stderr)
            err0[h].append(abs(o.theta[0] - TRUE["y0"][0]))
    lines = [
        "| handling | outer: mean abs error of a0,1 | inner: mean z of a1,1 | inner: mean z of b1,0 |",
        "|---|---|---|---|",
    ]
    for h in z:
        m = np.mean(z[h], axis=0)
        lines.append(f"| {h} | {np.mean(err0[h]):.2g} | {m[0]:+.2f} | {m[1]:+.2f} |")
    return lines


def sae_figure(sae: dict[str, np.ndarray]):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    for (label, s), style in zip(sae.items(), ("-o", "-s", "--"), strict=True):
        ax.semilogy(np.arange(1, s.size + 1), s, style, ms=3, label=label)
    ax.set_xlabel("batch k")
    ax.set_ylabel("SAE(k), (50)")
    ax.set_title("Solution 2 on the true process (42)-(43), same noise", fontsize="medium")
    ax.legend(fontsize="small")
    return fig


def main_example() -> None:
    import time

    start = time.perf_counter()
    data = record(SEED)
    write_csv(data, HERE / "recorded.csv")
    out = HERE / "out"
    code = main([
        "identify", str(HERE / "recorded.csv"), "--out", str(out),
        "--columns", str(HERE / "columns.toml"), "--scenario", str(HERE.parent / "paper.toml"),
    ])  # fmt: skip
    assert code == 0
    ident = Identification.load(out / "identification.json")
    read = read_batches(HERE / "recorded.csv", columns=_columns())
    sc = paper_scenario()
    w = sc.design
    design = design_cascade(ident.model, w.N, w.M, w.alpha, w.beta, w.gamma)
    plants = plausible_plants(ident, 10, seed=SEED)
    cutoffs = np.pi * np.array([0.05, 0.1, 0.2, 0.4, 0.8])
    rep = assess_uncertainty(design, plants, sc.reference, sc.disturbances, cutoffs=cutoffs)
    print("uncertainty:", rep.to_dict(), f"({time.perf_counter() - start:.0f} s)")

    sae = sae_runs(
        {
            "designed on the identified model": ident.model,
            "designed on the paper's models (46)-(47)": sc.model,
            "designed on the true model (42)-(43)": sc.plant,
        },
        seed=1,
    )
    save_figure(sae_figure(sae), FIGURES / "identification_sae.png")
    for name in ("y0_fit", "y1_residuals"):
        (FIGURES / f"identification_{name}.png").write_bytes((out / f"{name}.png").read_bytes())
    labels = list(sae)
    print("| batch | identified model | paper's models (46)-(47) | true model |")
    print("|---|---|---|---|")
    for k in (1, 2, 3, 5, 10, 15, 20, 25, 30):
        print(f"| {k} | " + " | ".join(f"{sae[lab][k - 1]:.1f}" for lab in labels) + " |")
    print("| mean 10..30 | " + " | ".join(f"{np.mean(sae[lab][9:]):.1f}" for lab in labels) + " |")
    print("\n".join(handling_table(read)))
    print("\n".join(closed_loop_bias()))


def _columns() -> dict[str, str]:
    import tomllib

    return tomllib.loads((HERE / "columns.toml").read_text(encoding="utf-8"))["columns"]


if __name__ == "__main__":
    main_example()
