"""``tune`` on the paper's scenario (issue 13 target).

±20 % static gain and ±50 % dominant time constant per stage: the 16 corners, the nominal
plant and 200 seeded draws. Horizons, weights and filter are screened on the corners and the
nominal plant by the fast analysis and checked on all 217 plants over 10^4 noise-free
batches with the compiled engine: every plant's final SAE within 1.5x of its own best, and the
worst final SAE against the unfiltered design's best batch (449.9 noise-free).

Quick mode (``make bench``): the search as above, the check on the corners and the nominal
plant only (17 plants, no draws); ``--full`` checks all 217. Run standalone with
``python bench/bench_tune.py [--full]`` or through ``make bench``.
"""

from __future__ import annotations

import inspect
import time

from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.tuning import tune, uncertain_plants


def run(full: bool = False) -> dict:
    """The chosen filter and its check on the whole set (``full``) or the corners."""
    sc = paper_scenario()
    draws = 200 if full else 0
    plants = uncertain_plants(sc.plant, 0.2, 0.5, count=draws, seed=0)
    start = time.perf_counter()
    # quick: where tune searches horizons and weights too, only the scenario's (filter only)
    quick_grid = not full and "grid" in inspect.signature(tune).parameters
    res = tune(sc, plants, grid={}) if quick_grid else tune(sc, plants)
    out = {
        "mode": "full" if full else "quick",
        "plants_checked": len(plants),
        "grid": "the scenario's design only" if quick_grid else "default",
        **res.to_dict(),
        "seconds": time.perf_counter() - start,
    }
    print(f"{len(plants)} plants (nominal, 16 corners, {draws} draws): {out}")
    v = res.verified
    ok = v.get("converged") == res.plants
    print(
        f"  converged on {v.get('converged')} of {res.plants} plants, worst final / own best "
        f"{v.get('worst_ratio')} (target: every plant within 1.5x: {'met' if ok else 'NOT met'}); "
        f"worst final SAE {v.get('worst_final')} (the unfiltered design's best batch: 449.9 "
        "noise-free)"
    )
    return out


if __name__ == "__main__":
    import sys

    run(full="--full" in sys.argv)
