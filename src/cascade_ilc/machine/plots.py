"""The figure of a live run: latency and deadline misses per cycle."""

from __future__ import annotations

from typing import Any

__all__ = ["plot_latency"]


def plot_latency(report: Any, *, title: str | None = None) -> Any:
    """Per-sample latency (p50, p99, max) and the machine's missed inputs, per cycle.

    Parameters
    ----------
    report : ControlReport
        A run of :func:`~cascade_ilc.machine.run_control`.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not shown).
    """
    from matplotlib.figure import Figure

    cycles = [c["cycle"] for c in report.cycles]
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax, bx = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    for key, style in (("p50", "o-"), ("p99", "s--"), ("max", "^:")):
        values = [c["latency_ms"][key] for c in report.cycles]
        ax.plot(cycles, [float("nan") if v is None else v for v in values], style, label=key)
    ax.set_ylabel("receive-to-write (ms)")
    ax.legend()
    ax.set_title(title or f"{report.name}: latency per sample, per cycle")
    bx.bar(cycles, [c["missing"] for c in report.cycles], label="missing inputs")
    aborted = [c["cycle"] for c in report.cycles if c["status"] == "aborted"]
    bx.plot(aborted, [0] * len(aborted), "rx", label="aborted")
    bx.set_xlabel("machine cycle")
    bx.set_ylabel("missed")
    bx.legend()
    return fig
