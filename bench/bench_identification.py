"""Time to identify both stages of the paper's process from 100 batches of T = 200 (issue 11).

The batches are open-loop records of the true process (42)-(43) with the paper's
disturbances (44)-(45) and a PRBS valve profile (new for each batch). Timed: one call of
:func:`cascade_ilc.identification.identify` (the median of 5; ``lobo`` once in quick mode,
5 times with ``--full``), for

* ``given``: orders given, (2, 2, 1) and (1, 1, 0), k-fold validation (5 refits);
* ``bic``: orders chosen by BIC over na, nb = 1..3, delay 0..3 (36 or 27 candidates per
  stage), k-fold validation;
* ``lobo``: orders chosen by leave-one-batch-out over the same grid (100 refits per
  candidate).

Target of the issue: under 1 s for 100 batches of T = 200. Run standalone with
``python bench/bench_identification.py`` or through ``make bench``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.signal import lfilter

from cascade_ilc import paper_scenario
from cascade_ilc.identification import BatchData, identify

BATCHES, T = 100, 200


def batches(seed: int = 0) -> BatchData:
    """100 open-loop PRBS batches of the paper's true process with (44)-(45)."""
    rng = np.random.default_rng(seed)
    outer, inner = paper_scenario().plant.stages
    t = np.arange(T + 1)
    out = []
    for _ in range(BATCHES):
        u = np.repeat(rng.choice([5.0, 25.0], T // 5 + 1), 5)[: T + 1]
        y1 = lfilter(inner.B, inner.A, u) + lfilter([1], inner.A, 2 * rng.uniform(-1, 1, T + 1))
        y0 = lfilter(outer.B, outer.A, y1) + lfilter([1], outer.A, 5 * np.sin(0.05 * t))
        out.append(np.array([y0, y1, u]))
    return BatchData(("y0", "y1", "u"), tuple(out))


def _median_time(call, repeat: int):
    """Median seconds of ``repeat`` calls, and the last call's result."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def run(full: bool = False) -> dict:
    """Time the three settings; print a table.

    Parameters
    ----------
    full : bool, optional
        ``lobo`` as the median of 5 calls like the others; otherwise one call.

    Returns
    -------
    dict
        Seconds per identification of each setting, and the orders found.
    """
    data = batches()
    settings = {
        "given": dict(orders=[(2, 2, 1), (1, 1, 0)]),
        "bic": dict(max_orders=(3, 3, 3)),
        "lobo": dict(max_orders=(3, 3, 3), criterion="lobo"),
    }
    results = {}
    print(f"identify {BATCHES} batches of T = {T}, both stages of (42)-(43)")
    for name, kw in settings.items():
        repeat = 5 if full or name != "lobo" else 1
        seconds, res = _median_time(lambda kw=kw: identify(data, **kw), repeat)
        orders = [s.orders for s in res.stages]
        results[name] = {"seconds": seconds, "calls": repeat, "orders": orders}
        print(
            f"  {name:>6}: {seconds:.3f} s (median of {repeat}; target < 1 s: "
            f"{'met' if seconds < 1 else 'NOT met'})  orders {orders}"
        )
    return results


if __name__ == "__main__":
    import sys

    run(full="--full" in sys.argv)
