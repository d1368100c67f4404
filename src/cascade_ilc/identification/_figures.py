"""Figures of an identification, the files of ``cascade-ilc identify`` and the fit table."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ._data import BatchData
from ._fit import _Layout, _Model, _outputs, _padded, _Stage
from ._report import Identification, StageFit

__all__ = ["fit_table", "plot_identification", "write_identification"]


def _shown_batches(ident: Identification) -> tuple[list[int], str]:
    if ident.held_out:
        return list(ident.held_out[-3:]), "held-out"
    return list(
        range(max(0, ident.batches - 3), ident.batches)
    ), "training (k-fold: every batch is in the final fit)"


def plot_identification(ident: Identification, data: BatchData) -> dict[str, Any]:
    """The identification's figures, one dict entry per file stem.

    ``<stage>_fit``: measured against simulated output (and one-step prediction) on
    held-out batches; ``<stage>_residuals``: residual autocorrelation and
    residual/input cross-correlation with their bands; ``<stage>_criterion``: the
    criterion against the number of parameters (when orders were selected).

    Parameters
    ----------
    ident : Identification
        The result of :func:`identify` on ``data``.
    data : BatchData
        The batches identified.

    Returns
    -------
    dict of str to matplotlib.figure.Figure
        The figures (not saved).
    """
    figs: dict[str, Any] = {}
    shown, kind = _shown_batches(ident)
    for i, s in enumerate(ident.stages):
        figs[f"{s.name}_fit"] = _fit_figure(s, data, i, shown, kind)
        figs[f"{s.name}_residuals"] = _residuals_figure(s)
        rows = [r for r in s.criterion if r.get(ident.criterion) is not None]
        if rows:
            figs[f"{s.name}_criterion"] = _criterion_figure(s, rows, ident.criterion)
    return figs


def _fit_figure(s: StageFit, data: BatchData, i: int, shown: list[int], kind: str) -> Any:
    """Measured output against the simulation and the one-step prediction of a stage."""
    from matplotlib.figure import Figure

    m = _Model(s.orders, s.theta, s.A, s.B, s.covariance, s.noise_variance, 0, s.profile)
    st = _Stage(s.name, s.input, *_padded(data, i), _Layout(0, 0), ())
    fig = Figure(figsize=(8, 2.2 * len(shown) + 0.6), layout="constrained")
    axes = fig.subplots(len(shown), 1, squeeze=False)[:, 0]
    preds, sims, _ = _outputs(m, st, shown)
    for ax, k, pred, sim in zip(axes, shown, preds, sims, strict=True):
        ax.plot(st.y(k), color="k", lw=1.2, label="measured")
        ax.plot(sim, color="C0", lw=1.0, label="simulated (from the input)")
        ax.plot(pred, color="C1", lw=0.8, ls="--", label="one-step prediction")
        ax.set_ylabel(f"{s.name}, batch {data.labels[k]}")
    axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t")
    f = s.fit
    fig.suptitle(
        f"{s.name}: {kind} batches; fit % simulation {f['simulation']['held-out']:.1f}, "
        f"prediction {f['prediction']['held-out']:.1f} (held-out)",
        fontsize="medium",
    )
    return fig


def _residuals_figure(s: StageFit) -> Any:
    """Residual autocorrelation and residual/input cross-correlation with their band."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5), layout="constrained")
    a1, a2 = fig.subplots(2, 1)
    lags = np.arange(s.autocorrelation.size)
    for ax, r, title in (
        (
            a1,
            s.autocorrelation,
            f"residual autocorrelation (Ljung-Box p = {s.ljung_box['p_value']:.3g})",
        ),
        (a2, s.cross_correlation, f"cross-correlation of the residual with {s.input}(t - τ)"),
    ):
        ax.vlines(lags, 0, r, color="C0")
        ax.plot(lags, r, "o", color="C0", ms=3)
        ax.axhspan(-s.band, s.band, color="0.85", zorder=0, label="confidence band")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{s.name}: {title}", fontsize="medium")
    a2.set_xlabel("lag τ")
    a1.legend(loc="upper right", fontsize="small")
    return fig


def _criterion_figure(s: StageFit, rows: list[dict], criterion: str) -> Any:
    """The criterion against the number of parameters, the chosen orders starred."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    p = np.array([r["parameters"] for r in rows])
    v = np.array([r[criterion] for r in rows])
    ax.plot(p, v, "o", color="C0", ms=4)
    j = next(j for j, r in enumerate(rows) if (r["na"], r["nb"], r["delay"]) == s.orders)
    ax.plot(p[j], v[j], "*", color="C3", ms=14, label=f"chosen (na, nb, delay) = {s.orders}")
    ax.set_xlabel("parameters na + nb")
    ax.set_ylabel(criterion.upper())
    ax.set_title(f"{s.name}: order selection over (na, nb, delay)", fontsize="medium")
    ax.legend(fontsize="small")
    return fig


def write_identification(ident: Identification, data: BatchData, out: str | Path) -> list[str]:
    """Write ``model.toml``, ``identification.json`` and the figures to ``out``.

    Parameters
    ----------
    ident : Identification
        The result of :func:`identify`.
    data : BatchData
        The batches identified (for the figures).
    out : str or pathlib.Path
        The folder (created).

    Returns
    -------
    list of str
        The file names written.
    """
    from ..plotting import save_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model.toml").write_text(ident.model_toml(), encoding="utf-8")
    text = json.dumps(_json_ready(ident.to_dict()), indent=2, allow_nan=False)
    (out / "identification.json").write_text(text + "\n", encoding="utf-8")
    names = ["model.toml", "identification.json"]
    for stem, fig in plot_identification(ident, data).items():
        names.append(save_figure(fig, out / f"{stem}.png").name)
    return names


def _json_ready(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_ready(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_ready(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def fit_table(ident: Identification) -> str:
    """A plain-text table of every stage's orders, gain, fit % and whiteness.

    Parameters
    ----------
    ident : Identification
        The identification.

    Returns
    -------
    str
        One line per stage.
    """
    head = (
        f"{'stage':>6} {'input':>6} {'na,nb,d':>8} {'gain':>9} {'sim tr%':>8} {'sim ho%':>8} "
        f"{'pred tr%':>8} {'pred ho%':>8} {'LB p':>7}"
    )
    lines = [head]
    for s in ident.stages:
        f = s.fit
        lines.append(
            f"{s.name:>6} {s.input:>6} {','.join(map(str, s.orders)):>8} {s.gain:>9.4g} "
            f"{f['simulation']['training']:>8.2f} {f['simulation']['held-out']:>8.2f} "
            f"{f['prediction']['training']:>8.2f} {f['prediction']['held-out']:>8.2f} "
            + (
                f"{'exact':>7}"
                if s.ljung_box.get("exact_fit")
                else f"{s.ljung_box['p_value']:>7.3g}"
            )
        )
        coef = ", ".join(f"{v:.4g} ± {e:.2g}" for v, e in zip(s.theta, s.stderr, strict=True))
        lines.append(f"{'':>6} theta = [{coef}]")
    return "\n".join(lines)
