"""Draw the figures of docs/analysis.md: ``python docs/make_analysis_figures.py``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from cascade_ilc.analysis import FILTER_PLACEMENTS, analyze, analyze_scenario, learning_gain
from cascade_ilc.learning_filter import LearningFilter
from cascade_ilc.plotting import plot_learning_gain, plot_poles, plot_sae_prediction, save_figure
from cascade_ilc.scenarios import make_controller, make_design, paper_scenario
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate

OUT = Path(__file__).resolve().parent / "figures"
DPI = 100


def main() -> None:
    """Write every figure to docs/figures/."""
    sc = paper_scenario()
    d = np.stack([spec.repeatable(sc.T) for spec in sc.disturbances])
    K = 300
    a1 = analyze_scenario(sc, "solution1", batches=K)
    a2 = analyze_scenario(sc, "solution2", batches=K)
    run = simulate(
        make_controller(sc, "solution2"),
        CascadePlant(sc.plant),
        Disturbances(list(d), batches=K),
        label="simulate(), no noise",
    )
    save_figure(plot_sae_prediction(a2, run, log=True, title="paper, Solution 2: SAE"),
                OUT / "analysis_paper_sae.png", dpi=DPI)  # fmt: skip
    fig = Figure(figsize=(7.0, 4.0), layout="constrained")
    ax = fig.subplots()
    t = np.arange(sc.T + 1)
    for k in (40, 150, 300):
        ax.plot(t[1:], run.error[k - 1, 1:], label=f"batch {k}")
    ax.set_xlabel("t")
    ax.set_ylabel("y_r - y0")
    ax.set_title("paper, Solution 2, no noise: the error of late batches")
    ax.grid(True, alpha=0.4)
    ax.legend()
    save_figure(fig, OUT / "analysis_paper_error.png", dpi=DPI)
    save_figure(plot_poles(a2), OUT / "analysis_paper_poles_s2.png", dpi=DPI)
    save_figure(plot_poles(a1), OUT / "analysis_paper_poles_s1.png", dpi=DPI)
    design = make_design(sc, "solution2")
    q = LearningFilter(1.0, 2)
    curves = {
        "Solution 1": a1.frequency,
        "Solution 2": a2.frequency,
        "Solution 2, filter 1.0 rad/sample": learning_gain(
            replace(design, learning_filter=q), sc.plant
        ),
    }
    save_figure(plot_learning_gain(curves, title="paper: learning gain per batch"),
                OUT / "analysis_learning_gain.png", dpi=DPI)  # fmt: skip
    q = LearningFilter(0.3, 2)
    filtered = replace(design, learning_filter=q)
    curves = {on: learning_gain(filtered, sc.plant, filter_on=on) for on in FILTER_PLACEMENTS}
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    left, right = fig.subplots(1, 2)
    plot_learning_gain(curves, ax=left, title="filter (0.3 rad/sample) on ...")
    for on in FILTER_PLACEMENTS:
        a = analyze(filtered, sc.plant, sc.reference, d, batches=100, filter_on=on,
                    transient=False)  # fmt: skip
        right.semilogy(np.arange(1, 101), a.batch.predicted_sae, label=f"{on}: {a.verdict.kind}")
    right.set_xlabel("batch k")
    right.set_ylabel("predicted SAE(k)")
    right.set_title("the same filter, placed on ...")
    right.grid(True, alpha=0.4)
    right.legend(fontsize="small")
    save_figure(fig, OUT / "analysis_filter_placement.png", dpi=DPI)


if __name__ == "__main__":
    main()
