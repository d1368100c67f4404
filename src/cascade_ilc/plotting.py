"""Figures of a simulation: SAE per batch (Figs. 4 and 6) and output responses (Fig. 5).

Every function draws on a :class:`matplotlib.figure.Figure` built directly, never
through :mod:`matplotlib.pyplot`: nothing here selects a backend, registers a figure
with pyplot or calls ``show()``, so an interactive session is left as it was, and the
figures are rendered by Agg (PNG) or the SVG writer when saved. Each plot function
returns the figure; given ``ax``, it draws into that axes and returns ``ax.figure``.
Show a figure in a notebook by leaving it as the cell's value, or save it with
:func:`save_figure`.
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.axes import Axes
from matplotlib.colors import to_hex
from matplotlib.figure import Figure, SubFigure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FixedLocator, LogFormatterSciNotation, MaxNLocator, NullLocator

from .exceptions import ArgumentTypeError, PlottingError
from .simulation import SimulationResult

__all__ = [
    "VERDICT_COLORS",
    "plot_learning_gain",
    "plot_outputs",
    "plot_poles",
    "plot_sae",
    "plot_sae_comparison",
    "plot_sae_prediction",
    "plot_tuning_map",
    "save_figure",
]

#: Size of a one-panel figure, inches.
FIGSIZE = (7.0, 4.0)
#: Auto log scale when the finite positive SAE values span more than this ratio.
LOG_RANGE = 1e3
#: Resolution of saved PNG files.
DPI = 150
#: zlib level of saved PNG files (1: fastest; matplotlib's default is 6).
PNG_COMPRESSION = 1
#: Highest resolution accepted (a 7 x 4 inch figure is then 70000 x 40000 pixels).
MAX_DPI = 10_000
_SUFFIXES = (".png", ".svg")
_DIVERGED_COLOR = "tab:red"


# --- input checks ----------------------------------------------------------------


def _check_result(name: str, result: Any) -> SimulationResult:
    if not isinstance(result, SimulationResult):
        raise ArgumentTypeError(f"{name} must be a SimulationResult, got {type(result).__name__}")
    if result.sae.ndim != 1:
        raise PlottingError(
            f"{name} must hold one run, SAE of shape (K,), got shape {result.sae.shape}"
        )
    return result


def _check_flag(name: str, value: Any, *, optional: bool = False) -> None:
    if not (isinstance(value, bool) or (optional and value is None)):
        allowed = "True, False or None" if optional else "True or False"
        raise PlottingError(f"{name} must be {allowed}, got {value!r}")


def _check_which(which: Any, K: int) -> list[int]:
    """Batch numbers ``1..K``, in the order given, without repeats."""
    if which is None:
        return sorted({k for k in (1, 2, 3, K) if k <= K})
    if isinstance(which, (int, np.integer)) and not isinstance(which, bool):
        which = [which]
    try:
        items = list(which)
    except TypeError:
        raise PlottingError(
            f"which must be a batch number or a sequence of them, got {which!r}"
        ) from None
    if not items:
        raise PlottingError("which must name at least one batch, got an empty sequence")
    out: list[int] = []
    for k in items:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise PlottingError(f"which must be batch numbers (integers 1..{K}), got {k!r}")
        if not 1 <= k <= K:
            raise PlottingError(f"which must be in 1..{K} (the run has K = {K}), got {int(k)}")
        if int(k) not in out:
            out.append(int(k))
    return out


def _kept_rows(result: SimulationResult, ks: list[int]) -> dict[int, int]:
    """Row of each batch number ``k`` in ``result``'s signals (a run may keep only some)."""
    kept = result.kept.tolist()
    where = {k: j for j, k in enumerate(kept)}
    for k in ks:
        if k not in where:
            shown = kept if len(kept) <= 8 else [*kept[:4], "...", *kept[-3:]]
            raise PlottingError(f"which: batch {k} was not kept by the run (kept: {shown})")
    return {k: where[k] for k in ks}


def _plain_text(text: str) -> str:
    """A user's string (a scenario, stage or run name) as text, never as mathtext.

    Matplotlib reads a pair of ``$`` as a formula (an unbalanced one raises when the
    figure is drawn): every string a caller gives is escaped by this, before any
    plotting call draws it.
    """
    return text.replace("$", r"\$")


#: Characters per title line; longer titles wrap instead of running off the figure.
TITLE_WIDTH = 60


def _heading(text: str, width: int = TITLE_WIDTH) -> str:
    """A title as plain text (:func:`_plain_text`), wrapped to fit above its axes."""
    lines = text.split("\n")
    return _plain_text("\n".join(textwrap.fill(line, width) if line else line for line in lines))


def _new_axes(
    ax: Axes | Sequence[Axes] | None, nrows: int = 1
) -> tuple[Figure | SubFigure, list[Axes]]:
    """Make a figure with ``nrows`` stacked axes sharing x, or check the caller's axes.

    A new figure has no layout engine: the plot places its axes with :func:`_place`.
    """
    if ax is None:
        fig = Figure(figsize=(FIGSIZE[0], FIGSIZE[1] * (1 + 0.5 * (nrows - 1))))
        axes = fig.subplots(nrows, 1, sharex=True, squeeze=False)[:, 0]
        return fig, list(axes)
    given = [ax] if isinstance(ax, Axes) else list(ax) if isinstance(ax, Sequence) else [ax]
    if not all(isinstance(a, Axes) for a in given):
        raise ArgumentTypeError(f"ax must be a matplotlib Axes, got {type(ax).__name__}")
    if len(given) != nrows:
        what = "one Axes" if nrows == 1 else f"a sequence of {nrows} Axes"
        raise PlottingError(f"ax must be {what} for this plot, got {len(given)}")
    return given[0].figure, given


#: Margins of the figures :func:`_place` lays out, inches: room for the tick labels and
#: axis label on the left (and on the right of a twin axis or a colour bar), the x axis
#: below, each title line above (a figure title's lines are taller), and between stacked
#: axes.
_MARGINS = {
    "left": 0.85,
    "right": 0.2,
    "twin": 0.75,
    "colorbar": 0.6,
    "bottom": 0.55,
    "top": 0.12,
    "line": 0.23,
    "heading": 0.28,
}
_GAP = 0.3
#: Title height over its axes, in axes fraction: given, so that matplotlib does not
#: measure every tick label to move the title above them (the run's axes have none on
#: top; this was a fifth of the drawing time).
_TITLE_Y = 1.0


def _lines(text: str) -> int:
    return text.count("\n") + 1 if text else 0


def _place(
    fig: Figure,
    axes: Sequence[Axes],
    *,
    twin: bool = False,
    columns: int = 1,
    heading: str = "",
    colorbar: bool = False,
) -> None:
    """Fixed margins around the ``axes`` (row by row, ``columns`` a row) of a new figure.

    Set once from what the figure holds (title lines, a twin axis or colour bar on the
    right, a figure title ``heading``, written here) instead of measuring every text as a
    layout engine does: the engine was most of the drawing time of the run's figures and
    the analysis figures (issue 10: the user's wait). Stacked axes sharing x have only a
    small gap between them; other rows are apart by the x axis below and the titles above.
    """
    w, h = fig.get_size_inches()
    m = _MARGINS
    rows = len(axes) // columns
    above = m["line"] * max(_lines(ax.get_title()) for ax in axes)
    top = m["top"] + above + m["heading"] * _lines(heading)
    shared = rows > 1 and columns == 1 and axes[0].get_shared_x_axes().joined(*axes[:2])
    gap = _GAP if shared else m["bottom"] + m["top"] + above
    side = m["colorbar"] if colorbar else 0.0
    right = m["twin"] if twin else m["right"] + side
    height = (h - top - m["bottom"] - gap * (rows - 1)) / rows
    width = (w - m["left"] - right - (m["left"] + side) * (columns - 1)) / columns
    fig.subplots_adjust(
        left=m["left"] / w,
        right=1.0 - right / w,
        bottom=m["bottom"] / h,
        top=1.0 - top / h,
        hspace=gap / height,
        wspace=(m["left"] + side) / width,
    )
    if heading:
        fig.suptitle(heading, y=1.0 - m["top"] / h, va="top")


# --- SAE per batch: Figs. 4 and 6 --------------------------------------------------


#: Exponent digits as Unicode superscripts (tick labels without mathtext).
_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")
_MATH = re.compile(r"\$\\mathdefault\{(-?)([0-9.e+]+)(?:\\times([0-9]+))?(?:\^\{(-?[0-9]+)\})?\}\$")


class _PlainLogFormatter(LogFormatterSciNotation):
    """Matplotlib's log tick labels (``10³``, ``2×10³``), written as plain text.

    The default formatter writes each label as mathtext, whose parser is about a sixth of
    the drawing time of a figure with log axes (issue 10: the user's wait); these are the
    same labels at the same ticks, the exponent in Unicode superscript digits.
    """

    def __call__(self, x: float, pos: int | None = None) -> str:
        return _unmath(super().__call__(x, pos))


def _unmath(label: str) -> str:
    r"""``$\mathdefault{2\times10^{3}}$`` as ``2×10³``; any other label as it is."""
    m = _MATH.fullmatch(label)
    if m is None:
        return label
    sign, number, base, exponent = m.groups()
    if exponent is None:
        return ("−" if sign else "") + number + (base or "")
    mantissa = f"{number}×{base}" if base is not None else number
    return ("−" if sign else "") + mantissa + exponent.translate(_SUPERSCRIPT)


def _finite(values: np.ndarray) -> np.ndarray:
    """``values`` with every non-finite entry as NaN (a gap in the curve)."""
    return np.where(np.isfinite(values), values, np.nan)


def _wants_log(sae: np.ndarray) -> bool:
    """Log scale for a run that left the finite range or spans over three decades."""
    if not np.all(np.isfinite(sae)):
        return True
    positive = sae[sae > 0]
    return positive.size > 1 and positive.max() > LOG_RANGE * positive.min()


def _first_bad_batch(result: SimulationResult) -> tuple[int, str] | None:
    """Batch number and description of where a run stopped being finite."""
    if result.diverged_at is not None:
        k, t = result.diverged_at
        return int(k), f"diverged at batch {k}, t={t}"
    bad = np.flatnonzero(~np.isfinite(result.sae))
    if bad.size:
        k = int(bad[0]) + 1
        return k, f"non-finite SAE from batch {k}"
    return None


def _mark_divergence(
    ax: Axes, k: int, K: int, *, color: str, text: str | None = None, shade: bool = False
) -> None:
    """Put a cross at the top of batch ``k``; optionally shade ``k..K`` and write ``text``."""
    top = ax.get_xaxis_transform()  # x in batches, y in axes fraction
    if shade:
        ax.axvspan(k - 0.5, K + 0.5, color=_DIVERGED_COLOR, alpha=0.08, linewidth=0)
    ax.scatter([k], [0.96], marker="x", color=color, transform=top, zorder=3)
    if text:
        right = K - k < 0.3 * K  # too little room after k: write to the left
        ax.annotate(
            text,
            xy=(k, 0.96),
            xycoords=top,
            xytext=(-7 if right else 7, 0),
            textcoords="offset points",
            ha="right" if right else "left",
            va="center",
            color=color,
            fontsize="small",
        )


#: Beyond this many batches, the markers of an SAE curve are spaced along the curve by
#: :data:`MARKER_SPACING` of the axes' diagonal (about a pixel of a saved figure: closer
#: ones only overlap; where the curve is steep, as over the first batches, each batch
#: keeps its marker); the line still joins every batch.
MAX_MARKERS = 1000
MARKER_SPACING = 0.001

#: Marker and line style of the i-th curve of a comparison, so that curves that coincide
#: (e.g. the two realizations of Solution 2) stay visible on top of each other.
_STYLES = (("o", "-", 4), ("x", "--", 7), ("s", ":", 3), ("^", "-.", 5))


def _draw_sae(
    ax: Axes, result: SimulationResult, label: str, color: str | None = None, style: int = 0
) -> str:
    """One SAE curve over batches ``1..K``; returns the colour used."""
    k = np.arange(1, result.batches + 1)
    marker, linestyle, size = _STYLES[style % len(_STYLES)]
    (line,) = ax.plot(
        k,
        _finite(result.sae),
        marker=marker,
        markevery=None if result.batches <= MAX_MARKERS else MARKER_SPACING,
        linestyle=linestyle,
        markersize=size,
        label=_plain_text(label) or None,
        color=color,
    )
    return to_hex(line.get_color())


def _style_sae_axes(ax: Axes, K: int, log: bool, title: str) -> None:
    ax.set_xlim(0.5, K + 0.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if log:
        if not any(np.any(np.asarray(line.get_ydata()) > 0) for line in ax.get_lines()):
            ax.set_ylim(1.0, 10.0)  # nothing to scale a log axis by (a run diverged at once)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(_PlainLogFormatter())
        ax.yaxis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False))
    ax.set_xlabel("batch k")
    ax.set_ylabel("SAE(k)")
    ax.grid(True, which="major", alpha=0.4)
    if log:
        ax.grid(True, which="minor", alpha=0.15)
    if title:
        ax.set_title(_heading(title), y=_TITLE_Y)


def plot_sae(
    result: SimulationResult,
    *,
    ax: Axes | None = None,
    log: bool | None = None,
    title: str | None = None,
) -> Figure | SubFigure:
    """Plot the SAE (50) of every batch against the batch number, as Figs. 4 and 6.

    ``SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|`` is drawn for ``k = 1..K`` with
    markers. Fig. 4 of the paper shows it growing without bound for Solution 1,
    Fig. 6 falling along the batches for Solution 2. Batches whose SAE is not finite
    (after a divergence) are left out, shaded, and the point of divergence is written
    on the axes.

    Parameters
    ----------
    result : SimulationResult
        One run.
    ax : matplotlib.axes.Axes, optional
        Axes to draw into; a new ``(7, 4)`` figure when omitted.
    log : bool, optional
        Logarithmic SAE axis. By default it is chosen automatically: log when the run
        diverged or its finite SAE values span more than three decades.
    title : str, optional
        Axes title; by default ``"<label>: SAE per batch"``. ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into (``ax.figure`` when ``ax`` is given).
    """
    result = _check_result("result", result)
    _check_flag("log", log, optional=True)
    _title(title, "", "")
    fig, (axes,) = _new_axes(ax)
    if log is None:
        log = _wants_log(result.sae)
    _draw_sae(axes, result, result.label)
    _style_sae_axes(axes, result.batches, bool(log), _title(title, result.label, "SAE per batch"))
    where = _first_bad_batch(result)
    if where is not None:
        k, text = where
        _mark_divergence(axes, k, result.batches, color=_DIVERGED_COLOR, text=text, shade=True)
    if result.label:
        axes.legend(loc="best")
    if ax is None:
        _place(fig, [axes])
    return fig


def _labelled(results: Any) -> list[tuple[str, SimulationResult]]:
    if isinstance(results, SimulationResult):
        results = [results]
    if isinstance(results, Mapping):
        pairs = [(str(name), r) for name, r in results.items()]
    elif isinstance(results, Iterable) and not isinstance(results, (str, bytes)):
        pairs = [(r.label if isinstance(r, SimulationResult) else "", r) for r in results]
    else:
        kind = type(results).__name__
        raise ArgumentTypeError(
            f"results must be a mapping or sequence of SimulationResult, got {kind}"
        )
    if not pairs:
        raise PlottingError("results must hold at least one SimulationResult, got none")
    out = []
    for i, (name, r) in enumerate(pairs):
        _check_result(f"results[{name!r}]" if name else f"results[{i}]", r)
        out.append((name or f"run {i + 1}", r))
    return out


def plot_sae_comparison(
    results: Mapping[str, SimulationResult] | Sequence[SimulationResult],
    *,
    ax: Axes | None = None,
    log: bool = True,
    title: str | None = None,
) -> Figure | SubFigure:
    """Plot the SAE (50) curves of several runs on one axes, e.g. Figs. 4 and 6 together.

    The paper shows Solution 1 (Fig. 4) and Solution 2 (Fig. 6) on separate axes
    because their SAE differ by orders of magnitude; on one logarithmic axis the two
    can be compared directly. Divergent runs are marked as in :func:`plot_sae`.

    Parameters
    ----------
    results : mapping of str to SimulationResult, or sequence of SimulationResult
        The runs; a mapping's keys are the legend labels, otherwise each run's
        ``label`` (``"run i"`` when empty).
    ax : matplotlib.axes.Axes, optional
        Axes to draw into; a new ``(7, 4)`` figure when omitted.
    log : bool, optional
        Logarithmic SAE axis (the default).
    title : str, optional
        Axes title; by default ``"SAE per batch"``. ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into (``ax.figure`` when ``ax`` is given).
    """
    _check_flag("log", log)
    _title(title, "", "")
    pairs = _labelled(results)
    fig, (axes,) = _new_axes(ax)
    K = max(r.batches for _, r in pairs)
    marks = []
    for i, (name, r) in enumerate(pairs):
        where = _first_bad_batch(r)
        label = name if where is None else f"{name} ({where[1]})"
        color = _draw_sae(axes, r, label, style=i)
        if where is not None:
            marks.append((where[0], color))
    _style_sae_axes(axes, K, log, "SAE per batch" if title is None else title)
    for k, color in marks:
        _mark_divergence(axes, k, K, color=color)
    axes.legend(loc="best")
    if ax is None:
        _place(fig, [axes])
    return fig


# --- output responses: Fig. 5 ------------------------------------------------------


def _title(title: str | None, label: str, what: str) -> str:
    if title is not None and not isinstance(title, str):
        raise PlottingError(f"title must be a string or None, got {title!r}")
    if title is not None:
        return title
    return f"{label}: {what}" if label else what


def plot_outputs(
    result: SimulationResult,
    which: int | Iterable[int] | None = None,
    *,
    ax: Axes | Sequence[Axes] | None = None,
    title: str | None = None,
    show_inner: bool = False,
) -> Figure | SubFigure:
    """Plot the outer output ``y0(t, k)`` of a few batches against ``y_r(t)``, as Fig. 5.

    Fig. 5 of the paper shows Solution 2 tracking the set point almost perfectly
    after two batches. One line is drawn per requested batch, plus the reference
    (dashed black). With ``show_inner`` a second panel below shows the outputs
    ``y1 .. y_{S-1}`` of the stages below the outermost (solid, left axis; ``y1`` is the
    inner output of two stages) and the input ``u`` (dashed, right axis) of the same
    batches, in the same colours. Samples after a divergence are NaN and leave a gap.

    Parameters
    ----------
    result : SimulationResult
        One run.
    which : int or iterable of int, optional
        Which batches to draw, as batch numbers ``1..K`` (a selection, not a count:
        ``which=[1, 5]``); by default 1, 2, 3 and the last ``K``. Of a run that kept only
        some batches (``result.kept``), only those can be drawn.
    ax : matplotlib.axes.Axes or sequence of two Axes, optional
        Axes to draw into (two, top and bottom, with ``show_inner``); a new figure
        when omitted.
    title : str, optional
        Title of the top axes; by default ``"<label>: output responses"``. ``""``
        for none.
    show_inner : bool, optional
        Add the panel of ``y1 .. y_{S-1}`` and ``u``.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into (``ax.figure`` when ``ax`` is given).

    Raises
    ------
    PlottingError
        If a batch number is outside ``1..K`` or was not kept, or ``ax`` has the wrong
        length.
    """
    result = _check_result("result", result)
    ks = _check_which(which, result.batches)
    row = _kept_rows(result, ks)
    _check_flag("show_inner", show_inner)
    _title(title, "", "")
    fig, axes = _new_axes(ax, 2 if show_inner else 1)
    t = np.arange(result.T + 1)
    top = axes[0]
    top.plot(
        t, result.reference, color="black", linestyle="--", linewidth=1.5, label="y_r (reference)"
    )
    colors = []
    for k in ks:
        (line,) = top.plot(t, _finite(result.y0[row[k]]), label=f"batch {k}")
        colors.append(line.get_color())
    top.set_ylabel("y0 (outer output)")
    ref_scale = max(float(np.max(np.abs(result.reference))), 1.0)
    exploded = _symlog_if_exploded(top, ref_scale, result.y0[[row[k] for k in ks]])
    heading = _title(title, result.label, "output responses")
    if heading and exploded:  # the scale is no longer linear: say so where it is read
        heading += f"\n(y0 explodes: log scale beyond ±{ref_scale:.4g}, linear within)"
    if heading:
        top.set_title(_heading(heading), y=_TITLE_Y)
    top.legend(loc="best")
    if show_inner:
        bottom = axes[1]
        right = bottom.twinx()  # u has its own scale (a valve in %, pressures in bar)
        styles = ["-", "-.", ":", (0, (5, 1, 1, 1, 1, 1))]
        S = result.stages
        for k, color in zip(ks, colors, strict=True):
            for i in range(1, S):
                bottom.plot(
                    t, _finite(result.y[i, row[k]]), color=color, linestyle=styles[(i - 1) % 4]
                )
            right.plot(t, _finite(result.u[row[k]]), color=color, linestyle="--")
        proxies = [
            Line2D([], [], color="gray", linestyle=styles[(i - 1) % 4],
                   label=f"y{i} ({'inner' if i == S - 1 else 'intermediate'} output)")
            for i in range(1, S)
        ]  # fmt: skip
        proxies.append(Line2D([], [], color="gray", linestyle="--", label="u (input)"))
        bottom.legend(handles=proxies, loc="best")
        idx = [row[k] for k in ks]
        for ax_, sig in ((bottom, result.y[1:, idx]), (right, result.u[idx])):
            sig = sig.reshape(-1, result.T + 1)
            early = _finite(sig[:, : max(2, (result.T + 1) // 10)])  # scale of the first tenth
            scale = float(np.nanmax(np.abs(early))) if np.any(np.isfinite(early)) else 1.0
            _symlog_if_exploded(ax_, scale, sig)
        bottom.set_ylabel(", ".join(f"y{i}" for i in range(1, S)))
        right.set_ylabel("u (dashed)")
    for a in axes:
        a.grid(True, alpha=0.4)
        a.set_xlim(0, result.T)
    axes[-1].set_xlabel("t (samples)")
    if ax is None:
        _place(fig, axes, twin=show_inner)
    return fig


def _symlog_if_exploded(ax: Axes, scale: float, y: np.ndarray) -> bool:
    """Symmetric log scale when ``y`` exceeds its expected ``scale`` a hundredfold (True)."""
    scale = max(float(scale), 1.0)
    peak = _finite(y)
    peak = float(np.nanmax(np.abs(peak))) if np.any(np.isfinite(peak)) else 0.0
    if peak > 100 * scale:
        ax.set_yscale("symlog", linthresh=scale, linscale=4)
        # Ticks at 0 and at ±10^d beyond the linear band, at most four decades a side.
        low, high = int(np.ceil(np.log10(scale))) + 1, int(np.ceil(np.log10(peak)))
        decades = np.arange(low, high + 1, max(1, int(np.ceil((high - low + 1) / 4))))
        ticks = [-(10.0**d) for d in decades[::-1]] + [0.0] + [10.0**d for d in decades]
        ax.yaxis.set_major_locator(FixedLocator(ticks))
        ax.yaxis.set_major_formatter(_PlainLogFormatter())
        ax.yaxis.set_minor_locator(NullLocator())
        return True
    return False


# --- files --------------------------------------------------------------------------


def save_figure(fig: Figure | SubFigure, path: str | Path, *, dpi: float = DPI) -> Path:
    """Write a figure to a PNG or SVG file, chosen by the suffix of ``path``.

    Parent directories are created. The figure is left open and no other figure is
    touched. An SVG carries no date and fixed element ids, so a figure drawn the same way
    gives the same file.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        A figure returned by a plot function (a sub-figure saves its parent).
    path : str or pathlib.Path
        Target file, ending in ``.png`` or ``.svg`` (any case).
    dpi : float, optional
        Resolution of a PNG, dots per inch.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    PlottingError
        If the suffix is neither ``.png`` nor ``.svg``, or ``dpi`` is not positive.
    """
    if isinstance(fig, SubFigure):
        fig = fig.figure
    if not isinstance(fig, Figure):
        raise ArgumentTypeError(f"fig must be a matplotlib Figure, got {type(fig).__name__}")
    if not isinstance(path, str | PathLike):
        raise ArgumentTypeError(f"path must be a file name, got {path!r}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise PlottingError(
            f"path must end in .png or .svg, got {path.name!r} (suffix {path.suffix!r})"
        )
    number = isinstance(dpi, int | float | np.integer | np.floating) and not isinstance(dpi, bool)
    if not (number and np.isfinite(float(dpi)) and 0 < dpi <= MAX_DPI):
        raise PlottingError(f"dpi must be a positive number, at most {MAX_DPI}, got {dpi!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        _save_png(fig, path, float(dpi))
        return path
    with rc_context({"svg.hashsalt": "cascade-ilc"}):  # fixed element ids in an SVG
        fig.savefig(path, format="svg", dpi=dpi, metadata={"Date": None})
    return path


def _save_png(fig: Figure, path: Path, dpi: float) -> None:
    """Render ``fig`` once with Agg at ``dpi`` and write it as a PNG.

    ``Figure.savefig`` draws a figure that has a layout engine twice: once (without
    rendering) to lay it out, then again with the engine off. Here the one Agg draw lays
    the figure out (the engine runs at the start of ``Figure.draw``) and renders it: the
    same positions and pixels, for about two thirds of the work (issue 10: the user's wait).
    The pixels are compressed at zlib level :data:`PNG_COMPRESSION` (a third of the time of
    matplotlib's level 6, for a file about a fifth larger).
    The figure keeps its own canvas and resolution; ``savefig.*`` settings of matplotlib's
    rcParams (a tight bounding box, another face colour) do not apply.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas, own_dpi = fig.canvas, fig.dpi
    try:
        fig.dpi = dpi
        FigureCanvasAgg(fig).print_png(path, pil_kwargs={"compress_level": PNG_COMPRESSION})
    finally:
        fig.dpi = own_dpi
        fig.set_canvas(canvas)


# --- analysis figures (docs/analysis.md) ----------------------------------------------------

#: Colours of the verdicts in a tuning map.
VERDICT_COLORS = {
    "converges": "tab:green",
    "marginal": "tab:olive",
    "diverges across batches": "tab:orange",
    "diverges in time": "tab:red",
    "invalid": "lightgray",
    "failed": "black",
}


def _check_kind(name: str, value: Any, kind: type) -> Any:
    if not isinstance(value, kind):
        raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    return value


def _unit_circle(ax: Axes) -> None:
    theta = np.linspace(0.0, 2.0 * np.pi, 361)
    ax.plot(np.cos(theta), np.sin(theta), color="gray", linewidth=1.0, linestyle="--")
    ax.axhline(0.0, color="gray", linewidth=0.5)
    ax.axvline(0.0, color="gray", linewidth=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("Re")
    ax.set_ylabel("Im")
    ax.grid(True, alpha=0.3)


def plot_poles(
    analysis: Any, *, ax: Sequence[Axes] | None = None, title: str | None = None
) -> Figure | SubFigure:
    """Within-batch poles and batch-to-batch eigenvalues against the unit circle.

    Not in the paper, whose Fig. 4 to Fig. 6 show only SAE and outputs: the left panel
    shows the poles of the within-batch closed loop (time direction), the right one the
    eigenvalues of the batch map ``Φ`` on its learned part (batch direction), with the
    invisible inputs and unlearned directions (eigenvalue 1) marked apart. A pole outside
    the circle on the left makes every batch diverge in time; an eigenvalue outside on
    the right makes the learning diverge across batches.

    Parameters
    ----------
    analysis : Analysis
        From :func:`cascade_ilc.analysis.analyze`.
    ax : sequence of two matplotlib Axes, optional
        Axes to draw into (left, right); a new figure when omitted.
    title : str, optional
        Figure title; ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into.
    """
    from .analysis import Analysis

    a = _check_kind("analysis", analysis, Analysis)
    if ax is None:
        fig = Figure(figsize=(FIGSIZE[0] * 1.5, FIGSIZE[1] * 1.2))
        axes = list(fig.subplots(1, 2))
    else:
        fig, axes = _new_axes(ax, 2)
    left, right = axes
    poles = a.time.poles
    _unit_circle(left)
    left.scatter(poles.real, poles.imag, marker="x", color="tab:blue", zorder=3)
    left.set_title(
        _heading(f"within a batch (t): max |pole| = {a.time.radius:.4g}", 40), y=_TITLE_Y
    )
    _unit_circle(right)
    ev = a.batch.eigenvalues
    finite = np.isfinite(ev)
    right.scatter(ev[finite].real, ev[finite].imag, s=8, color="tab:blue", label="learned part")
    hidden = len(a.batch.invisible_inputs) + len(a.batch.unlearned)
    if hidden:
        right.scatter(
            [1.0],
            [0.0],
            marker="s",
            facecolors="none",
            edgecolors="tab:red",
            s=60,
            label=f"invisible / unlearned ({hidden})",
        )
    right.set_title(
        _heading(f"across batches (k): spectral radius {a.batch.spectral_radius:.6g}", 40),
        y=_TITLE_Y,
    )
    right.legend(loc="lower left", fontsize="small")
    rho = a.batch.spectral_radius
    threshold = max(0.9, rho - 0.02) if np.isfinite(rho) else np.inf
    near = ev[finite & (np.abs(ev) > threshold)]
    if near.size:  # the eigenvalues that decide, magnified around the dominant one
        top = near[np.argmax(np.abs(near))]
        zoom = right.inset_axes((0.6, 0.6, 0.38, 0.38))
        span = max(1.2 * float(np.max(np.abs(near - top))), 3.0 * abs(abs(top) - 1.0), 1e-3)
        theta = np.angle(top) + np.linspace(-span, span, 201)
        zoom.plot(np.cos(theta), np.sin(theta), color="gray", linestyle="--", linewidth=1.0)
        zoom.scatter(near.real, near.imag, s=8, color="tab:blue")
        zoom.set_xlim(top.real - span, top.real + span)
        zoom.set_ylim(top.imag - span, top.imag + span)
        zoom.tick_params(labelsize="xx-small")
        zoom.text(0.03, 0.9, f"|λ| > {threshold:.4g}", transform=zoom.transAxes,
                  fontsize="x-small")  # fmt: skip
    heading = f"verdict: {a.verdict.kind}" if title is None else title
    heading = _heading(heading, 2 * TITLE_WIDTH) if heading else ""
    if ax is None:
        _place(fig, axes, columns=2, heading=heading)
    elif heading:
        fig.suptitle(heading)
    return fig


def plot_learning_gain(
    gains: Any, *, ax: Axes | None = None, title: str | None = None
) -> Figure | SubFigure:
    """Long-batch learning gain ``|G(ω)|`` against frequency: which frequencies grow.

    Not in the paper (Fig. 4 to Fig. 6 show SAE and outputs): for a long batch a
    sinusoid of frequency ``ω`` in the error is multiplied by ``G(ω)`` each batch. Above
    the dashed line at 1 it grows (shaded), below it is learned away. A learning filter
    multiplies ``G`` by its gain.

    Parameters
    ----------
    gains : LearningGain or mapping of str to LearningGain
        One curve, or several with their legend labels.
    ax : matplotlib.axes.Axes, optional
        Axes to draw into; a new figure when omitted.
    title : str, optional
        Axes title; by default ``"learning gain per batch"``; ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into.
    """
    from .analysis import LearningGain

    curves = dict(gains) if isinstance(gains, Mapping) else {"": gains}
    if not curves:
        raise PlottingError("gains must hold at least one LearningGain, got none")
    for name, g in curves.items():
        _check_kind(f"gains[{name!r}]" if name else "gains", g, LearningGain)
    fig, (axes,) = _new_axes(ax)
    bands = []
    for name, g in curves.items():
        (line,) = axes.plot(g.omega, _finite(g.magnitude), label=_plain_text(name) or None)
        for lo, hi in g.growing:
            axes.axvspan(lo, hi, color=line.get_color(), alpha=0.12, linewidth=0)
        if len(g.growing):
            what = f"{_plain_text(name)}: " if name else ""
            bands.append(Patch(color=line.get_color(), alpha=0.12, label=f"{what}|G| > 1, grows"))
    axes.axhline(1.0, color="black", linestyle="--", linewidth=1.0, label="|G| = 1")
    axes.set_xlim(0.0, np.pi)
    axes.set_xlabel("ω (rad/sample)")
    axes.set_ylabel("|G(ω)| (per batch)")
    axes.grid(True, alpha=0.4)
    axes.set_title(_heading("learning gain per batch" if title is None else title), y=_TITLE_Y)
    handles, _ = axes.get_legend_handles_labels()
    axes.legend(handles=handles + bands, loc="best", fontsize="small")
    if ax is None:
        _place(fig, [axes])
    return fig


def plot_sae_prediction(
    analysis: Any,
    result: SimulationResult | None = None,
    *,
    ax: Axes | None = None,
    log: bool | None = None,
    title: str | None = None,
) -> Figure | SubFigure:
    """Predicted SAE per batch and its limit, against a simulation.

    Complements the paper's Fig. 4 and Fig. 6 (SAE of a run): the line is the SAE (50) that
    the exact batch map predicts for every batch without noise, the dotted line its limit
    (when the learning converges), the markers the SAE of a simulated run.

    Parameters
    ----------
    analysis : Analysis
        From :func:`cascade_ilc.analysis.analyze`.
    result : SimulationResult, optional
        A run to compare with.
    ax : matplotlib.axes.Axes, optional
        Axes to draw into; a new figure when omitted.
    log : bool, optional
        Logarithmic SAE axis; by default when the values span over three decades.
    title : str, optional
        Axes title; by default the verdict; ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into.
    """
    from .analysis import Analysis

    a = _check_kind("analysis", analysis, Analysis)
    fig, (axes,) = _new_axes(ax)
    pred = a.batch.predicted_sae
    k = np.arange(1, pred.size + 1)
    axes.plot(k, _finite(pred), color="tab:blue", label="predicted (exact map, no noise)")
    values = [pred]
    if a.batch.sae_limit is not None:
        axes.axhline(
            a.batch.sae_limit,
            color="tab:green",
            linestyle=":",
            label=f"limit {a.batch.sae_limit:.6g}",
        )
    K = pred.size
    if result is not None:
        r = _check_result("result", result)
        axes.plot(
            np.arange(1, r.batches + 1),
            _finite(r.sae),
            "o",
            markersize=3,
            color="tab:orange",
            label=_plain_text(r.label) or "simulation",
        )
        values.append(r.sae)
        K = max(K, r.batches)
    if log is None:
        log = _wants_log(np.concatenate(values))
    axes.set_xlim(0.5, K + 0.5)
    if log:
        axes.set_yscale("log")
    axes.set_xlabel("batch k")
    axes.set_ylabel("SAE(k)")
    axes.grid(True, alpha=0.4)
    axes.legend(loc="best")
    axes.set_title(_heading(f"verdict: {a.verdict.kind}" if title is None else title), y=_TITLE_Y)
    if ax is None:
        _place(fig, [axes])
    return fig


def plot_tuning_map(tuning: Any, *, title: str | None = None) -> Figure:
    """Heat maps of a tuning grid: verdict, spectral radius, transient growth, SAE limit.

    Not in the paper (its Fig. 4 to Fig. 6 fix the weights of Table 1): four panels over
    the two design parameters of a :class:`~cascade_ilc.analysis.TuningMap`, with
    logarithmic colour scales for the transient growth and the SAE limit.

    Parameters
    ----------
    tuning : TuningMap
        From :func:`cascade_ilc.analysis.tuning_map`.
    title : str, optional
        Figure title; ``""`` for none.

    Returns
    -------
    matplotlib.figure.Figure
        A new figure.
    """
    from matplotlib.colors import BoundaryNorm, ListedColormap, LogNorm, TwoSlopeNorm
    from matplotlib.patches import Patch

    from .analysis import TuningMap

    tm = _check_kind("tuning", tuning, TuningMap)
    fig = Figure(figsize=(FIGSIZE[0] * 1.6, FIGSIZE[1] * 1.9))
    axes = fig.subplots(2, 2).ravel()
    nx, ny = tm.x_values.size, tm.y_values.size
    kinds = list(VERDICT_COLORS)
    codes = np.vectorize(kinds.index)(tm.verdict).astype(float)
    cmap = ListedColormap([VERDICT_COLORS[k] for k in kinds])
    axes[0].imshow(
        codes,
        origin="lower",
        aspect="auto",
        cmap=cmap,
        norm=BoundaryNorm(np.arange(len(kinds) + 1) - 0.5, len(kinds)),
    )
    present = [k for k in kinds if np.any(tm.verdict == k)]
    axes[0].legend(
        handles=[Patch(color=VERDICT_COLORS[k], label=k) for k in present],
        fontsize="x-small",
        loc="upper right",
    )
    axes[0].set_title("verdict", y=_TITLE_Y)
    panels = (
        (axes[1], tm.spectral_radius, "spectral radius of Φ (1 white, ≥ 2 dark red)", "around 1"),
        (axes[2], tm.transient_growth, "max_k ||Φ^k||", "log"),
        (axes[3], tm.sae_limit, "SAE limit (converging points)", "log"),
    )
    for ax, grid, name, scale in panels:
        data = np.where(np.isfinite(grid), grid, np.nan)
        positive = data[np.isfinite(data) & (data > 0)]
        norm, cmap = None, "viridis"
        if scale == "log" and positive.size and positive.max() > positive.min():
            norm = LogNorm(positive.min(), positive.max())
        if scale == "around 1" and np.any(np.isfinite(data)):
            # below 1 (blue) converges, above 1 (red) does not, whatever the spread
            # (values beyond 2 take the darkest red: how far beyond matters less)
            lo, hi = np.nanmin(data), np.nanmax(data)
            top = min(max(hi, 1 + 1e-3), 2.0)
            norm, cmap = TwoSlopeNorm(1.0, min(lo, 1 - 1e-3), top), "RdBu_r"
        ax.set_title(name, y=_TITLE_Y)
        if not np.any(np.isfinite(data)):
            ax.text(0.5, 0.5, "none", transform=ax.transAxes, ha="center", va="center")
            ax.imshow(np.zeros_like(data), origin="lower", aspect="auto", cmap="Greys", vmin=0,
                      vmax=1)  # fmt: skip
            continue
        image = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap, norm=norm)
        bar = fig.colorbar(image, ax=ax, shrink=0.85)
        if isinstance(norm, LogNorm):  # the same labels, without mathtext
            bar.ax.yaxis.set_major_formatter(_PlainLogFormatter())
            bar.ax.yaxis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False))
    for ax in axes:
        ax.set_xticks(range(nx), [f"{v:.3g}" for v in tm.x_values], fontsize="small")
        ax.set_yticks(range(ny), [f"{v:.3g}" for v in tm.y_values], fontsize="small")
        ax.set_xlabel(tm.x)
        ax.set_ylabel(tm.y)
    heading = f"tuning map over ({tm.x}, {tm.y})" if title is None else title
    _place(fig, axes, columns=2, heading=_heading(heading, 2 * TITLE_WIDTH) if heading else "",
           colorbar=True)  # fmt: skip
    return fig
