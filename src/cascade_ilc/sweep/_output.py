"""A sweep's results as a table, its best points and Pareto front, and figures."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import SweepError
from ._description import _INTEGER, Sweep
from ._points import PointResult
from ._results import SweepResults, _json_value

__all__ = ["SweepTable", "plot_pareto", "plot_sweep_map", "write_report"]


@dataclass(frozen=True, eq=False)
class SweepTable:
    """Every recorded point of a sweep as columns.

    Attributes
    ----------
    names : tuple of str
        Parameters varied.
    index : numpy.ndarray
        Point indices.
    params : numpy.ndarray
        ``(points, len(names))`` parameter values.
    status : tuple of str
        Per point.
    nominal_sae, worst_sae, final_sae, best_sae : numpy.ndarray
        Per point (NaN where not ``ok``).
    results : tuple of PointResult
        The points themselves.
    """

    names: tuple[str, ...]
    index: np.ndarray
    params: np.ndarray
    status: tuple[str, ...]
    nominal_sae: np.ndarray
    worst_sae: np.ndarray
    final_sae: np.ndarray
    best_sae: np.ndarray
    results: tuple[PointResult, ...]

    @classmethod
    def of(cls, names: Sequence[str], results: Sequence[PointResult]) -> SweepTable:
        """Build the table from recorded points.

        Parameters
        ----------
        names : sequence of str
            Parameters varied.
        results : sequence of PointResult
            The points.

        Returns
        -------
        SweepTable
            The columns.
        """

        def column(key: str) -> np.ndarray:
            return np.array([r.figures.get(key, np.nan) for r in results], dtype=float)

        return cls(
            names=tuple(names),
            index=np.array([r.index for r in results], dtype=int),
            params=np.array([[r.params[n] for n in names] for r in results], dtype=float).reshape(
                len(results), len(names)
            ),
            status=tuple(r.status for r in results),
            nominal_sae=column("nominal_sae"),
            worst_sae=column("worst_sae"),
            final_sae=column("final_sae"),
            best_sae=column("best_sae"),
            results=tuple(results),
        )

    def best(self, count: int = 10) -> list[int]:
        """Rows of the best points: smallest worst-case SAE, then nominal SAE.

        Parameters
        ----------
        count : int, optional
            How many.

        Returns
        -------
        list of int
            Row numbers (finite worst-case SAE only).
        """
        ok = np.flatnonzero(np.isfinite(self.worst_sae))
        order = np.lexsort((self.nominal_sae[ok], self.worst_sae[ok]))
        return [int(i) for i in ok[order][:count]]

    def pareto(self) -> list[int]:
        """Rows on the Pareto front of nominal against worst-case SAE (both smaller).

        Returns
        -------
        list of int
            Sorted by nominal SAE.
        """
        ok = np.flatnonzero(np.isfinite(self.worst_sae) & np.isfinite(self.nominal_sae))
        front, best_worst = [], np.inf
        for i in ok[np.lexsort((self.worst_sae[ok], self.nominal_sae[ok]))]:
            if self.worst_sae[i] < best_worst:
                front.append(int(i))
                best_worst = self.worst_sae[i]
        return front


def plot_sweep_map(table: SweepTable, x: str, y: str) -> Any:
    """Worst-case SAE over two parameters, the others at the best point's values.

    With a grid, the map is the slice through the best point; with random points
    (where no two share the other values), every point is shown at its ``(x, y)``.

    Parameters
    ----------
    table : SweepTable
        The results.
    x, y : str
        Two of ``table.names``.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not shown).
    """
    import matplotlib.colors
    from matplotlib.figure import Figure

    for name in (x, y):
        if name not in table.names:
            raise SweepError(f"{name!r} is not a parameter of the sweep ({', '.join(table.names)})")
    best = table.best(1)
    if not best:
        raise SweepError("no point has a finite worst-case SAE: nothing to map")
    b = best[0]
    ix, iy = table.names.index(x), table.names.index(y)
    others = [j for j in range(len(table.names)) if j not in (ix, iy)]
    rows = np.all(table.params[:, others] == table.params[b, others], axis=1)
    if rows.sum() < 2:
        rows = np.ones(len(table.index), dtype=bool)
    fig = Figure(figsize=(5.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    v = table.worst_sae[rows]
    finite = v[np.isfinite(v)]
    norm = matplotlib.colors.LogNorm(finite.min(), max(finite.max(), finite.min() * 1.01))
    shown = np.where(np.isfinite(v), v, np.nan)
    sc = ax.scatter(
        table.params[rows, ix],
        table.params[rows, iy],
        c=shown,
        norm=norm,
        s=120,
        marker="s",
        cmap="viridis",
        plotnonfinite=True,
    )
    bad = ~np.isfinite(v)
    ax.scatter(
        table.params[rows, ix][bad],
        table.params[rows, iy][bad],
        marker="x",
        color="red",
        label="diverged or invalid",
    )
    ax.scatter(
        [table.params[b, ix]],
        [table.params[b, iy]],
        s=260,
        facecolor="none",
        edgecolor="black",
        label="best point",
    )
    for name, setter in ((x, ax.set_xscale), (y, ax.set_yscale)):
        col = table.params[:, table.names.index(name)]
        if name not in _INTEGER and np.all(col > 0) and col.max() > 10 * col.min():
            setter("log")
    fixed = ", ".join(f"{table.names[j]} = {table.params[b, j]:g}" for j in others)
    ax.set(xlabel=x, ylabel=y, title=f"worst-case SAE{' at ' + fixed if fixed else ''}")
    fig.colorbar(sc, ax=ax, label="worst-case SAE of the last batch")
    ax.legend(loc="best", fontsize="small")
    return fig


def plot_pareto(table: SweepTable) -> Any:
    """Nominal against worst-case SAE of every point, with the Pareto front.

    Parameters
    ----------
    table : SweepTable
        The results.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not shown).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    ok = np.isfinite(table.worst_sae) & np.isfinite(table.nominal_sae)
    ax.scatter(table.nominal_sae[ok], table.worst_sae[ok], s=14, color="0.6", label="points")
    front = table.pareto()
    ax.plot(
        table.nominal_sae[front], table.worst_sae[front], "o-", color="C3", label="Pareto front"
    )
    if front:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set(
        xlabel="nominal SAE (last batch)",
        ylabel="worst-case SAE (last batch)",
        title=f"{int(ok.sum())} of {len(ok)} points finite",
    )
    ax.legend(loc="best", fontsize="small")
    return fig


def write_report(sweep: Sweep, results: str | Path, out: str | Path) -> list[Path]:
    """Write the table, the best points and the figures of a sweep's results.

    ``points.csv`` (every point: parameters, status, message and figures),
    ``best.json`` (the ten best points, by worst-case SAE), ``pareto.png`` and
    ``map_<x>_<y>.png`` for the first pairs of parameters (at most three maps).

    Parameters
    ----------
    sweep : Sweep
        The sweep.
    results : str or pathlib.Path
        Its results file (the order of :func:`~cascade_ilc.sweep.run_sweep`).
    out : str or pathlib.Path
        Directory for the files.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    return _write(_table(results, sweep), sweep, out)


def _table(results: str | Path, sweep: Sweep) -> SweepTable:
    """The table of every point recorded in a results file."""
    store = SweepResults(results, sweep)
    try:
        return SweepTable.of(sweep.names, store.points())
    finally:
        store.close()


def _write(table: SweepTable, sweep: Sweep, out: str | Path) -> list[Path]:
    """The files of :func:`write_report`, from the table."""
    from ..plotting import save_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ["final_sae", "nominal_sae", "worst_sae", "best_sae", "best_batch", "diverged"]
    if "verdict" in sweep.record:
        keys += ["verdict", "worst_verdict", "growth"]
    written = [out / "points.csv"]
    with open(written[0], "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["index", *sweep.names, "status", "message", *keys, "constraints"])
        for r in table.results:
            values = [r.figures.get(k, "") for k in keys]
            w.writerow(
                [
                    r.index,
                    *(r.params[n] for n in sweep.names),
                    r.status,
                    r.message,
                    *values,
                    json.dumps(r.figures.get("constraints", {})),
                ]
            )
    best = [_json_value(dataclasses.asdict(table.results[i])) for i in table.best(10)]
    for b in best:
        b.pop("sae", None)
    written.append(out / "best.json")
    written[-1].write_text(json.dumps(best, indent=2) + "\n", encoding="utf-8")
    if table.best(1):
        written.append(save_figure(plot_pareto(table), out / "pareto.png"))
        for x, y in list(itertools.combinations(sweep.names, 2))[:3]:
            written.append(save_figure(plot_sweep_map(table, x, y), out / f"map_{x}_{y}.png"))
    return written


def _print_best(table: SweepTable, count: int = 5) -> None:
    rows = table.best(count)
    if not rows:
        print("no point has a finite worst-case SAE")
        return
    head = [*table.names, "nominal SAE", "worst SAE", "best SAE"]
    print("best points (smallest worst-case SAE of the last batch):")
    print("  " + "  ".join(f"{h:>12}" for h in head))
    for i in rows:
        vals = [*table.params[i], table.nominal_sae[i], table.worst_sae[i], table.best_sae[i]]
        print("  " + "  ".join(f"{v:>12.5g}" for v in vals))
