"""A robust design by default: horizons, weights and learning filter for a set of plants.

:func:`uncertain_plants` builds the set from ranges per stage of the static gain and of the
dominant time constant (the nominal plant, the corners and seeded draws inside); the set may
also be an identification's model and its plausible plants
(:func:`cascade_ilc.identification.plausible_plants`). :func:`tune` chooses Solution 2's
design so that every plant of the set converges with a margin, minimizing the worst SAE
limit:

1. candidates (:func:`candidates`, :data:`GRID`): the scenario's ``(N, M, γ, β)`` and its
   neighbours;
2. each candidate's cut-off: the cut-offs of a grid, scanned downwards, by the fast analysis
   (:func:`~cascade_ilc.analysis.robustness` without the norms: eigenvalues, the long-run
   growth rate and the SAE limit of the batch map) on the screened plants (the nominal and
   the corners, or the nominal and the first draws); admissible when every one converges with
   a spectral radius and growth rate ``<= 1 - margin``; the admissible cut-off with the
   smallest worst SAE limit is kept;
3. the admissible candidates in increasing worst SAE limit are checked on the whole set over
   ``verify`` noise-free batches with the compiled engine
   (:func:`~cascade_ilc.simulation.simulate_ensemble`): every plant's final SAE within
   ``tolerance`` (1.5) of its own best and no longer growing (the last tenth within 1 %);
   the first that passes is chosen.

``cascade-ilc tune`` writes the scenario with that design and a report.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ._arrays import integer
from .design import Weights
from .exceptions import DesignError
from .learning_filter import LearningFilter
from .models import Cascade, SubProcess

__all__ = [
    "GRID",
    "Candidate",
    "TuneResult",
    "candidates",
    "tune",
    "tune_command",
    "uncertain_plants",
]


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
    plant: Cascade, gain: float, tau: float, *, count: int = 200, seed: int = 0
) -> tuple[Cascade, ...]:
    """The nominal plant, every corner and ``count`` seeded draws of the uncertainty box.

    Parameters
    ----------
    plant : Cascade
        The nominal process.
    gain : float
        Relative range of every stage's static gain: factors in ``[1 - gain, 1 + gain]``.
    tau : float
        Relative range of every stage's dominant time constant, ``[1 - tau, 1 + tau]``.
    count : int, optional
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
    integer("count", count, DesignError, minimum=0)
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
    inside = [lo + (hi - lo) * rng.uniform(size=(S, 2)) for _ in range(count)]
    return (plant, *(make(f) for f in corners), *(make(f) for f in inside))


@dataclass(frozen=True)
class Candidate:
    """One design screened by :func:`tune`: horizons, weights, its best cut-off, its figures.

    Attributes
    ----------
    N, M : int
        Prediction and control horizons.
    gamma, beta : float
        Factors on the scenario's ``γ`` and ``β`` (its values, or their mean where the
        horizon changed).
    cutoff : float or None
        The learning filter's cut-off chosen for it (the last one tried when none is
        admissible).
    worst_radius : float
        Worst spectral radius of the batch map over the screened plants, at that cut-off.
    worst_sae_limit : float
        Worst SAE limit (50) over them (``inf`` when one does not converge).
    admissible : bool
        Every screened plant converges with ``worst_radius <= 1 - margin``.
    """

    N: int
    M: int
    gamma: float
    beta: float
    cutoff: float | None
    worst_radius: float
    worst_sae_limit: float
    admissible: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready row of the report.

        Returns
        -------
        dict of str to Any
            Every field (non-finite numbers as ``None``).
        """
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in self.__dict__.items()
        }


#: Default neighbours of the scenario's design: ``N`` offsets, ``M`` values (``0``: the
#: scenario's), factors on ``γ`` and ``β``.
GRID = {"N": (-2, -1, 0, 1, 2, 3, 4), "M": (1, 2, 0), "gamma": (0.25, 1.0, 4.0), "beta": (1.0,)}


def candidates(N: int, M: int, grid: dict[str, Any] | None = None) -> list[tuple]:
    """The ``(N, M, γ factor, β factor)`` of the search, the scenario's first.

    Parameters
    ----------
    N, M : int
        The scenario's horizons.
    grid : dict, optional
        ``N`` (offsets), ``M`` (values, ``0`` for the scenario's), ``gamma`` and ``beta``
        (factors); :data:`GRID` by default, a missing key keeps the scenario's value.

    Returns
    -------
    list of tuple
        Every valid combination (``1 <= M' <= N'``), without repeats.
    """
    g = {"N": (0,), "M": (0,), "gamma": (1.0,), "beta": (1.0,), **(grid or {})}
    out = [(N, M, 1.0, 1.0)]
    for dn, m, fg, fb in itertools.product(g["N"], g["M"], g["gamma"], g["beta"]):
        c = (N + int(dn), int(m) or M, float(fg), float(fb))
        if 1 <= c[1] <= c[0] and c not in out:
            out.append(c)
    return out


def _weights(w: Weights, N: int, M: int, fg: float, fb: float) -> Weights:
    """The scenario's weights for other horizons (means where the length changes), scaled."""
    alpha = w.alpha if N == w.N else float(np.mean(w.alpha))
    beta = w.beta if N == w.N else np.mean(w.beta, axis=-1, keepdims=w.beta.ndim > 1)
    gamma = w.gamma if M == w.M else float(np.mean(w.gamma))
    return Weights(N, M, alpha, np.asarray(beta) * fb, np.asarray(gamma) * fg)


def _screen(
    design: Any, plants: tuple, scenario: Any, margin: float, executor: Any
) -> tuple[bool, float, float, dict[str, int]]:
    """Fast analysis (eigenvalues and limits, no norms) on ``plants``, nominal first."""
    from .analysis import robustness

    def rob(members: tuple) -> Any:
        return robustness(design, members, scenario.reference, scenario.disturbances,
                          batches=10, transient=False, executor=executor)  # fmt: skip

    def radius(r: Any) -> float:
        figures = [(v.spectral_radius, v.growth_rate) for v in r.verdicts]
        return float(np.nanmax(np.array(figures, dtype=float), initial=-np.inf))

    r = rob(plants[:1])  # a design that fails on the nominal plant costs one analysis
    if r.converges and radius(r) <= 1.0 - margin and len(plants) > 1:
        r = rob(plants)
    kinds: dict[str, int] = {}
    for v in r.verdicts:
        kinds[v.kind] = kinds.get(v.kind, 0) + 1
    worst = radius(r)
    return bool(r.converges and worst <= 1.0 - margin), worst, r.worst["sae_limit"], kinds


@dataclass(frozen=True, eq=False)
class TuneResult:
    """The design chosen by :func:`tune`, and the evidence.

    Attributes
    ----------
    scenario : Scenario or None
        The scenario with the chosen horizons, weights and learning filter (``None``: no
        candidate made every plant converge).
    chosen : Candidate or None
        The chosen candidate.
    candidates : tuple of Candidate
        Every candidate screened, in the order tried.
    margin : float
        Admissible: every screened plant's spectral radius ``<= 1 - margin``.
    screened : int
        Plants of the screen (the first of the set: nominal and corners, or nominal and
        the first draws).
    plants : int
        Size of the whole set.
    verified : dict
        On the whole set over ``verify`` noise-free batches: ``converged`` (count),
        ``worst_final``, ``worst_ratio`` (largest final / own best), ``failed`` (indices).
    verdicts : dict
        Verdict kind counts of the analysis on the screened plants, chosen design.
    """

    scenario: Any
    chosen: Candidate | None
    candidates: tuple[Candidate, ...]
    margin: float
    screened: int
    plants: int
    verified: dict[str, Any]
    verdicts: dict[str, int]

    @property
    def learning_filter(self) -> LearningFilter | None:
        """The chosen learning filter (``None`` if none was chosen or none is needed)."""
        return None if self.scenario is None else self.scenario.learning_filter

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report.

        Returns
        -------
        dict of str to Any
            Every field (the scenario as its design table).
        """
        return {
            "design": None if self.scenario is None else self.scenario.to_dict()["design"],
            "chosen": None if self.chosen is None else self.chosen.to_dict(),
            "margin": self.margin,
            "screened_plants": self.screened,
            "candidates": [c.to_dict() for c in self.candidates],
            "plants": self.plants,
            "verified": self.verified,
            "verdicts_on_screened": self.verdicts,
        }


def _judge(sae: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per run: converged (final within ``tolerance`` of its best, not growing), final, best."""
    sae = np.asarray(sae, dtype=float)
    final = sae[:, -1]
    best = np.min(np.where(np.isfinite(sae), sae, np.inf), axis=1)
    tenth = sae[:, -max(sae.shape[1] // 10, 1)]
    ok = np.isfinite(final) & (final <= tolerance * best) & (final <= 1.01 * tenth)
    return ok, final, best


def _best_cutoff(
    sc: Any, grid: np.ndarray, plants: tuple, margin: float, order: int, executor: Any
) -> tuple[Candidate, dict[str, int], Any]:
    """The cut-off of ``grid`` (scanned downwards) with the smallest worst SAE limit.

    The scan stops at the first admissible cut-off whose worst SAE limit is larger than
    the best one's (past the minimum: more filtering only slows the learning further).
    """
    from .scenarios import make_design

    w = sc.design
    best: tuple | None = None
    last: tuple | None = None
    for c in grid[::-1]:
        trial = replace(sc, learning_filter=LearningFilter(float(c), order))
        ok, radius, sae, kinds = _screen(
            make_design(trial, "solution2"), plants, trial, margin, executor
        )
        last = (float(c), radius, sae, ok, kinds, trial)
        if ok and best is not None and sae > best[2]:
            break
        if ok and (best is None or sae < best[2]):
            best = last
    c, radius, sae, ok, kinds, trial = best or last
    return Candidate(w.N, w.M, 1.0, 1.0, c, radius, sae, ok), kinds, trial


def tune(
    scenario: Any,
    plants: tuple[Cascade, ...],
    *,
    grid: dict[str, Any] | None = None,
    cutoffs: Any = None,
    margin: float = 0.01,
    screen: int | None = None,
    verify: int = 10_000,
    tolerance: float = 1.5,
    order: int = 2,
    executor: Any = None,
) -> TuneResult:
    """Choose Solution 2's horizons, weights and learning filter for every plant of ``plants``.

    1. Every candidate of :func:`candidates` (the scenario's design and its neighbours) is
       screened with each cut-off of ``cutoffs`` on the first ``screen`` plants by the
       fast analysis (:func:`~cascade_ilc.analysis.robustness` without the norms); it is
       admissible when every one converges with a spectral radius (and long-run growth
       rate) ``<= 1 - margin``; its cut-off is the admissible one with the smallest worst
       SAE limit.
    2. The admissible candidates are tried in increasing worst SAE limit: the first whose
       every plant of the whole set converges over ``verify`` noise-free batches of the
       compiled engine (final SAE within ``tolerance`` of its own best, not growing) is
       chosen.

    Parameters
    ----------
    scenario : Scenario
        Design model, weights, reference and repeatable disturbances.
    plants : tuple of Cascade
        Nominal first: from :func:`uncertain_plants` or an identification's plausible
        plants.
    grid : dict, optional
        Neighbours of the scenario's design (:func:`candidates`); ``{}`` keeps the
        scenario's horizons and weights (only the filter is tuned).
    cutoffs : array_like, optional
        Cut-offs to try (rad/sample); 10 log-spaced in ``[0.2, 2.5]`` by default.
    margin : float, optional
        Stability margin of the screen, in ``[0, 1)``.
    screen : int, optional
        Plants of the screen: ``1 + 2^(2S)`` (nominal and corners) by default.
    verify : int, optional
        Noise-free batches of the check on the whole set.
    tolerance : float, optional
        A converged plant's final SAE is within this factor of its own best.
    order : int, optional
        Order of the filter.
    executor : concurrent.futures.Executor, optional
        Run the screen's analyses on it (the same numbers as without).

    Returns
    -------
    TuneResult
        The tuned scenario and the figures.
    """
    from .controllers import IntegratedController
    from .scenarios import make_design
    from .simulation import Disturbances, simulate_ensemble

    plants = tuple(plants)
    if not plants or not all(isinstance(p, Cascade) for p in plants):
        raise DesignError("plants must be a non-empty tuple of Cascade")
    if isinstance(margin, bool) or not isinstance(margin, int | float) or not 0 <= margin < 1:
        raise DesignError(f"margin must be a number in [0, 1), got {margin!r}")
    cut = np.geomspace(0.2, 2.5, 10) if cutoffs is None else np.sort(np.ravel(cutoffs))
    S, T, w = scenario.stages, scenario.T, scenario.design
    few = plants[: screen or 1 + 2 ** (2 * S)]
    rows, found = [], []
    for N, M, fg, fb in candidates(w.N, w.M, GRID if grid is None else grid):
        sc = replace(scenario, design=_weights(w, N, M, fg, fb))
        cand, kinds, trial = _best_cutoff(sc, cut, few, float(margin), order, executor)
        cand = replace(cand, gamma=fg, beta=fb)
        rows.append(cand)
        if cand.admissible:
            found.append((cand.worst_sae_limit, len(found), cand, kinds, trial))
    d = np.stack([spec.repeatable(T) for spec in scenario.disturbances])
    dist = Disturbances(list(np.repeat(d[:, None, :], verify, axis=1)))
    chosen = tuned = None
    verified: dict[str, Any] = {"converged": 0, "failed": list(range(len(plants)))}
    verdicts: dict[str, int] = {}
    for _, _, cand, kinds, trial in sorted(found, key=lambda f: f[:2]):
        law = IntegratedController(make_design(trial, "solution2"), trial.reference)  # no bounds
        res = simulate_ensemble(law, plants, dist, keep="sae")
        ok, final, best = _judge(res.sae, tolerance)
        verified = {
            "batches": verify,
            "candidate": cand.to_dict(),
            "converged": int(np.sum(ok)),
            "failed": [int(i) for i in np.flatnonzero(~ok)],
            "worst_final": float(np.max(final)),
            "worst_final_plant": int(np.argmax(final)),
            "worst_ratio": float(np.max(final / best)),
        }
        if np.all(ok):
            chosen, tuned, verdicts = cand, trial, kinds
            break
    return TuneResult(
        scenario=tuned,
        chosen=chosen,
        candidates=tuple(rows),
        margin=float(margin),
        screened=len(few),
        plants=len(plants),
        verified=verified,
        verdicts=verdicts,
    )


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


def _grid(text: str | None) -> dict[str, Any] | None:
    """``--grid``: ``default``, ``scenario`` or ``N=-2,0,2;M=1,0;gamma=0.25,1;beta=1``."""
    if text is None or text.strip() == "default":
        return None
    if text.strip() == "scenario":
        return {}
    out: dict[str, Any] = {}
    for part in text.split(";"):
        key, _, values = part.partition("=")
        key = key.strip()
        if key not in GRID:
            raise DesignError(
                f"--grid takes default, scenario or N=...;M=...;gamma=...;beta=..., got {text!r}"
            )
        try:
            out[key] = tuple((int if key in "NM" else float)(v) for v in values.split(","))
        except ValueError:
            raise DesignError(f"--grid {key} must be a list of numbers, got {values!r}") from None
    return out


def _plant_set(scenario: Any, args: Any) -> tuple[tuple[Cascade, ...], dict[str, Any]]:
    """The set of ``--uncertainty``: ranges around the plant, or an identification's."""
    from pathlib import Path

    text = args.uncertainty
    if text.endswith(".json") or Path(text).is_file():
        from .identification import Identification, plausible_plants

        ident = Identification.load(text)
        if len(ident.stages) != scenario.stages:
            raise DesignError(
                f"--uncertainty {text}: the identification has {len(ident.stages)} stage(s), "
                f"the scenario {scenario.stages}"
            )
        drawn = plausible_plants(ident, max(args.draws, 1), seed=args.seed)
        source = {"source": "identification", "path": text, "draws": len(drawn) - 1,
                  "rejected_unstable_draws": drawn.rejected, "seed": args.seed}  # fmt: skip
        return tuple(drawn), source
    gain, tau = _ranges(text)
    plants = uncertain_plants(scenario.plant, gain, tau, count=args.draws, seed=args.seed)
    source = {"source": "ranges", "gain": gain, "tau": tau, "draws": args.draws, "seed": args.seed}
    return plants, source


def tune_command(args: Any) -> int:
    """``cascade-ilc tune``: choose the design, write the tuned scenario and a report.

    Parameters
    ----------
    args : argparse.Namespace
        ``scenario``, ``uncertainty``, ``draws``, ``seed``, ``batches``, ``grid``,
        ``margin``, ``workers``, ``out``.

    Returns
    -------
    int
        0 when a design was found and written, 1 when none was, 2 on bad input.
    """
    import json
    import tomllib
    from concurrent.futures import ProcessPoolExecutor
    from contextlib import nullcontext

    from .cli import _error
    from .exceptions import CascadeILCError
    from .identification import scenario_toml
    from .scenarios import load_scenario, scenario_from_dict

    try:
        scenario = load_scenario(args.scenario)
        plants, source = _plant_set(scenario, args)
        workers = getattr(args, "workers", None)
        with ProcessPoolExecutor(workers) if workers else nullcontext() as pool:
            result = tune(scenario, plants, grid=_grid(getattr(args, "grid", None)),
                          margin=getattr(args, "margin", 0.01), verify=args.batches,
                          executor=pool)  # fmt: skip
    except CascadeILCError as exc:
        return _error(exc)
    out = args.out
    report = {"scenario": scenario.name, "uncertainty": source, **result.to_dict()}
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "tune.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        if result.scenario is not None:
            text = scenario_toml(result.scenario, result.scenario.model)
            scenario_from_dict(tomllib.loads(text))  # what is written reads back
            (out / "tuned.toml").write_text(text, encoding="utf-8")
    except OSError as exc:
        return _error(f"cannot write to --out {out}: {exc}")
    v, c = result.verified, result.chosen
    print(
        f"screened {len(result.candidates)} candidate designs on {result.screened} plants "
        f"({source['source']}); admissible: spectral radius <= {1 - result.margin:.4g}"
    )
    if c is None:
        print("no candidate design makes every plant of the set converge")
        return 1
    print(
        f"chosen: N = {c.N}, M = {c.M}, gamma x{c.gamma:g}, beta x{c.beta:g}, learning filter "
        f"cut-off {c.cutoff:.4g} rad/sample; worst SAE limit {c.worst_sae_limit:.4g}, worst "
        f"radius {c.worst_radius:.4g}; {v['converged']} of {result.plants} plants converge "
        f"over {v['batches']} noise-free batches (final SAE within 1.5x of their best), worst "
        f"final SAE {v['worst_final']:.4g} (plant {v['worst_final_plant']})"
    )
    print(f"wrote {out / 'tuned.toml'}\nwrote {out / 'tune.json'}")
    return 0
