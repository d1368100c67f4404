"""A robust design by default: the learning filter that every plant of a set converges with.

:func:`uncertain_plants` builds the set from ranges per stage of the static gain and of the
dominant time constant (the corners, the nominal plant and seeded draws inside);
:func:`tune` chooses the cut-off of Solution 2's learning filter (the horizons and weights
stay the scenario's) so that every plant of the set converges, minimizing the worst final
SAE, and checks it on the whole set with the compiled engine
(:func:`~cascade_ilc.engine.simulate_fast_ensemble`):

1. every cut-off of a grid is run on the corners and the nominal plant for ``search``
   noise-free batches (only the repeatable disturbances); a cut-off is admissible when every
   plant's final SAE is within ``tolerance`` (1.5) of its own best and no longer grows (the
   last tenth of the batches within 1 %);
2. among the admissible ones, the one with the smallest worst final SAE is kept;
3. it is verified on the whole set over ``verify`` batches; if a plant fails, the next lower
   admissible cut-off is tried;
4. the verdict of the analysis (:func:`~cascade_ilc.analysis.analyze`, window-independent)
   is computed for the nominal plant and the corners with the chosen filter.

``cascade-ilc tune`` writes the scenario with that filter and a report.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .exceptions import DesignError
from .learning_filter import LearningFilter
from .models import Cascade, SubProcess

__all__ = ["TuneResult", "scenario_toml", "tune", "tune_command", "uncertain_plants"]


def _stage(st: SubProcess, gain: float, tau: float) -> SubProcess:
    """``st`` with its static gain times ``gain`` and its dominant time constant times ``tau``.

    The dominant pole ``p`` (the real root of ``A`` of largest modulus in ``(0, 1)``) becomes
    ``p^(1/tau)`` (time constant ``-1/ln p`` times ``tau``); the other roots stay.
    """
    roots = np.roots(st.A) if st.A.size > 1 else np.zeros(0)
    real = [r for r in roots if abs(r.imag) < 1e-12 and 0.0 < r.real < 1.0]
    A = st.A.copy()
    if real and tau != 1.0:
        p = max(real, key=lambda r: r.real).real
        others = list(roots)
        others.remove(min(others, key=lambda r: abs(r - p)))
        A = np.real(np.poly([*others, p ** (1.0 / tau)]))
    dc = st.B.sum() / st.A.sum()
    B = st.B * gain * (A.sum() / st.A.sum()) if dc != 0 else st.B * gain
    return SubProcess(A, B, st.name)


def uncertain_plants(
    plant: Cascade, gain: float, tau: float, *, draws: int = 200, seed: int = 0
) -> tuple[Cascade, ...]:
    """The nominal plant, every corner and ``draws`` seeded draws of the uncertainty box.

    Parameters
    ----------
    plant : Cascade
        The nominal process.
    gain : float
        Relative range of every stage's static gain: factors in ``[1 - gain, 1 + gain]``.
    tau : float
        Relative range of every stage's dominant time constant, ``[1 - tau, 1 + tau]``.
    draws : int, optional
        Uniform draws inside the box (after the ``2^(2S)`` corners).
    seed : int, optional
        Seed of the draws.

    Returns
    -------
    tuple of Cascade
        Nominal first, then the corners, then the draws.
    """
    if not isinstance(plant, Cascade):
        raise DesignError(f"plant must be a Cascade, got {type(plant).__name__}")
    for name, v in (("gain", gain), ("tau", tau)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v < 1.0:
            raise DesignError(f"{name} must be a relative range in [0, 1), got {v!r}")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 0:
        raise DesignError(f"draws must be an integer >= 0, got {draws!r}")
    S = len(plant.stages)

    def make(f: np.ndarray) -> Cascade:  # f: (S, 2) factors (gain, tau)
        return Cascade(tuple(_stage(st, g, t) for st, (g, t) in zip(plant.stages, f, strict=True)))

    lo = np.array([1.0 - gain, 1.0 - tau])
    hi = np.array([1.0 + gain, 1.0 + tau])
    corners = [
        np.where(np.array(c).reshape(S, 2), hi, lo)
        for c in itertools.product((False, True), repeat=2 * S)
    ]
    rng = np.random.default_rng(seed)
    inside = [lo + (hi - lo) * rng.uniform(size=(S, 2)) for _ in range(draws)]
    return (plant, *(make(f) for f in corners), *(make(f) for f in inside))


@dataclass(frozen=True, eq=False)
class TuneResult:
    """The learning filter chosen by :func:`tune`, and the evidence.

    Attributes
    ----------
    learning_filter : LearningFilter or None
        The chosen filter (``None``: no cut-off of the grid made every plant converge).
    cutoffs : numpy.ndarray
        The cut-offs tried on the corners and the nominal plant.
    worst_final : numpy.ndarray
        Worst final SAE over those plants at each cut-off (``inf`` where one fails).
    plants : int
        Size of the whole set.
    verified : dict
        On the whole set over ``verify`` batches: ``converged`` (count), ``worst_final``,
        ``worst_ratio`` (largest final / own best), ``failed`` (indices).
    verdicts : dict
        Verdict kind counts of the analysis on the nominal plant and the corners.
    """

    learning_filter: LearningFilter | None
    cutoffs: np.ndarray
    worst_final: np.ndarray
    plants: int
    verified: dict[str, Any]
    verdicts: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report.

        Returns
        -------
        dict of str to Any
            Every field (the filter as its table).
        """

        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "learning_filter": None
            if self.learning_filter is None
            else self.learning_filter.to_dict(),
            "cutoffs": [float(c) for c in self.cutoffs],
            "worst_final_sae": [num(float(v)) for v in self.worst_final],
            "plants": self.plants,
            "verified": self.verified,
            "verdicts_on_corners": self.verdicts,
        }


def _judge(sae: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per run: converged (final within ``tolerance`` of its best, not growing), final, best."""
    sae = np.asarray(sae, dtype=float)
    final = sae[:, -1]
    best = np.min(np.where(np.isfinite(sae), sae, np.inf), axis=1)
    tenth = sae[:, -max(sae.shape[1] // 10, 1)]
    ok = np.isfinite(final) & (final <= tolerance * best) & (final <= 1.01 * tenth)
    return ok, final, best


def tune(
    scenario: Any,
    plants: tuple[Cascade, ...],
    *,
    cutoffs: Any = None,
    search: int = 2000,
    verify: int = 10_000,
    tolerance: float = 1.5,
    order: int = 2,
) -> TuneResult:
    """Choose Solution 2's learning filter for every plant of ``plants`` (module docstring).

    Parameters
    ----------
    scenario : Scenario
        Design model, weights, reference and repeatable disturbances.
    plants : tuple of Cascade
        From :func:`uncertain_plants`: nominal, corners, draws.
    cutoffs : array_like, optional
        Cut-offs to try (rad/sample); 12 log-spaced in ``[0.2, 2.5]`` by default.
    search : int, optional
        Noise-free batches of the search on the nominal plant and the corners.
    verify : int, optional
        Noise-free batches of the check on the whole set.
    tolerance : float, optional
        A converged plant's final SAE is within this factor of its own best.
    order : int, optional
        Order of the filter.

    Returns
    -------
    TuneResult
        The filter and the figures.
    """
    from .analysis import analyze
    from .engine import simulate_fast_ensemble
    from .scenarios import make_design
    from .simulation import Disturbances

    plants = tuple(plants)
    if not plants or not all(isinstance(p, Cascade) for p in plants):
        raise DesignError("plants must be a non-empty tuple of Cascade")
    grid = np.geomspace(0.2, 2.5, 12) if cutoffs is None else np.sort(np.ravel(cutoffs))
    S, T = scenario.stages, scenario.T
    few = plants[: 1 + 2 ** (2 * S)]
    d = np.stack([spec.repeatable(T) for spec in scenario.disturbances])
    base = make_design(scenario, "solution2")

    def run(c: float, members: tuple[Cascade, ...], K: int) -> tuple[np.ndarray, ...]:
        design = replace(base, filter=LearningFilter(float(c), order))
        dist = Disturbances(list(np.repeat(d[:, None, :], K, axis=1)))
        res = simulate_fast_ensemble(design, scenario.reference, members, dist, keep="sae")
        return _judge(res.sae, tolerance)

    worst = np.full(grid.size, np.inf)
    for j, c in enumerate(grid):
        ok, final, _ = run(c, few, search)
        if np.all(ok):
            worst[j] = float(np.max(final))
    order_ = [int(j) for j in np.argsort(worst) if np.isfinite(worst[j])]
    chosen, verified = None, {"converged": 0, "failed": list(range(len(plants)))}
    for j in order_:
        ok, final, best = run(grid[j], plants, verify)
        verified = {
            "batches": verify,
            "converged": int(np.sum(ok)),
            "failed": [int(i) for i in np.flatnonzero(~ok)],
            "worst_final": float(np.max(final)),
            "worst_final_plant": int(np.argmax(final)),
            "worst_ratio": float(np.max(final / best)),
        }
        if np.all(ok):
            chosen = LearningFilter(float(grid[j]), order)
            break
    kinds: dict[str, int] = {}
    if chosen is not None:
        design = replace(base, filter=chosen)
        for p in few:
            v = analyze(design, p, scenario.reference, scenario.disturbances, batches=10).verdict
            kinds[v.kind] = kinds.get(v.kind, 0) + 1
    return TuneResult(
        learning_filter=chosen,
        cutoffs=grid,
        worst_final=worst,
        plants=len(plants),
        verified=verified,
        verdicts=kinds,
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def scenario_toml(data: dict[str, Any]) -> str:
    """A scenario dictionary (:meth:`Scenario.to_dict`) as TOML (tables of inline values).

    Parameters
    ----------
    data : dict
        The dictionary.

    Returns
    -------
    str
        TOML text that :func:`~cascade_ilc.scenarios.load_scenario` reads back.
    """
    top = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    tables = [
        f"\n[{k}]\n" + "\n".join(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
        for k, v in data.items()
        if isinstance(v, dict)
    ]
    return "\n".join(top) + "\n" + "\n".join(tables) + "\n"


def _ranges(text: str) -> tuple[float, float]:
    out = {"gain": 0.0, "tau": 0.0}
    for part in text.split(","):
        key, _, value = part.partition("=")
        if key.strip() not in out:
            raise DesignError(f"--uncertainty takes gain=...,tau=..., got {text!r}")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise DesignError(
                f"--uncertainty {key.strip()} must be a number, got {value!r}"
            ) from None
    return out["gain"], out["tau"]


def tune_command(args: Any) -> int:
    """``cascade-ilc tune``: choose the filter, write the tuned scenario and a report.

    Parameters
    ----------
    args : argparse.Namespace
        ``scenario``, ``uncertainty``, ``draws``, ``seed``, ``batches``, ``out``.

    Returns
    -------
    int
        0 when a filter was found and written, 1 when none was, 2 on bad input.
    """
    import json
    import sys

    from .exceptions import CascadeILCError
    from .scenarios import load_scenario, scenario_from_dict

    try:
        scenario = load_scenario(args.scenario)
        gain, tau = _ranges(args.uncertainty)
        plants = uncertain_plants(scenario.plant, gain, tau, draws=args.draws, seed=args.seed)
        result = tune(scenario, plants, search=args.batches // 5, verify=args.batches)
    except CascadeILCError as exc:
        print(f"cascade-ilc: error: {exc}", file=sys.stderr)
        return 2
    out = args.out
    report = {"scenario": scenario.name, "gain": gain, "tau": tau, **result.to_dict()}
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "tune.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        if result.learning_filter is not None:
            data = scenario.to_dict()
            data["design"]["learning_filter"] = result.learning_filter.to_dict()
            text = scenario_toml(data)
            scenario_from_dict(data)  # what is written reads back
            (out / "tuned.toml").write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"cascade-ilc: error: cannot write to --out {out}: {exc}", file=sys.stderr)
        return 2
    v = result.verified
    if result.learning_filter is None:
        print("no cut-off of the grid makes every plant of the set converge")
        return 1
    print(
        f"learning filter: cut-off {result.learning_filter.cutoff:.4g} rad/sample, order "
        f"{result.learning_filter.order}; {v['converged']} of {result.plants} plants converge "
        f"over {v['batches']} noise-free batches (final SAE within 1.5x of their best), worst "
        f"final SAE {v['worst_final']:.4g} (plant {v['worst_final_plant']}); analysis on the "
        f"nominal plant and corners: {result.verdicts}"
    )
    print(f"wrote {out / 'tuned.toml'}\nwrote {out / 'tune.json'}")
    return 0
