"""The Panel app: Bokeh figures fed by a :class:`StoreWatcher`, updated in place.

Imported only by :func:`cascade_ilc.dashboard.serve` (it needs the ``dashboard``
extra). Each browser session gets its own watcher and a periodic callback; the plot
data come from :mod:`cascade_ilc.dashboard.data`.
"""

from __future__ import annotations

import html
from typing import Any

import numpy as np
import panel as pn
from bokeh.models import ColorBar, ColumnDataSource, HoverTool, LinearColorMapper
from bokeh.palettes import Category10_10, RdBu11
from bokeh.plotting import figure

from .data import (
    design_rows,
    error_heatmap,
    event_rows,
    last_batch,
    sae_series,
    timing_series,
)
from .watcher import StoreWatcher

#: Marker, colour and legend of each category of marked batches.
MARK_STYLE = {
    "aborted": ("x", "#d62728", "aborted"),
    "faulted": ("triangle", "#ff7f0e", "faulted"),
    "supervisor": ("diamond", "#9467bd", "supervisor action"),
}


def _table(rows: list[tuple[Any, ...]], header: tuple[str, ...], css: str) -> str:
    cells = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f'<table class="{css}"><tr>{cells}</tr>{body}</table>'


class Dashboard:
    """One browser session's page.

    Parameters
    ----------
    path : str
        The store.
    interval : int
        Milliseconds between polls.
    max_points : int
        Bound on the points of each series sent to the browser.
    """

    def __init__(self, path: str, interval: int = 1000, max_points: int = 2000):
        self.watcher = StoreWatcher(path)
        self.path = path
        self.max_points = max_points
        self.sent: dict[str, int] = {}  # points streamed per entry; -1: replaced whole
        self.status = pn.pane.HTML("", sizing_mode="stretch_width")
        self.sae_fig = figure(
            title="SAE (50) per batch",
            y_axis_type="log",
            height=340,
            sizing_mode="stretch_width",
            x_axis_label="batch k",
            y_axis_label="SAE",
            tools="pan,wheel_zoom,box_zoom,reset,save",
        )
        self.sources: dict[str, ColumnDataSource] = {}
        self.best = ColumnDataSource({"k": [], "sae": [], "entry": []}, name="best")
        self.marks = {
            cat: ColumnDataSource({"k": [], "sae": [], "entry": [], "reason": []}, name=cat)
            for cat in MARK_STYLE
        }
        self.sae_fig.scatter(
            "k",
            "sae",
            source=self.best,
            marker="star",
            size=16,
            color="gold",
            line_color="black",
            legend_label="best batch",
        )
        for cat, (marker, color, label) in MARK_STYLE.items():
            self.sae_fig.scatter(
                "k",
                "sae",
                source=self.marks[cat],
                marker=marker,
                size=13,
                line_width=3,
                color=color,
                legend_label=label,
            )
        self.sae_fig.add_tools(
            HoverTool(tooltips=[("batch", "@k"), ("SAE", "@sae"), ("", "@entry @reason")])
        )
        self.sae_fig.legend.location = "bottom_left"
        self.sae_fig.legend.click_policy = "hide"
        self.sae_fig.legend.background_fill_alpha = 0.6
        self.select = pn.widgets.Select(label="entry shown below", options=[])
        self.select.param.watch(lambda _: self.refresh_entry(), "value")
        self.design = pn.pane.HTML("", width=420)
        self.events = pn.pane.HTML("", sizing_mode="stretch_width")
        self.detail = pn.Column(sizing_mode="stretch_width")
        self.figs: dict[str, dict[str, Any]] = {}
        self.layout = pn.Column(
            pn.pane.HTML(f"<h2>cascade-ilc: {html.escape(str(path))}</h2>"),
            self.status,
            pn.Row(self.sae_fig, self.design, sizing_mode="stretch_width"),
            self.select,
            self.detail,
            pn.pane.HTML("<h3>Events (newest first)</h3>"),
            self.events,
            sizing_mode="stretch_width",
        )
        self.update()
        pn.state.add_periodic_callback(self.update, period=interval)
        pn.state.on_session_destroyed(lambda _ctx: self.watcher.close())

    # -- the SAE plot of every entry ----------------------------------------------------
    def _source(self, name: str) -> ColumnDataSource:
        if name not in self.sources:
            color = Category10_10[len(self.sources) % 10]
            src = ColumnDataSource({"k": [], "sae": []}, name=f"sae:{name}")
            self.sae_fig.line("k", "sae", source=src, color=color, legend_label=name)
            self.sae_fig.scatter("k", "sae", source=src, color=color, size=4)
            self.sources[name] = src
            self.sent[name] = 0
        return self.sources[name]

    def _update_sae(self) -> list[Any]:
        best: dict[str, list[Any]] = {"k": [], "sae": [], "entry": []}
        marks = {cat: {"k": [], "sae": [], "entry": [], "reason": []} for cat in MARK_STYLE}
        series = []
        for name, view in self.watcher.entries.items():
            src = self._source(name)
            s = sae_series(name, view.k, view.sae, self.watcher.marks, max_points=self.max_points)
            series.append(s)
            sent = self.sent[name]
            whole = s.batches == s.k.size  # not downsampled
            if whole and sent >= 0:  # append what the browser lacks
                if s.k.size > sent:
                    src.stream({"k": s.k[sent:], "sae": s.sae[sent:]})
                    self.sent[name] = s.k.size
            else:
                src.data = {"k": s.k, "sae": s.sae}
                self.sent[name] = -1
            if s.best_k is not None:
                best["k"].append(s.best_k)
                best["sae"].append(s.best_sae)
                best["entry"].append(name)
            for cat, (mk, value, reason) in s.marks.items():
                marks[cat]["k"].extend(mk.tolist())
                marks[cat]["sae"].extend(value.tolist())
                marks[cat]["entry"].extend([name] * mk.size)
                marks[cat]["reason"].extend(reason.tolist())
        self.best.data = best
        for cat, data in marks.items():
            if data["k"] != list(self.marks[cat].data["k"]):
                self.marks[cat].data = data
        return series

    def _update_status(self, series: list[Any]) -> None:
        w = self.watcher
        total = (w.campaign or {}).get("batches")
        rows = []
        for s in series:
            view = w.entries[s.name]
            last = f"{s.best_sae:.6g} at batch {s.best_k}" if s.best_k is not None else "-"
            counts = ", ".join(f"{len(m[0])} {cat}" for cat, m in s.marks.items() if len(m[0]))
            stopped = view.stopped
            state = (
                f"stopped at batch {stopped['k']}: {stopped['reason']}" if stopped else "running"
            )
            of = f" of {total}" if total else ""
            rows.append(
                f'<li><b>{html.escape(s.name)}</b>: batch <span class="batch-counter" '
                f'data-entry="{html.escape(s.name)}">{view.batches}</span>{of}; '
                f'<span class="sae-points">{s.k.size}</span> SAE points; best {last}; '
                f'<span class="marks">{html.escape(counts or "no marked batches")}</span>; '
                f'<span class="state">{html.escape(state)}</span></li>'
            )
        err = f'<p class="error">{html.escape(w.error)}</p>' if w.error else ""
        self.status.object = f"{err}<ul>{''.join(rows)}</ul><small>polls {w.polls}</small>"

    # -- the entry shown in detail -----------------------------------------------------
    def _figures(self, name: str) -> dict[str, Any]:
        if name in self.figs:
            return self.figs[name]
        view = self.watcher.entries[name]
        S = int(view.design.get("stages", 2))
        out = figure(
            title=f"{name}: last batch, outputs",
            height=300,
            sizing_mode="stretch_width",
            x_axis_label="t",
        )
        src_y = ColumnDataSource({"t": [], "ref": [], **{f"y{i}": [] for i in range(S)}})
        out.line("t", "ref", source=src_y, color="black", line_dash="dashed", legend_label="y_r")
        for i in range(S):
            out.line("t", f"y{i}", source=src_y, color=Category10_10[i % 10], legend_label=f"y{i}")
        inp = figure(
            title=f"{name}: last batch, input",
            height=300,
            sizing_mode="stretch_width",
            x_axis_label="t",
        )
        src_u = ColumnDataSource({"t": [], "u": [], "lo": [], "hi": []})
        inp.line("t", "u", source=src_u, color="#1f77b4", legend_label="u")
        inp.line("t", "lo", source=src_u, color="red", line_dash="dotted", legend_label="bounds")
        inp.line("t", "hi", source=src_u, color="red", line_dash="dotted")
        heat = figure(
            title=f"{name}: error y_r - y0",
            height=320,
            sizing_mode="stretch_width",
            x_axis_label="t",
            y_axis_label="batch k",
        )
        heat.y_range.flipped = True
        mapper = LinearColorMapper(palette=RdBu11, nan_color=(0, 0, 0, 0))
        src_h = ColumnDataSource(
            {"image": [], "x": [], "y": [], "dw": [], "dh": []}, name=f"heat:{name}"
        )
        heat.image("image", x="x", y="y", dw="dw", dh="dh", source=src_h, color_mapper=mapper)
        timing = figure(
            title=f"{name}: live control latency per batch",
            height=320,
            sizing_mode="stretch_width",
            x_axis_label="batch k",
        )
        src_t = ColumnDataSource({"k": [], "p50": [], "p99": [], "max": [], "misses": []})
        for key, color in (("p50", "#2ca02c"), ("p99", "#ff7f0e"), ("max", "#d62728")):
            timing.line("k", key, source=src_t, color=color, legend_label=key)
        misses = figure(title="deadline misses", height=320, width=300, x_axis_label="batch k")
        misses.vbar("k", top="misses", width=0.8, source=src_t, color="#d62728")
        heat.add_layout(ColorBar(color_mapper=mapper, title="y_r - y0"), "right")
        note = pn.pane.HTML("")
        live = pn.Row(timing, misses, sizing_mode="stretch_width", visible=False)
        figs = {
            "y": src_y,
            "u": src_u,
            "heat": src_h,
            "heat_fig": heat,
            "mapper": mapper,
            "timing": src_t,
            "note": note,
            "S": S,
            "live": live,
            "layout": pn.Column(
                pn.Row(out, inp, sizing_mode="stretch_width"),
                heat,
                note,
                live,
                sizing_mode="stretch_width",
            ),
        }
        self.figs[name] = figs
        return figs

    def refresh_entry(self) -> None:
        """Redraw the last batch, heat map and timing of the entry selected."""
        name = self.select.value
        if name not in self.watcher.entries:
            return
        view, figs = self.watcher.entries[name], self._figures(name)
        if self.detail.objects != [figs["layout"]]:
            self.detail.objects = [figs["layout"]]
        rows = design_rows(view.design)
        self.design.object = "<h3>Design in force</h3>" + _table(rows, ("", name), "design")
        if view.last is not None:
            _, y, u = view.last
            lb = last_batch(view.design, y, u, max_points=self.max_points)
            data = {"t": lb.t, "ref": lb.reference}
            data.update({f"y{i}": lb.outputs[i] for i in range(figs["S"])})
            figs["y"].data = data
            lo, hi = lb.bounds.get("u", (np.full(lb.t.size, np.nan),) * 2)
            figs["u"].data = {
                "t": lb.t,
                "u": lb.u,
                "lo": np.where(np.isfinite(lo), lo, np.nan),
                "hi": np.where(np.isfinite(hi), hi, np.nan),
            }
        seen, hm = list(view.seen), None
        if view.profile_k.size:  # the whole campaign, from the store's error profiles
            hm = error_heatmap(view.profile_k, view.profiles)
            width = float(view.edges[-1])  # the bins cover t = 0..T
            held = f"batches {view.profile_k[0]}..{view.profile_k[-1]} from the store"
            if hm.dk > 1:
                held += f" (a row per {hm.dk} batches)"
        elif seen:  # a store without profiles: the batches seen since the page opened
            hm = error_heatmap([s[0] for s in seen], [s[1] for s in seen])
            width = hm.image.shape[1] * hm.dt
            held = f"the last {len(seen)} batches seen since this page opened"
        if hm is not None:
            figs["heat_fig"].title.text = f"{name}: error y_r - y0, {held}"
            top = float(np.nanmax(np.abs(hm.image))) if np.isfinite(hm.image).any() else 1.0
            figs["mapper"].low, figs["mapper"].high = -top or -1.0, top or 1.0
            figs["heat"].data = {
                "image": [hm.image],
                "x": [0],
                "y": [hm.k0 - 0.5],  # row i centred on its first batch
                "dw": [width],
                "dh": [hm.image.shape[0] * hm.dk],
            }
        tm = timing_series(name, self.watcher.timing.get(name, ()), max_points=self.max_points)
        figs["timing"].data = {
            "k": tm.k,
            "p50": tm.p50,
            "p99": tm.p99,
            "max": tm.max,
            "misses": tm.misses,
        }
        figs["live"].visible = bool(tm.k.size)
        figs["note"].object = (
            f"latency in {html.escape(tm.unit)}; {int(tm.misses.sum())} deadline misses"
            if tm.k.size
            else "No timing events (live control records them, a simulated campaign does not)."
        )

    def update(self) -> None:
        """One poll: read what is new and push it to the page."""
        changed = self.watcher.poll()
        if not changed:
            if self.watcher.polls % 5 == 0:  # keep the poll count moving without redrawing
                self.status.object = self.status.object.rsplit("<small>", 1)[0] + (
                    f"<small>polls {self.watcher.polls}</small>"
                )
            return
        series = self._update_sae()
        names = list(self.watcher.entries)
        if self.select.options != names:
            self.select.options = names
            if self.select.value not in names and names:
                self.select.value = names[-1]
        self._update_status(series)
        self.events.object = _table(
            event_rows(list(self.watcher.recent), limit=30),
            ("id", "entry", "batch", "kind", "detail"),
            "events",
        )
        self.refresh_entry()


def app(path: str, *, interval: int = 1000, max_points: int = 2000) -> pn.Column:
    """A new session's page.

    Parameters
    ----------
    path : str
        The store.
    interval : int, optional
        Milliseconds between polls.
    max_points : int, optional
        Bound on the points of each series sent to the browser.

    Returns
    -------
    panel.Column
        The page.
    """
    return Dashboard(path, interval, max_points).layout
