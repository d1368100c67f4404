"""``tune`` on the paper's scenario (issue 13 target).

±20 % static gain and ±50 % dominant time constant per stage: the 16 corners, the nominal
plant and 200 seeded draws. Horizons, weights and filter are screened on the corners and the
nominal plant by the fast analysis and checked on all 217 plants over 10^4 noise-free
batches with the compiled engine: every plant's final SAE within 1.5x of its own best, and the
worst final SAE against the unfiltered design's best batch (449.9 noise-free).

Run standalone with ``python bench/bench_tune.py`` or through ``make bench``.
"""

from __future__ import annotations

import time

from cascade_ilc.scenarios import paper_scenario
from cascade_ilc.tuning import tune, uncertain_plants


def run() -> dict:
    """The chosen filter and its check on the whole set."""
    sc = paper_scenario()
    plants = uncertain_plants(sc.plant, 0.2, 0.5, draws=200, seed=0)
    start = time.perf_counter()
    res = tune(sc, plants)
    out = {**res.to_dict(), "seconds": time.perf_counter() - start}
    print(out)
    return out


if __name__ == "__main__":
    run()
