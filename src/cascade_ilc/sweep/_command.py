"""The ``cascade-ilc sweep`` command: run a sweep file, write and print the report."""

from __future__ import annotations

from pathlib import Path

from ..exceptions import CascadeILCError
from ._description import load_sweep
from ._output import _print_best, _table, _write
from ._run import _execute

__all__ = ["main_sweep"]


def main_sweep(
    path: str | Path, out: str | Path, *, workers: int | None = None, scheduler: str | None = None
) -> int:
    """``cascade-ilc sweep``: run a sweep file into ``out`` and report on it.

    Parameters
    ----------
    path : str or pathlib.Path
        The sweep file.
    out : str or pathlib.Path
        Directory of ``results.sqlite``, ``points.csv``, ``best.json`` and the figures.
    workers : int, optional
        Local worker processes (default: this process only).
    scheduler : str, optional
        Address of a running Dask scheduler.

    Returns
    -------
    int
        0 when every point is recorded, 1 when some are still missing, 2 on bad input.
    """
    import sys

    from ..cli import _error

    try:
        sweep = load_sweep(path)
        results = Path(out) / "results.sqlite"
        total = len(sweep.points())
        print(
            f"sweep {path}: {total} points x {len(sweep.plants)} plants x {sweep.noise_seeds} "
            f"noise seeds x {sweep.batches} batches ({sweep.source})",
            flush=True,
        )

        def progress(done: int, total: int) -> None:
            print(f"  {done}/{total} points", file=sys.stderr, flush=True)

        rep = _execute(sweep, results, workers, scheduler, progress)
        share = rep.busy / (rep.workers * rep.seconds) if rep.computed else 0.0
        print(
            f"computed {rep.computed} points in {rep.seconds:.1f} s (chunks of {rep.chunk}; "
            f"{rep.workers} workers busy {share:.0%} of the time), {rep.reused} already in "
            f"{results}; {rep.invalid} invalid or failed, {rep.missing} missing"
        )
        table = _table(results, sweep)
        files = _write(table, sweep, out)
        _print_best(table)
        print("wrote " + ", ".join(str(f) for f in files))
    except CascadeILCError as exc:
        return _error(exc)
    if rep.missing:
        print(
            f"cascade-ilc: {rep.missing} points could not be computed: {rep.error}", file=sys.stderr
        )
        return 1
    return 0
