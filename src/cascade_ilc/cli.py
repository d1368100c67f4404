"""The ``cascade-ilc`` command: reproduce the paper's study, or run a scenario file.

``cascade-ilc reproduce --out DIR [--batches K] [--seed S]``
    Both solutions on the paper's scenario (section 5).
``cascade-ilc run SCENARIO.toml --out DIR [--batches K] [--seed S]``
    The same for a scenario file (format: :mod:`cascade_ilc.scenarios`).
``cascade-ilc campaign SCENARIO.toml --store FILE --batches K [--seed S] [--solutions ...]``
    Run the scenario's solutions for ``K`` batches in all, batch by batch, with their
    learning kept in the SQLite store ``FILE`` (:mod:`cascade_ilc.campaign`); a store that
    already holds this campaign is continued.
``cascade-ilc resume --store FILE [--batches K]``
    Continue the campaign of a store after a crash or a restart, from its last complete
    batch, up to its number of batches (or ``K`` in all).

``run`` and ``reproduce`` write ``DIR/results.json`` (SAE per batch and the settings),
``DIR/signals.npz`` (``y0``, ``y1``, ..., ``u``, ``d0``, ``d1``, ... of every solution as
batch x time arrays, keyed ``<solution>_<signal>``, and the ``reference``) and figures,
and print a table of SAE (50) per batch. ``campaign`` and ``resume`` print, per solution,
the batches complete and the SAE of the first, best and last of them (docs/store.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .campaign import CampaignStatus, resume_campaign, run_campaign
from .exceptions import CascadeILCError
from .plotting import plot_outputs, plot_sae, plot_sae_comparison, save_figure
from .scenarios import SOLUTIONS, Scenario, load_scenario, paper_scenario, run_scenario
from .simulation import SimulationResult
from .store import LearningStore

__all__ = ["main"]

#: Figure file names of ``reproduce``, after the paper's figures.
PAPER_FIGURES = {
    ("solution1", "sae"): ("fig4_solution1_sae.png", "cf. the paper's Fig. 4"),
    ("solution2", "outputs"): ("fig5_solution2_outputs.png", "cf. the paper's Fig. 5"),
    ("solution2", "sae"): ("fig6_solution2_sae.png", "cf. the paper's Fig. 6"),
}


def _parser() -> argparse.ArgumentParser:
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
    camp = sub.add_parser(
        "campaign", help="run a scenario batch by batch with its learning kept in a store"
    )
    camp.add_argument("scenario", type=Path, help="scenario file (see examples/paper.toml)")
    camp.add_argument("--store", required=True, type=_directory, help="SQLite store file")
    camp.add_argument(
        "--batches", required=True, type=_at_least(1), help="number of batches in all"
    )
    camp.add_argument("--seed", type=_at_least(0), help="seed of the non-repeatable noise")
    camp.add_argument("--solutions", nargs="+", choices=list(SOLUTIONS), help="solutions to run")
    res = sub.add_parser("resume", help="continue a campaign from its store")
    res.add_argument("--store", required=True, type=_directory, help="SQLite store file")
    res.add_argument("--batches", type=_at_least(1), help="new number of batches in all")
    return p


def _directory(text: str) -> Path:
    """An argparse type: a non-empty path."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a directory, got an empty path")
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
    if args.command in ("campaign", "resume"):
        return _campaign(args)
    try:
        scenario = paper_scenario() if args.command == "reproduce" else load_scenario(args.scenario)
        return _execute(scenario, args, paper=args.command == "reproduce")
    except CascadeILCError as exc:
        print(f"cascade-ilc: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print(
            "cascade-ilc: error: not enough memory for this run (batches x (T + 1) samples "
            "of every signal are kept): reduce --batches or T",
            file=sys.stderr,
        )
        return 2


def _campaign(args: argparse.Namespace) -> int:
    """``campaign`` and ``resume``: run batches into a store, then print where it stands."""
    bar = sys.stderr.isatty()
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
        print(f"cascade-ilc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"cascade-ilc: interrupted; the store keeps every complete batch: "
            f"cascade-ilc resume --store {args.store}",
            file=sys.stderr,
        )
        return 130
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
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"cascade-ilc: error: cannot create --out {out}: {exc}", file=sys.stderr)
        return 2
    results = run_scenario(scenario, batches=batches, seed=seed, progress=sys.stderr.isatty())
    try:
        written = _write(scenario, results, out, batches=batches, seed=seed, paper=paper)
    except OSError as exc:
        print(f"cascade-ilc: error: cannot write to --out {out}: {exc}", file=sys.stderr)
        return 2
    for note in scenario.notes:
        _say(f"note: {note}")
    _say(_table(results))
    for key, res in results.items():
        if res.diverged_at is not None:
            k, t = res.diverged_at
            _say(f"{SOLUTIONS[key]}: diverged at batch {k}, t = {t} (stopped; later SAE is inf)")
    for name in written:
        _say(f"wrote {out / name}")
    return 0


def _write(
    scenario: Scenario,
    results: dict[str, SimulationResult],
    out: Path,
    *,
    batches: int,
    seed: int,
    paper: bool,
) -> list[str]:
    """Write the report, the signals and the figures; return the file names."""
    figures = _figures(results, out, paper=paper, name=scenario.name)
    report = _report(scenario, results, batches=batches, seed=seed, figures=figures)
    (out / "results.json").write_text(
        json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    signals = {}
    for key, res in results.items():
        signals[f"{key}_u"] = res.u
        for i in range(res.stages):
            signals[f"{key}_y{i}"] = res.y[i]
            signals[f"{key}_d{i}"] = res.d[i]
    np.savez_compressed(out / "signals.npz", reference=scenario.reference, **signals)
    return ["results.json", "signals.npz", *figures]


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


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
