"""The ``cascade-ilc`` command: reproduce the paper's study, or run a scenario file.

``cascade-ilc reproduce --out DIR [--batches K] [--seed S]``
    Both solutions on the paper's scenario (section 5).
``cascade-ilc run SCENARIO.toml --out DIR [--batches K] [--seed S]``
    The same for a scenario file (format: :mod:`cascade_ilc.scenarios`).
``cascade-ilc analyze SCENARIO.toml --out DIR [--batches K]``
    Will it converge? The 2D analysis of every solution (:mod:`cascade_ilc.analysis`,
    docs/analysis.md): writes ``DIR/analysis.json`` and figures (poles, learning gain
    versus frequency, predicted SAE against a noise-free simulation, tuning maps) and
    prints each solution's verdict.
``cascade-ilc campaign SCENARIO.toml --store FILE --batches K [--seed S] [--solutions ...]``
    Run the scenario's solutions for ``K`` batches in all, batch by batch, with their
    learning kept in the SQLite store ``FILE`` (:mod:`cascade_ilc.campaign`); a store that
    already holds this campaign is continued.
``cascade-ilc resume --store FILE [--batches K]``
    Continue the campaign of a store after a crash or a restart, from its last complete
    batch, up to its number of batches (or ``K`` in all).
``cascade-ilc sweep SWEEP.toml --out DIR [--workers N | --scheduler tcp://HOST:PORT]``
    A sweep of design points over uncertain plants and noise (:mod:`cascade_ilc.sweep`,
    docs/sweep.md), in this process, on ``N`` local processes or on a Dask cluster;
    a rerun computes only the points missing from ``DIR/results.sqlite``.

``cascade-ilc machine-sim SCENARIO.toml --endpoint URL [--period P | --lockstep]``
    Serve the scenario's true process as a simulated OPC UA machine.
``cascade-ilc control SCENARIO.toml --endpoint URL --store FILE [--batches K]``
    Control a machine over OPC UA, learning into a store (:mod:`cascade_ilc.machine`,
    docs/real_machine.md); ``machine-cert`` makes a self-signed certificate for it.
``cascade-ilc identify DATA --out DIR [--orders auto|na,nb,delay ...] [--validate ...]``
    Identify every stage from recorded batches (:mod:`cascade_ilc.identification`,
    docs/identification.md): writes ``DIR/model.toml``, ``DIR/identification.json`` and
    figures; with ``--scenario FILE`` also ``DIR/scenario.toml``, that scenario with the
    identified model. ``analyze --uncertainty DIR/identification.json`` then analyses the
    design over plants drawn from the identified uncertainty.

``run`` and ``reproduce`` write ``DIR/results.json`` (SAE per batch, the settings and each
solution's verdict), ``DIR/signals.npz`` (``y0``, ``y1``, ..., ``u``, ``d0``, ``d1``, ... of
every solution as batch x time arrays, keyed ``<solution>_<signal>``, and the
``reference``) and figures, and print a table of SAE (50) per batch and the verdict of the
noise-free analysis beside the last SAE of each solution. ``campaign`` and ``resume`` print,
per solution, the batches complete and the SAE of the first, best and last of them
(docs/store.md).
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import gc
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import __version__
from ._progress import Progress
from .campaign import CampaignStatus, resume_campaign, run_campaign
from .design import Weights
from .engine import compiled_available
from .exceptions import CascadeILCError
from .scenarios import (
    SOLUTIONS,
    Scenario,
    load_scenario,
    make_controller,
    make_design,
    paper_scenario,
    run_scenario,
)
from .simulation import Disturbances, SimulationResult, simulate
from .store import LearningStore

if TYPE_CHECKING:  # the analysis (scipy.linalg) is imported by the commands that use it
    from .analysis import Analysis, Verdict

__all__ = ["main"]

#: Figure file names of ``reproduce``, after the paper's figures.
PAPER_FIGURES = {
    ("solution1", "sae"): ("fig4_solution1_sae.png", "cf. the paper's Fig. 4"),
    ("solution2", "outputs"): ("fig5_solution2_outputs.png", "cf. the paper's Fig. 5"),
    ("solution2", "sae"): ("fig6_solution2_sae.png", "cf. the paper's Fig. 6"),
}


def _parser() -> argparse.ArgumentParser:
    # long: the declaration of every subcommand and option, in --help order; flat on purpose
    p = argparse.ArgumentParser(
        prog="cascade-ilc",
        description="Cascade 2D model predictive iterative learning control for batch processes.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(cmd: argparse.ArgumentParser) -> None:
        cmd.add_argument(
            "--out", required=True, type=_directory, help="directory for results and figures"
        )
        cmd.add_argument("--batches", type=_at_least(1), help="number of batches K")
        cmd.add_argument("--seed", type=_at_least(0), help="seed of the non-repeatable noise")

    rep = sub.add_parser("reproduce", help="run both solutions on the paper's scenario (section 5)")
    common(rep)
    run = sub.add_parser("run", help="run the solutions of a scenario TOML file")
    run.add_argument("scenario", type=Path, help="scenario file (see examples/paper.toml)")
    common(run)
    ana = sub.add_parser(
        "analyze", help="will it converge? analyse the solutions of a scenario TOML file"
    )
    ana.add_argument("scenario", type=Path, help="scenario file (see examples/paper.toml)")
    ana.add_argument(
        "--out", required=True, type=_directory, help="directory for the report and figures"
    )
    ana.add_argument(
        "--batches",
        type=_at_least(1),
        default=ANALYZE_BATCHES,
        help=f"batches K of the transient and of the simulation (default {ANALYZE_BATCHES})",
    )
    ana.add_argument(
        "--uncertainty",
        type=Path,
        help="identification.json: also analyse Solution 2 over plants drawn from its covariance",
    )
    ana.add_argument(
        "--draws", type=_at_least(1), default=20, help="plants drawn for --uncertainty (default 20)"
    )
    camp = sub.add_parser(
        "campaign", help="run a scenario batch by batch with its learning kept in a store"
    )
    camp.add_argument("scenario", type=Path, help="scenario file (see examples/paper.toml)")
    camp.add_argument("--store", required=True, type=_store_file, help="SQLite store file")
    camp.add_argument(
        "--batches", required=True, type=_at_least(1), help="number of batches in all"
    )
    camp.add_argument("--seed", type=_at_least(0), help="seed of the non-repeatable noise")
    camp.add_argument("--solutions", nargs="+", choices=list(SOLUTIONS), help="solutions to run")
    res = sub.add_parser("resume", help="continue a campaign from its store")
    res.add_argument("--store", required=True, type=_store_file, help="SQLite store file")
    res.add_argument("--batches", type=_at_least(1), help="new number of batches in all")
    dash = sub.add_parser("dashboard", help="serve a live view of a store in the browser")
    dash.add_argument("--store", required=True, type=_store_file, help="SQLite store file")
    dash.add_argument("--port", type=_at_least(1), default=5006, help="TCP port (default 5006)")
    dash.add_argument(
        "--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1 only)"
    )
    dash.add_argument(
        "--interval", type=_at_least(100), default=1000, help="ms between polls (default 1000)"
    )
    # live control over OPC UA (cascade_ilc.machine, docs/real_machine.md)
    from .machine.commands import add_parsers as add_machine_parsers

    add_machine_parsers(sub, _at_least)
    swp = sub.add_parser("sweep", help="run a sweep of design points (docs/sweep.md)")
    swp.add_argument("sweep", type=Path, help="sweep file (see examples/sweeps/paper.toml)")
    swp.add_argument(
        "--out", required=True, type=_directory, help="directory for results.sqlite and figures"
    )
    where = swp.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_at_least(1), help="local worker processes")
    where.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://HOST:PORT)")
    idf = sub.add_parser("identify", help="identify the sub-processes from recorded batches")
    idf.add_argument("data", type=Path, help="recorded batches: .csv, .npz or a signals.npz")
    idf.add_argument("--out", required=True, type=_directory, help="directory for the model")
    idf.add_argument(
        "--orders", nargs="+", default=["auto"], help="auto, or na,nb,delay per stage (outer first)"
    )
    idf.add_argument("--validate", choices=["k-fold", "last"], default="k-fold")
    idf.add_argument("--criterion", choices=["bic", "aic", "lobo"], default="bic")
    idf.add_argument(
        "--disturbance",
        choices=["difference", "profile", "offset", "batch-offset", "none"],
        default="profile",
        help="handling of the repeatable disturbance (default profile, docs/identification.md)",
    )
    idf.add_argument(
        "--columns", help="CSV columns: batch=NAME,t=NAME,y0=NAME,...,u=NAME, or a TOML file"
    )
    idf.add_argument("--solution", help="the solution to read from a signals.npz")
    idf.add_argument(
        "--scenario", type=Path, help="also write DIR/scenario.toml: FILE with the identified model"
    )
    tun = sub.add_parser(
        "tune", help="choose Solution 2's horizons, weights and learning filter for a set of plants"
    )
    tun.add_argument("scenario", type=Path, help="scenario file (see examples/paper.toml)")
    tun.add_argument(
        "--uncertainty",
        required=True,
        help="relative ranges per stage, e.g. gain=0.2,tau=0.5 (static gain, dominant time "
        "constant), or an identification.json of `cascade-ilc identify` (its model and --draws "
        "plausible plants)",
    )
    tun.add_argument(
        "--grid",
        help="candidate designs: default (N-2..N+4, M in 1, 2, M, gamma x0.25, 1, 4), scenario "
        "(only the filter), or N=-2,0,2;M=1,0;gamma=0.25,1;beta=1 (N offsets, M values with 0 "
        "for the scenario's, factors)",
    )
    tun.add_argument(
        "--margin", type=float, default=0.01, help="admissible: spectral radius <= 1 - margin"
    )
    tun.add_argument("--workers", type=_at_least(1), help="local worker processes for the screen")
    tun.add_argument("--draws", type=_at_least(0), default=200, help="random plants (200)")
    tun.add_argument("--seed", type=_at_least(0), default=0, help="seed of the draws (0)")
    tun.add_argument(
        "--batches",
        type=_at_least(10),
        default=10_000,
        help="noise-free batches of the check on the whole set (10000)",
    )
    tun.add_argument("--out", required=True, type=_directory, help="directory for the result")
    return p


#: Default number of batches ``analyze`` predicts and simulates.
ANALYZE_BATCHES = 300


def _directory(text: str) -> Path:
    """An argparse type: a non-empty path."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a directory, got an empty path")
    return Path(text)


def _store_file(text: str) -> Path:
    """An argparse type: a non-empty file name."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a store file name, got an empty path")
    return Path(text)


def _at_least(minimum: int):
    """An argparse type: an integer ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` when omitted.

    Returns
    -------
    int
        0 on success, 2 on bad arguments, a bad scenario or an output that cannot be
        written.
    """
    args = _parser().parse_args(argv)
    from ._arrays import single_blas_thread

    # The analyses behind every command are many small dense problems: one BLAS thread is
    # faster than several that compete for two cores (and much faster on a loaded machine).
    # Set once for the process: the library's own calls, in any thread, find it on.
    try:
        with single_blas_thread:
            return _command(args)
    except KeyboardInterrupt:  # one line, not a traceback (the workers exit quietly)
        print("cascade-ilc: interrupted", file=sys.stderr)
        return 130


def _command(args: argparse.Namespace) -> int:
    if args.command in ("machine-sim", "control", "machine-cert"):
        from .machine.commands import run_command

        return run_command(args)
    if args.command in ("campaign", "resume"):
        return _campaign(args)
    if args.command == "dashboard":
        return _dashboard(args)
    if args.command == "sweep":
        from .sweep import main_sweep

        return main_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler)
    if args.command == "identify":
        return _identify(args)
    if args.command == "tune":
        from .tuning import tune_command

        return tune_command(args)
    try:
        scenario = paper_scenario() if args.command == "reproduce" else load_scenario(args.scenario)
        if args.command == "analyze":
            return _analyze(scenario, args)
        return _execute(scenario, args, paper=args.command == "reproduce")
    except CascadeILCError as exc:
        return _error(exc)
    except MemoryError:
        return _error(
            "not enough memory for this run (batches x (T + 1) samples of every signal are "
            "kept): reduce --batches or T"
        )


def _error(message: Any) -> int:
    """Print ``cascade-ilc: error: ...`` as one line on stderr (control characters escaped)."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message))
    print(f"cascade-ilc: error: {text}", file=sys.stderr)
    return 2


def _out_ready(out: Path) -> int | None:
    """Create ``--out`` and check that a file can be written in it, before any run."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = "it is a file, not a folder" if out.is_file() else exc.strerror or exc
        return _error(f"cannot create --out {out}: {why}")
    try:
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        return _error(f"cannot write to --out {out}: {exc.strerror or exc}")
    return None


def _caveat(scenario: Scenario) -> str | None:
    """Why an analysis verdict may not hold for this scenario's runs (constraints, faults)."""
    if scenario.constraints is None and scenario.faults is None:
        return None
    return (
        "note: the analysis is of the linear, unconstrained law; the scenario's constraints "
        "and fault policy are in the simulation only"
    )


def _campaign(args: argparse.Namespace) -> int:
    """``campaign`` and ``resume``: run batches into a store, then print where it stands."""
    bar = True  # a bar on a terminal, a line every few seconds otherwise (stderr)
    try:
        if args.command == "campaign":
            scenario = load_scenario(args.scenario)
            result = run_campaign(
                scenario,
                args.store,
                args.batches,
                seed=args.seed,
                solutions=args.solutions,
                progress=bar,
            )
        else:
            result = resume_campaign(args.store, batches=args.batches, progress=bar)
        _say(_campaign_table(result))
    except CascadeILCError as exc:
        return _error(exc)
    except KeyboardInterrupt:
        print(
            f"cascade-ilc: interrupted; the store keeps every complete batch: "
            f"cascade-ilc resume --store {args.store}",
            file=sys.stderr,
        )
        return 130
    return 0


def _dashboard(args: argparse.Namespace) -> int:
    """``dashboard``: serve the live view of a store until interrupted."""
    from .dashboard import serve

    try:
        serve(args.store, port=args.port, bind=args.bind, interval=args.interval)
    except (CascadeILCError, ImportError) as exc:
        return _error(exc)
    except KeyboardInterrupt:
        return 0
    return 0


def _campaign_table(result: CampaignStatus) -> str:
    """Per solution: batches complete, SAE (50) of the first, best and last of them."""
    w = max(16, *(len(key) + 2 for key in result.completed))
    lines = [
        f"store {result.store}: {result.ran} batch(es) run now, campaign of {result.batches}",
        "SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|, (50)",
        f"{'solution':<{w}}{'batches':>8}{'first':>14}{'best':>14}{'last':>14}",
    ]
    with LearningStore(result.store, create=False) as st:
        for key, done in result.completed.items():
            sae = st.history(key).sae
            cells = [_fmt(x) for x in (sae[0], sae.min(), sae[-1])] if sae.size else ["-"] * 3
            lines.append(f"{key:<{w}}{done:>8}" + "".join(f"{c:>14}" for c in cells))
    for key, reason in result.stopped.items():
        lines.append(f"{key}: stopped, {reason}")
    for ev in result.actions:  # the supervisor's actions (cascade_ilc.supervisor)
        lines.append(
            f"{ev.name}: supervisor {ev.kind} after batch {ev.k}: {ev.detail.get('reason')}"
        )
    return "\n".join(lines)


def _say(text: str) -> None:
    """Print to stdout; if it was closed (e.g. piped into ``head``), keep working silently."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        sys.stdout = open(os.devnull, "w")


def _execute(scenario: Scenario, args: argparse.Namespace, *, paper: bool) -> int:
    out: Path = args.out
    batches = scenario.batches if args.batches is None else args.batches
    seed = scenario.seed if args.seed is None else args.seed
    if (failed := _out_ready(out)) is not None:
        return failed
    _lighter_exit()
    with _collector_paused():
        compiled_available()  # numba's start, before the fork (see _workers)
    from concurrent.futures.process import BrokenProcessPool

    try:
        return _execute_with_workers(scenario, out, batches, seed, paper=paper)
    except BrokenProcessPool as exc:
        return _broken_pool(exc, "the figures and results.json were not all written")


def _execute_with_workers(
    scenario: Scenario, out: Path, batches: int, seed: int, *, paper: bool
) -> int:
    """:func:`_execute` once ``--out`` is ready: the runs, verdicts and figures in workers."""
    with _workers() as pool:  # the verdicts and the figures beside the runs and the signals
        pending = pool.submit(_verdicts, scenario, list(scenario.solutions))
        pool.submit(_import_plotting)  # while the runs go on
        with _collector_paused():
            results = run_scenario(scenario, batches=batches, seed=seed, progress=True)
        thin = {key: _drawn_part(res) for key, res in results.items()}
        drawn = pool.submit(_figures, thin, out, paper=paper, name=scenario.name)
        table = _table(results)
        try:
            verdicts, written = _write(
                scenario, results, out, pending, drawn, batches=batches, seed=seed
            )
        except OSError as exc:
            return _error(f"cannot write to --out {out}: {exc}")
    for note in scenario.notes:
        _say(f"note: {note}")
    _say(table)
    for key, res in results.items():
        for act in res.supervisor_actions:  # cascade_ilc.supervisor
            _say(f"{SOLUTIONS[key]}: supervisor {act.kind} after batch {act.k}: {act.reason}")
        if res.diverged_at is not None:
            k, t = res.diverged_at
            _say(f"{SOLUTIONS[key]}: diverged at batch {k}, t = {t} (stopped; later SAE is inf)")
    _say("verdict of the noise-free analysis (docs/analysis.md), beside the last SAE:")
    if (caveat := _caveat(scenario)) is not None:
        _say(caveat)
    for key, res in results.items():
        last = _fmt(res.sae[-1])
        _say(f"  {key}: SAE({res.batches}) = {last}: {verdicts[key].kind} ({verdicts[key].reason})")
        if verdicts[key].kind == "diverges across batches":
            _say(_RECOMMEND)
    for name in written:
        _say(f"wrote {out / name}")
    return 0


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """No cyclic garbage collection inside (as it was after): for numba's start.

    Loading numba and the cached kernels makes about a million objects and no garbage;
    the collections they set off scan them again and again (about 0.2 s of CPU of
    ``run``, issue 10).
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _lighter_exit() -> None:
    """At this process's exit, freeze the heap before the interpreter's last collections.

    The interpreter's teardown collects garbage several times; with numba loaded each
    collection scans its million objects (about 0.5 s of CPU, and more than a second of
    waiting on a loaded machine, issue 10). :func:`gc.freeze` at exit (an :mod:`atexit`
    handler: after the command has written and closed every file, before the teardown)
    hides them from those collections; the modules are still cleared and their objects
    freed as usual. Only objects in reference cycles are then left to the operating
    system, their finalizers not run, which Python does not promise at exit anyway
    (every file of the command is closed before). Registered once, however many calls.
    """
    atexit.unregister(gc.freeze)
    atexit.register(gc.freeze)


def _workers() -> Executor:
    """Where :func:`_execute` computes the verdicts and draws the figures while it runs.

    Two forked processes where forking is safe (:func:`_forked_pool`), else two threads.
    The verdicts are 1.5-3 s of CPU for the paper's Solution 2, the figures about 1 s of
    matplotlib's import and 2 s of drawing: in processes they run on both cores beside
    the runs (issue 10: the user's wait). Forked at the first task, after numba's start
    in this process (:func:`_execute`): a worker that uses numba (the verdicts'
    long-run chain) inherits it instead of starting it again (about 1 s of CPU).
    """
    return _forked_pool(2) or ThreadPoolExecutor(max_workers=2)


def _may_fork() -> bool:
    """Whether forking this process is safe: Linux, and no thread but this one.

    A fork copies locks that other threads may hold (and macOS's system libraries refuse
    work after a fork), so a ``cli.main`` called from a threaded program (a notebook, an
    application embedding it) gets threads or one process instead.
    """
    import threading

    return sys.platform.startswith("linux") and threading.active_count() == 1


def _forked_pool(workers: int) -> Executor | None:
    """``workers`` forked processes (:func:`_may_fork`), or ``None`` where forking is not safe.

    A fork inherits this process's BLAS thread limit (:func:`main` sets it first). On
    Ctrl-C each worker exits at once and silently (:func:`_worker_start`): the command
    prints one line.
    """
    if not _may_fork():
        return None
    import multiprocessing  # here: importing the CLI stays light
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("fork")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_start)


def _worker_start() -> None:
    """A pool worker's start: Ctrl-C (SIGINT, sent to the whole process group) ends it quietly."""
    import signal

    signal.signal(signal.SIGINT, lambda *_: os._exit(130))


def _broken_pool(exc: BaseException, lost: str = "analysis.json was not written") -> int:
    """The error of a pool whose worker died (killed, out of memory, a crash)."""
    return _error(
        f"a worker process stopped abruptly (killed, out of memory, or crashed): {exc} "
        f"{lost}; run the command again"
    )


def _drawn_part(res: SimulationResult) -> SimulationResult:
    """What :func:`_figures` reads of ``res``, a few kilobytes to hand to a worker.

    Every index, and the signals of batches 1, 2, 3 and the last (``plot_outputs``'
    default) instead of 32 MB of signals for 2000 batches of the paper's scenario.
    """
    K = res.batches
    rows = sorted({1, 2, 3, K} & set(res.kept.tolist()))  # run_scenario keeps every batch
    j = np.searchsorted(res.kept, rows)
    return SimulationResult(
        label=res.label,
        reference=res.reference,
        y=res.y[:, j],
        u=res.u[j],
        d=res.d[:, j],
        diverged_at=res.diverged_at,
        kept=np.array(rows),
        sae=res.sae,
        rmse=res.rmse,
    )


def _import_plotting() -> None:
    """Import matplotlib's parts for :func:`_figures` (in a worker, ahead of the figures)."""
    from . import plotting  # noqa: F401


def _write(
    scenario: Scenario,
    results: dict[str, SimulationResult],
    out: Path,
    verdicts: Future,
    figures: Future,
    *,
    batches: int,
    seed: int,
) -> tuple[dict[str, Verdict], list[str]]:
    """Write the signals and the report; return the verdicts and the file names.

    ``verdicts`` and ``figures`` give :func:`_verdicts` and :func:`_figures` (started in
    the workers of :func:`_workers`); all but what they give is ready before they are
    awaited.
    """
    _write_signals(scenario, results, out)
    report = _report(scenario, results, batches=batches, seed=seed, figures=[])
    report["figures"] = files = figures.result()
    found = verdicts.result()
    for key, v in found.items():
        report["solutions"][key]["verdict"] = v.to_dict()
    (out / "results.json").write_text(
        json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    return found, ["results.json", "signals.npz", *files]


def _write_signals(scenario: Scenario, results: dict[str, SimulationResult], out: Path) -> None:
    """``signals.npz``: every solution's signals as batch x time arrays (uncompressed)."""
    signals = {}
    for key, res in results.items():
        signals[f"{key}_u"] = res.u
        for i in range(res.stages):
            signals[f"{key}_y{i}"] = res.y[i]
            signals[f"{key}_d{i}"] = res.d[i]
    np.savez(out / "signals.npz", reference=scenario.reference, **signals)


def _table(results: dict[str, SimulationResult]) -> str:
    keys = list(results)
    width = max(14, *(len(k) + 2 for k in keys))
    head = "batch " + "".join(f"{k:>{width}}" for k in keys)
    lines = ["SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|, (50)", head]
    for j in range(next(iter(results.values())).batches):
        row = "".join(f"{_fmt(results[k].sae[j]):>{width}}" for k in keys)
        lines.append(f"{j + 1:>5} {row}")
    return "\n".join(lines)


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "diverged"
    return f"{x:.4g}" if abs(x) >= 1e6 else f"{x:.2f}"


def _figures(
    results: dict[str, SimulationResult], out: Path, *, paper: bool, name: str
) -> list[str]:
    """Draw and save every figure, titled with the scenario (and the paper's figure)."""
    from .plotting import plot_outputs, plot_sae, plot_sae_comparison, save_figure  # matplotlib

    files = []
    for key, res in results.items():
        for kind in ("sae", "outputs"):
            file, cite = PAPER_FIGURES.get((key, kind), ("", "")) if paper else ("", "")
            what = "SAE per batch" if kind == "sae" else "outputs"
            title = f"{name}: {res.label}, {what}" + (f" ({cite})" if cite else "")
            if kind == "sae":
                fig = plot_sae(res, title=title, log=_exploded(res))
            else:
                fig = plot_outputs(res, title=title, show_inner=True)
            files.append(save_figure(fig, out / (file or f"{key}_{kind}.png")).name)
    if len(results) > 1:
        fig = plot_sae_comparison(list(results.values()), title=f"{name}: SAE per batch")
        files.append(save_figure(fig, out / "sae_comparison.png").name)
        bounded = [r for r in results.values() if not _exploded(r)]
        if 1 < len(bounded) < len(results):  # the exploded ones hide the others' differences
            fig = plot_sae_comparison(bounded, title=f"{name}: SAE per batch, solutions below 1e6")
            files.append(save_figure(fig, out / "sae_comparison_bounded.png").name)
    return files


def _exploded(res: SimulationResult) -> bool | None:
    """Log scale for an SAE that exploded (over 1e6); otherwise let the plot decide."""
    return True if np.nanmax(res.sae) > 1e6 else None


def _finite_list(values: Any) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def _report(
    scenario: Scenario,
    results: dict[str, SimulationResult],
    *,
    batches: int,
    seed: int,
    figures: list[str],
) -> dict[str, Any]:
    settings = scenario.to_dict()
    settings.update(batches=batches, seed=seed)
    solutions = {}
    for key, res in results.items():
        w = scenario.baseline if key == "solution1" else scenario.design
        solutions[key] = {
            "name": res.label,
            "design": {
                "N": w.N,
                "M": w.M,
                "alpha": w.alpha.tolist(),
                "beta": w.beta.tolist() if key != "solution1" else None,
                "gamma": w.gamma.tolist(),
            },
            "sae": _finite_list(res.sae),
            "rmse": _finite_list(res.rmse),
            "iae": _finite_list(res.iae),
            "diverged_at": None
            if res.diverged_at is None
            else {"batch": res.diverged_at[0], "t": res.diverged_at[1]},
        }
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "notes": list(scenario.notes),
        "sae_definition": "SAE(k) = sum_{t=1..T} |y_r(t) - y0(t, k)|, (50); null where diverged",
        "settings": settings,
        "solutions": solutions,
        "figures": figures,
    }


#: Printed beside a verdict that diverges.
_RECOMMEND = (
    "  recommendation: do not leave it running as it is: `cascade-ilc tune SCENARIO "
    "--uncertainty gain=0.2,tau=0.5 --out DIR` chooses horizons, weights and a learning filter "
    "for which every plant of the set converges ([design]), and a [supervisor] table watches the "
    "batches (docs/supervisor.md)"
)

#: The transient behind a verdict of ``reproduce`` and ``run`` covers this many batches.
VERDICT_BATCHES = 100


def _verdicts(scenario: Scenario, keys: list[str]) -> dict[str, Verdict]:
    """The verdict of each solution (the two forms of Solution 2 share theirs).

    The transient behind it covers :data:`VERDICT_BATCHES` batches, whatever the run's
    length: the verdict is about the learning.
    """
    from .analysis import analyze_scenario

    out: dict[str, Verdict] = {}
    K = VERDICT_BATCHES
    with Progress(len(keys), "verdicts", unit="solution") as bar:
        for key in keys:
            base = "solution2" if key == "solution2-loops" else key
            if base not in out:
                out[base] = analyze_scenario(scenario, base, batches=K).verdict
            out[key] = out[base]
            bar.update()
    return {key: out[key] for key in keys}


def _analyze(scenario: Scenario, args: argparse.Namespace) -> int:
    """``cascade-ilc analyze``: the report, the figures and the verdicts."""
    from .analysis import analyze_scenario

    out: Path = args.out
    if (failed := _out_ready(out)) is not None:
        return failed
    K = args.batches
    keys = [k for k in scenario.solutions if k != "solution2-loops"]
    if "solution2-loops" in scenario.solutions and "solution2" not in keys:
        keys.append("solution2")
    work = {
        "analysis": lambda key: analyze_scenario(scenario, key, batches=K),
        "noise-free run": lambda key: _noise_free_run(scenario, key, K),
        "largest perturbation": lambda key: _margin(scenario, key),
    }
    from concurrent.futures.process import BrokenProcessPool

    start = time.monotonic()
    try:
        done, names, count = _analysis_steps(scenario, keys, work, out, start)
        analyses, runs, margins, maps = (done[what] for what in done)
        _stage(f"step {count}/{count}: analysis.json", start)
    except OSError as exc:
        return _error(f"cannot write to --out {out}: {exc}")
    except BrokenProcessPool as exc:
        return _broken_pool(exc)
    files = _figure_order(analyses, maps, names)
    report = {
        "scenario": scenario.name,
        "description": scenario.description,
        "notes": list(scenario.notes),
        "batches": K,
        "method": "docs/analysis.md: the exact batch-to-batch map of the noise-free loop",
        "solutions": {},
    }
    try:
        for key, a in analyses.items():
            entry = a.to_dict()
            entry["name"] = SOLUTIONS[key]
            entry["simulated_sae"] = _finite_list(runs[key].sae)
            entry["tuning_maps"] = {name: m.to_dict() for name, m in maps[key].items()}
            entry["largest_perturbation"] = margins[key]
            report["solutions"][key] = entry
        report["figures"] = files
        if args.uncertainty is not None:
            report["uncertainty"] = _uncertainty(scenario, args.uncertainty, args.draws)
        (out / "analysis.json").write_text(
            json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
    except OSError as exc:
        return _error(f"cannot write to --out {out}: {exc}")
    _say_analysis(scenario, analyses, runs, maps, margins)
    if "uncertainty" in report:
        _say(_uncertainty_lines(report["uncertainty"]))
    for name in ["analysis.json", *files]:
        _say(f"wrote {out / name}")
    return 0


def _analysis_figures(scenario: Scenario, analyses: dict, runs: dict, out: Path) -> dict:
    """The analyses' figures, saved in ``out``: ``{stem: file name}`` (OSError if not writable)."""
    from .plotting import plot_learning_gain, plot_poles, plot_sae_prediction  # matplotlib

    figs = {}
    for key, a in analyses.items():
        label = SOLUTIONS[key]
        figs[f"{key}_poles"] = plot_poles(a, title=f"{scenario.name}: {label}: {a.verdict.kind}")
        figs[f"{key}_learning_gain"] = plot_learning_gain(
            a.frequency, title=f"{scenario.name}: {label}: learning gain per batch"
        )
        figs[f"{key}_sae_prediction"] = plot_sae_prediction(
            a, runs[key], title=f"{scenario.name}: {label}: SAE, predicted and simulated"
        )
    if len(analyses) > 1:
        figs["learning_gain"] = plot_learning_gain(
            {SOLUTIONS[k]: a.frequency for k, a in analyses.items()},
            title=f"{scenario.name}: learning gain per batch",
        )
    return _saved(figs, out)


def _map_figures(scenario: Scenario, maps: dict, out: Path) -> dict:
    """The tuning maps' figures, saved in ``out``: ``{stem: file name}``."""
    from .plotting import plot_tuning_map

    figs = {
        f"{key}_tuning_{name}": plot_tuning_map(m, title=f"{scenario.name}: {SOLUTIONS[key]}")
        for key, ms in maps.items()
        for name, m in ms.items()
    }
    return _saved(figs, out)


def _saved(figs: dict, out: Path) -> dict:
    from .plotting import save_figure

    return {stem: save_figure(fig, out / f"{stem}.png").name for stem, fig in figs.items()}


def _figure_order(analyses: dict, maps: dict, names: dict) -> list[str]:
    """``analyze``'s figure files in their order: per solution, then the joint one."""
    kinds = ["poles", "learning_gain", "sae_prediction"]
    stems = [
        f"{k}_{kind}" for k in analyses for kind in [*kinds, *(f"tuning_{n}" for n in maps[k])]
    ]
    return [names[s] for s in [*stems, "learning_gain"] if s in names]


def _say_analysis(
    scenario: Scenario, analyses: dict, runs: dict, maps: dict, margins: dict
) -> None:
    """``analyze``'s lines on stdout: the notes, the caveat, the verdicts, failed map points."""
    for note in scenario.notes:
        _say(f"note: {note}")
    if (caveat := _caveat(scenario)) is not None:
        _say(caveat)
    for key, a in analyses.items():
        _say(_verdict_lines(SOLUTIONS[key], a, runs[key], margins[key]))
        for name, m in maps[key].items():
            for y, x, error in m.failures:  # one point never takes down the command
                _say(
                    f"  note: tuning map {name}: the point {m.y} = {y:g}, {m.x} = {x:g} failed "
                    f"numerically and is marked 'failed' ({error})"
                )


def _stage(text: str, start: float) -> None:
    """One progress line per stage of ``analyze``, on stderr, with the time since ``start``."""
    try:
        print(f"analyze: {text} ({time.monotonic() - start:.1f} s)", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # a closed stderr stops the lines, not the analysis
        pass


def _verdict_lines(label: str, a: Analysis, run: SimulationResult, margin: float | None) -> str:
    v, b = a.verdict, a.batch
    lines = [
        f"{label}: {v.kind.upper()}",
        f"  {v.reason}",
        f"  within a batch: max |pole| = {a.time.radius:.6g}",
        f"  across batches: spectral radius {b.spectral_radius:.8g} "
        f"(±{b.spectral_radius_error:.1g}), ||Φ|| = {b.norm:.4g}, "
        f"max_k ||Φ^k|| = {b.transient_growth:.4g} (k = {b.peak_batch} of {v.batches})",
        f"  long run: growth rate {v.growth_rate:.10g} per batch in [{v.growth_rate_low:.10g}, "
        f"{v.growth_rate_high:.10g}] ({v.precision or 'n/a'}); max ||Φ^k|| over all batches "
        f"{v.worst_transient:.4g} (k = {v.worst_transient_batch})",
        f"  long batches: max learning gain {a.frequency.peak:.5g} at ω = "
        f"{a.frequency.peak_frequency:.3g} rad/sample",
        f"  modes left out: {len(b.invisible_inputs)} invisible input(s), "
        f"{len(b.unlearned)} unlearned direction(s)",
        f"  SAE: predicted {_fmt(b.predicted_sae[-1])} and simulated {_fmt(run.sae[-1])} at batch "
        f"{b.predicted_sae.size}; limit "
        + (f"{b.sae_limit:.6g}" if b.sae_limit is not None else "none (does not converge)"),
    ]
    if v.kind.startswith("diverges"):
        lines.append(_RECOMMEND)
    if margin is not None and margin > 0:
        lines.append(f"  converges for every plant within ±{margin:.3g} of the model (sampled)")
    elif margin is not None:
        lines.append("  does not converge even on the exact model")
    return "\n".join(lines)


def _noise_free_run(scenario: Scenario, key: str, K: int) -> SimulationResult:
    """The solution against the plant with only the repeatable disturbances."""
    d = np.stack([_repeatable(spec, scenario.T) for spec in scenario.disturbances])
    return simulate(  # compiled where the engine applies: the same numbers as the controller's
        make_controller(scenario, key),
        scenario.plant,
        Disturbances(list(d), batches=K),
        label="simulation, no noise",
    )


def _repeatable(spec: Any, T: int) -> np.ndarray:
    row = spec.repeatable(T)
    if spec.values is not None and spec.values.ndim == 1:
        row = row + spec.values
    return row


def _analysis_steps(
    scenario: Scenario, keys: list[str], work: dict, out: Path, start: float
) -> tuple[dict[str, dict[str, Any]], dict, int]:
    """``work`` for every solution, the analyses' figures, then the tuning maps.

    Returns ``{what: {key: result}}``, the figures' ``{stem: file name}`` and the count of
    steps (with the last one, left to the caller). The tuning maps (most of the time)
    start first, in the background on a process per core (:func:`_analysis_pool`), and the
    other steps run here meanwhile; each step prints its line when it starts here (a
    map's when its result is awaited). A solution's map figures are drawn here once its
    maps are in, while the pool computes the next solution's.
    """
    from ._executor import workers_of

    pool = _analysis_pool()
    jobs = {key: _tuning_jobs(scenario, key) for key in keys}
    # a thread per map hands all its points to the pool at once: every map's points are
    # queued from the start, no worker waits for the last point of another map
    count = sum(len(j) for j in jobs.values())
    background = ThreadPoolExecutor(max(count, 1)) if pool is not None else None
    if pool is not None:
        _stage(f"tuning maps on {workers_of(pool)} processes, beside the steps below", start)
    maps = (
        {
            key: {name: background.submit(_tuning_map, job, pool) for name, job in j.items()}
            for key, j in jobs.items()
        }
        if pool
        else {}
    )
    steps = [(key, what) for key in keys for what in work]
    steps += [("", "figures of the analyses"), *((k, "tuning maps and figures") for k in keys)]
    done: dict[str, dict[str, Any]] = {what: {} for what in [*work, "tuning maps"]}
    names: dict[str, str] = {}
    try:
        for i, (key, what) in enumerate(steps):
            _stage(f"step {i + 1}/{len(steps) + 1}: {key + ': ' if key else ''}{what}", start)
            if what in work:
                done[what][key] = work[what](key)
            elif key:
                done["tuning maps"][key] = {
                    name: maps[key][name].result() if maps else _tuning_map(job)
                    for name, job in jobs[key].items()
                }
                names.update(_map_figures(scenario, {key: done["tuning maps"][key]}, out))
            else:  # while the maps finish
                figs = _analysis_figures(scenario, done["analysis"], done["noise-free run"], out)
                names.update(figs)
    finally:
        if pool is not None:  # on an error here, the maps' pending points are dropped
            pool.shutdown(cancel_futures=True)
            background.shutdown(cancel_futures=True)
    return done, names, len(steps) + 1


def _analysis_pool() -> Executor | None:
    """A process per core, at most 4, for ``analyze``'s tuning maps (None: one core).

    Forked where that is safe (:func:`_forked_pool`; the analysis is loaded already),
    one BLAS thread each. The points are independent: the same numbers as in this process.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if (cores or 1) < 2:
        return None
    pool = _forked_pool(min(cores, 4))
    if pool is not None:
        pool.submit(int).result()  # every worker is forked now, before any thread starts here
    return pool


def _tuning_jobs(scenario: Scenario, key: str) -> dict[str, dict[str, Any]]:
    """Tuning maps around the scenario's design: (N, M), and for Solution 2 (cut-off, γ).

    ``{name: the arguments of tuning_map}``, for :func:`_tuning_map`.
    """
    w = scenario.baseline if key == "solution1" else scenario.design
    solution = "solution1" if key == "solution1" else "solution2"
    model, observed = scenario.model, None
    if key == "solution2-two-stage":  # the design make_design builds for this key
        observed = (0, scenario.stages - 1)
        model = scenario.model.observed(observed)
        w = Weights(w.N, w.M, w.alpha, w.betas(scenario.stages - 1)[-1], w.gamma)
    N = sorted({max(1, w.N - 3), w.N, w.N + 3, 2 * w.N, 3 * w.N, 4 * w.N})
    grids = {"N_M": (("N", N), ("M", [1, 2, 3, 4]))}
    if solution == "solution2":
        gamma = float(np.mean(w.gamma)) * np.array([0.1, 0.3, 1.0, 3.0, 10.0])
        grids["cutoff_gamma"] = (("cutoff", [0.3, 0.6, 1.0, 1.5, 2.0, 2.5]), ("gamma", gamma))
    lf = scenario.learning_filter if solution == "solution2" else None
    return {
        name: {
            "model": model,
            "plant": scenario.plant,
            "reference": scenario.reference,
            "disturbances": scenario.disturbances,
            "weights": w,
            "x": x,
            "y": y,
            "solution": solution,
            "learning_filter": lf,
            "batches": 20,
            "observed": observed,
        }
        for name, (x, y) in grids.items()
    }


def _tuning_map(job: dict[str, Any], executor: Any = None) -> Any:
    """One map of :func:`_tuning_jobs`, its points on ``executor`` when one is given."""
    from .analysis import tuning_map

    return tuning_map(**job, executor=executor)


def _margin(scenario: Scenario, key: str) -> float | None:
    """Largest relative perturbation of the model for which every sampled plant converges."""
    from .analysis import largest_perturbation

    design = make_design(scenario, key)
    observed = (0, scenario.stages - 1) if key == "solution2-two-stage" else None
    try:
        return largest_perturbation(
            design, scenario.model, scenario.reference, scenario.disturbances,
            samples=8, seed=scenario.seed, p_max=1.0, tol=0.01, observed=observed,
        )  # fmt: skip
    except CascadeILCError:
        return None


def _uncertainty(scenario: Scenario, path: Path, draws: int) -> dict[str, Any]:
    """Solution 2 over plants drawn from an identification's covariance."""
    from .identification import Identification, assess_uncertainty, plausible_plants

    ident = Identification.load(path)
    plants = plausible_plants(ident, draws, seed=scenario.seed)
    design = make_design(scenario, "solution2")
    rep = assess_uncertainty(design, plants, scenario.reference, scenario.disturbances)
    return {"identification": str(path), **rep.to_dict()}


def _uncertainty_lines(u: dict[str, Any]) -> str:
    lf = u["learning_filter"]
    lines = [
        f"Solution 2 over {u['plants']} plants plausible after {u['identification']} "
        f"(the identified model and {u['plants'] - 1} stable draws; "
        f"{u['rejected_unstable_draws']} unstable draws rejected):",
        f"  converges for {100 * u['share_converging']:.1f} % of them; worst plant "
        f"#{u['worst_plant']}, spectral radius {u['worst_spectral_radius']:.8g}",
    ]
    if u["share_converging"] < 1:
        lines.append(
            "  no learning filter found that makes all converge"
            if lf is None
            else f"  the learning filter cut-off {lf['cutoff']:.4g} rad/sample (order "
            f"{lf['order']}) makes {100 * u['share_converging_with_filter']:.1f} % converge"
        )
    return "\n".join(lines)


def _identify(args: argparse.Namespace) -> int:
    """``cascade-ilc identify``: read the batches, fit every stage, write the model."""
    from .identification import identify, read_batches, scenario_toml, write_identification

    try:
        data = read_batches(args.data, columns=_column_map(args.columns), solution=args.solution)
        orders: Any = "auto"
        if args.orders != ["auto"]:
            orders = [o if o == "auto" else tuple(_ints(o)) for o in args.orders]
        ident = identify(
            data, orders=orders, disturbance=args.disturbance, criterion=args.criterion,
            validate=args.validate,
        )  # fmt: skip
        scenario_text = None
        if args.scenario is not None:
            note = f"Design model identified from {args.data.name} (cascade-ilc identify)."
            scenario_text = scenario_toml(load_scenario(args.scenario), ident.model, note=note)
        written = write_identification(ident, data, args.out)
        if scenario_text is not None:
            (args.out / "scenario.toml").write_text(scenario_text, encoding="utf-8")
            written.append("scenario.toml")
    except CascadeILCError as exc:
        return _error(exc)
    except OSError as exc:
        return _error(f"cannot write to --out {args.out}: {exc}")
    from .identification import fit_table

    _say(f"{len(data.records)} batches from {args.data}; disturbance handling {args.disturbance}")
    _say(fit_table(ident))
    for name in written:
        _say(f"wrote {args.out / name}")
    return 0


def _ints(text: str) -> list[int]:
    from .identification import IdentificationError

    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise IdentificationError(
            f"--orders takes 'auto' or na,nb,delay per stage, got {text!r}"
        ) from None


def _column_map(text: str | None) -> dict[str, str] | None:
    """``--columns``: ``role=name`` pairs, or a TOML file with a ``[columns]`` table."""
    from .identification import IdentificationError

    if text is None:
        return None
    if text.endswith(".toml"):
        from .identification._data import _column_map_file

        try:
            return _column_map_file(Path(text))
        except IdentificationError as exc:
            raise IdentificationError(f"--columns: {exc}") from None
    pairs = [p.split("=", 1) for p in text.split(",") if p.strip()]
    if not pairs or any(len(p) != 2 for p in pairs):
        raise IdentificationError(f"--columns takes role=name pairs, got {text!r}")
    return {k.strip(): v.strip() for k, v in pairs}


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
