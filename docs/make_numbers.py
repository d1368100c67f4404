"""The numbers the README and the docs quote, computed from the code.

A quoted number stands in a markdown file between markers::

    Solution 2's SAE falls from <!-- number:paper.s2_sae1 -->15255<!-- /number --> ...

(an HTML comment: invisible once rendered). Each group below computes its keys; this script
writes them to ``docs/numbers.json`` and fills every marker of ``README.md`` and
``docs/*.md`` with them::

    python docs/make_numbers.py          # compute every group, write numbers.json, fill markers
    python docs/make_numbers.py --check  # compute every group, exit 1 if a number is stale

``tests/test_docs_numbers.py`` checks that every marker holds the value of ``numbers.json``
and recomputes the fast groups; the slow ones (a constrained three-stage campaign, the
reactor's runs) are checked by ``--check``. The scenarios are the shipped ones
(``paper_scenario()``, ``examples/*.toml``) with their own seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
JSON = ROOT / "docs" / "numbers.json"
MARKER = re.compile(r"<!-- number:([\w.-]+) -->(.*?)<!-- /number -->")
_SUPER = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")

#: name -> (fast, function returning {key: quoted text}); keys are "<group>.<name>".
GROUPS: dict[str, tuple[bool, Callable[[], dict[str, str]]]] = {}


def group(name: str, *, fast: bool) -> Callable:
    """Register a function computing the numbers of one group."""

    def register(f: Callable[[], dict[str, str]]) -> Callable[[], dict[str, str]]:
        GROUPS[name] = (fast, lambda: {f"{name}.{k}": v for k, v in f().items()})
        return f

    return register


def sci(x: float, digits: int = 1) -> str:
    """``x`` as ``m·10ᵉ`` with ``digits`` significant digits (``3·10¹⁷``, ``1.44·10⁴``)."""
    e = math.floor(math.log10(abs(x)))
    m = round(x / 10**e, digits - 1)
    if abs(m) >= 10:
        m, e = m / 10, e + 1
    mant = f"{m:.{digits - 1}f}" if digits > 1 else f"{m:.0f}"
    return f"{mant}·10{str(e).translate(_SUPER)}"


def near(x: float, step: float) -> str:
    """``x`` rounded to a multiple of ``step`` ("about 3400")."""
    return f"{round(x / step) * step:.0f}"


# -- the groups ---------------------------------------------------------------------------


@group("paper", fast=True)
def _paper() -> dict[str, str]:
    # README, "The paper's study": 20 batches of both solutions, seed 0 (the step-by-step path)
    from cascade_ilc.scenarios import paper_scenario, run_scenario

    r = run_scenario(paper_scenario(), engine="python")
    s1, s2 = r["solution1"].sae, r["solution2"].sae
    floor = s2[5:]  # after batch 5: the noise floor, to the nearest hundred
    return {
        "s1_sae1": sci(s1[0]),
        "s2_sae1": f"{s2[0]:.0f}",
        "s2_sae5": f"{s2[4]:.0f}",
        "s2_floor": f"{near(floor.min(), 100)}-{near(floor.max(), 100)}",
    }


@group("paper_analysis", fast=True)
def _paper_analysis() -> dict[str, str]:
    # README, "Will it converge?" and docs/analysis.md: poles, learning-gain bands, and the
    # noise-free SAE over 300 batches that the analysis predicts (exact for a linear plant)
    from cascade_ilc import analyze_scenario, paper_scenario

    sc = paper_scenario()
    a1 = analyze_scenario(sc, "solution1", batches=20, transient=False)
    a2 = analyze_scenario(sc, "solution2", batches=300, transient=False)
    p = a2.batch.predicted_sae
    best = int(p.argmin())
    out = {
        "s1_pole": f"{a1.time.radius:.3f}",
        "s1_pole4": f"{a1.time.radius:.4f}",
        "s1_pole_power": sci(a1.time.radius**sc.T),
        "s2_pole": f"{a2.time.radius:.4f}",
        "s2_bands": " and ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in a2.frequency.growing),
        "s2_best": near(p[best], 10),
        "s2_best_batch": f"{best + 1}",
        "s2_sae100": f"{p[99]:.0f}",
        "s2_sae300": f"{p[299]:.0f}",
        "s2_sae1_noise_free": f"{p[0]:.0f}",
        "s2_best1": f"{p[best]:.1f}",
        "s2_sae200": f"{p[199]:.0f}",
        "s2_gain_peak": f"{a2.frequency.peak:.4f}",
        "s2_gain_peak_w": f"{a2.frequency.peak_frequency:.2f}",
        "s2_wave_period": f"{2 * math.pi / a2.frequency.peak_frequency:.1f}",
    }
    return out


@group("three_stage", fast=False)
def _three_stage() -> dict[str, str]:
    # README, "Chains of more than two stages": examples/three_stage.toml with its seed
    from cascade_ilc import analyze_scenario
    from cascade_ilc.scenarios import load_scenario, run_scenario

    sc = load_scenario(ROOT / "examples" / "three_stage.toml")
    r = run_scenario(sc)
    s1 = r["solution1"].sae
    out = {
        "s2_settled": near(r["solution2"].sae[2:].mean(), 50),
        "two_stage_settled": near(r["solution2-two-stage"].sae[2:].mean(), 50),
        "s1_low": sci(s1.min(), 3),
        "s1_high": sci(s1.max(), 3),
        "batches": f"{len(s1)}",
        "s1_pole": f"{analyze_scenario(sc, 'solution1', transient=False).time.radius:.3f}",
    }
    for key, solution in (("s2", "solution2"), ("two_stage", "solution2-two-stage")):
        v = analyze_scenario(sc, solution, batches=sc.batches).verdict
        out |= {
            f"{key}_growth": f"{v.growth_rate:.3f}",
            f"{key}_limit": f"{v.sae_limit:.0f}",
            f"{key}_within": f"{v.horizon_batch}",
        }
    return out


@group("reactor", fast=False)
def _reactor() -> dict[str, str]:
    # README, "Your own process": examples/reactor.toml with seed 1
    from cascade_ilc import analyze_scenario
    from cascade_ilc.scenarios import load_scenario, run_scenario

    sc = load_scenario(ROOT / "examples" / "reactor.toml")
    r = run_scenario(sc, batches=max(sc.batches, 5), seed=1)
    s1, s2 = r["solution1"].sae, r["solution2"].sae
    growth = {s: analyze_scenario(sc, s).verdict.growth_rate for s in ("solution1", "solution2")}
    return {
        "s2_sae1": f"{s2[0]:.0f}",
        "s2_sae5": near(s2[4], 5),
        "s1_low": near(s1.min(), 10),
        "s1_high": near(s1.max(), 10),
        "s2_growth": f"{growth['solution2']:.4f}",
        "s1_growth": f"{growth['solution1']:.5f}",
    }


# -- computing, filling, checking -----------------------------------------------------------


def compute(*, fast_only: bool = False) -> dict[str, str]:
    """Every key of every group (or of the fast groups only)."""
    numbers: dict[str, str] = {}
    for fast, f in GROUPS.values():
        if fast or not fast_only:
            numbers |= f()
    return numbers


def documents() -> list[Path]:
    """The markdown files that may quote numbers."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def fill(text: str, numbers: dict[str, str]) -> str:
    """``text`` with every marker holding its number; KeyError for an unknown key."""
    return MARKER.sub(lambda m: f"<!-- number:{m[1]} -->{numbers[m[1]]}<!-- /number -->", text)


def quoted() -> dict[str, set[str]]:
    """Key -> the values the documents quote for it now."""
    found: dict[str, set[str]] = {}
    for path in documents():
        for m in MARKER.finditer(path.read_text(encoding="utf-8")):
            found.setdefault(m[1], set()).add(m[2])
    return found


def main(argv: list[str] | None = None) -> int:
    """Compute the numbers; write and fill them, or (``--check``) compare."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, write nothing")
    args = parser.parse_args(argv)
    numbers = compute()
    if args.check:
        stored = json.loads(JSON.read_text(encoding="utf-8"))
        stale = {k: (stored.get(k), v) for k, v in numbers.items() if stored.get(k) != v}
        stale |= {k: (v, None) for k, v in stored.items() if k not in numbers}
        for k, (old, new) in sorted(stale.items()):
            print(f"{k}: numbers.json has {old!r}, the code gives {new!r}", file=sys.stderr)
        return 1 if stale else 0
    JSON.write_text(json.dumps(numbers, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    for path in documents():
        text = path.read_text(encoding="utf-8")
        if (new := fill(text, numbers)) != text:
            path.write_text(new, encoding="utf-8")
            print(f"filled {path.relative_to(ROOT)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
