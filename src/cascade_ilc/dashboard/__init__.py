"""An operator's view: a live dashboard of a learning store, in the browser.

``cascade-ilc dashboard --store learn.db`` (:func:`serve`) serves a page on
127.0.0.1 that follows a :class:`~cascade_ilc.store.LearningStore` while a campaign,
a resumed campaign or live control writes to it: the SAE (50) of every entry per
batch, the last batch against the reference and the bounds, the error as a heat map
over time and batch, the design in force, the events (aborted and faulted batches,
supervisor actions) and the per-cycle latency of live control. It reads the store
read-only and never holds a lock (:class:`~cascade_ilc.dashboard.watcher.StoreWatcher`).

The plot data are computed by the pure functions of :mod:`cascade_ilc.dashboard.data`;
the page (Panel and Bokeh, the ``dashboard`` extra) is imported only by :func:`serve`.
See docs/dashboard.md.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any

from .._arrays import integer
from ..exceptions import StoreError
from .data import (
    MARKS,
    Heatmap,
    LastBatch,
    SAESeries,
    Timing,
    design_rows,
    downsample,
    error_heatmap,
    event_rows,
    last_batch,
    sae_series,
    timing_series,
)
from .watcher import EntryView, StoreWatcher

__all__ = [
    "MARKS",
    "EntryView",
    "Heatmap",
    "LastBatch",
    "SAESeries",
    "StoreWatcher",
    "Timing",
    "design_rows",
    "downsample",
    "error_heatmap",
    "event_rows",
    "last_batch",
    "sae_series",
    "serve",
    "timing_series",
]


def serve(
    store: str | PathLike,
    *,
    port: int = 5006,
    bind: str = "127.0.0.1",
    interval: int = 1000,
    max_points: int = 2000,
    show: bool = False,
) -> None:
    """Serve the dashboard of a store until interrupted.

    Parameters
    ----------
    store : str or os.PathLike
        The learning store (opened read-only by each page).
    port : int, optional
        TCP port, 1..65535.
    bind : str, optional
        Address to listen on; 127.0.0.1 (this machine only) by default.
    interval : int, optional
        Milliseconds between two polls of the store (>= 100).
    max_points : int, optional
        Bound on the points of each series sent to the browser (>= 10).
    show : bool, optional
        Open a browser.

    Raises
    ------
    StoreError
        If ``store`` does not exist or an argument is out of range.
    ImportError
        If the ``dashboard`` extra (Panel, Bokeh) is not installed.
    """
    path = Path(store)
    if not path.is_file():
        raise StoreError(f"store {path} does not exist (start the campaign first)")
    for name, value, low in (("port", port, 1), ("interval", interval, 100)):
        integer(name, value, StoreError, minimum=low)
    if port > 65535:
        raise StoreError(f"port must be at most 65535, got {port}")
    integer("max_points", max_points, StoreError, minimum=10)
    try:
        import panel as pn

        from .app import app
    except ImportError as exc:
        raise ImportError(
            "the dashboard needs Panel and Bokeh: pip install 'cascade-ilc[dashboard]'"
        ) from exc

    def page() -> Any:
        return app(str(path), interval=interval, max_points=max_points)

    pn.serve(
        {"/": page},
        port=port,
        address=bind,
        show=show,
        title="cascade-ilc dashboard",
        websocket_origin=[f"{bind}:{port}", f"localhost:{port}", f"127.0.0.1:{port}"],
    )
