"""The library's cascade law for S = 3 and 4 stages against the oracle in independent_chain.py.

The oracle was written from docs/multistage.md alone: predictions by forward simulation of the
batch-increment equations, the cost minimized by least squares at every sample (no banded
matrices, no P recursion, no closed form). The library's integrated law and its S + 1 loops must
both agree with it to 1e-9 relative in closed loop, with model/plant mismatch, a repeatable
disturbance and fresh noise: max |x_lib - x_ref| / max |x_ref| for every output and u.
"""

from __future__ import annotations

import numpy as np
import pytest
from independent_chain import run_chain_law

from cascade_ilc import (
    Cascade,
    CascadePlant,
    Disturbances,
    IntegratedController,
    LoopController,
    SubProcess,
    design_cascade,
    simulate,
)

RTOL = 1e-9

# Illustrative chains (not from the paper): valve -> hydraulic -> nozzle -> cavity pressure,
# orders chosen to exercise every window (n_j = 2, m_j = 2 or 3, an inner b_0 != 0).
PLANT3 = [
    ([1.0, -1.5, 0.58], [0.0, 0.42, 0.1]),
    ([1.0, -0.72], [0.0, 0.9, 0.25]),
    ([1.0, -0.55], [1.1, 0.3]),
]
MODEL3 = [
    ([1.0, -0.93], [0.0, 0.5]),
    ([1.0, -0.7], [0.0, 1.0, 0.2]),
    ([1.0, -0.5, 0.06], [1.0]),
]
PLANT4 = [([1.0, -0.8], [0.0, 0.5]), *PLANT3]
MODEL4 = [([1.0, -0.75], [0.0, 0.45, 0.1]), *MODEL3]


def _cascade(stages):
    return Cascade(tuple(SubProcess(A, B) for A, B in stages))


def _signals(S, K, T, seed):
    t = np.arange(T + 1)
    yr = np.where(t < T // 2, 1.0, 1.5)
    rng = np.random.default_rng(seed)
    d = 0.02 * rng.uniform(-1.0, 1.0, size=(S, K, T + 1))  # fresh every t and k
    d[0] += 0.05 * np.sin(0.2 * t)  # repeatable, outermost stage
    return yr, d


def _rel(lib, ref):
    return float(np.max(np.abs(np.asarray(lib) - ref)) / np.max(np.abs(ref)))


CASES = [
    # S, plant, model, N, M, alpha, beta, gamma
    (3, PLANT3, MODEL3, 5, 2, 1.0, 2.0, 5.0),
    (3, PLANT3, MODEL3, 4, 4, 1.0, [[3.0], [0.5]], 1.0),  # one beta per stage, M = N
    (3, PLANT3, MODEL3, 6, 1, np.linspace(1.0, 2.0, 6), [[1.0] * 6, [4.0] * 6], 10.0),
    (4, PLANT4, MODEL4, 5, 3, 1.0, 5.0, 3.0),
]


@pytest.mark.parametrize("form", [IntegratedController, LoopController], ids=["law", "loops"])
@pytest.mark.parametrize("case", CASES, ids=["S3", "S3-beta-rows-M=N", "S3-weights", "S4"])
def test_closed_loop_equals_the_oracle(form, case):
    S, plant, model, N, M, alpha, beta, gamma = case
    T, K = 30, 4
    yr, d = _signals(S, K, T, seed=7 + S)
    y_ref, u_ref = run_chain_law(plant, model, N, M, alpha, beta, gamma, yr, d)
    sae = np.abs(y_ref[0, :, 1:] - yr[1:]).sum(axis=1)  # (50)
    assert sae[-1] < 0.7 * sae[0]  # the oracle learns (a broken oracle cannot agree by chance)
    design = design_cascade(_cascade(model), N=N, M=M, alpha=alpha, beta=beta, gamma=gamma)
    res = simulate(form(design, yr), CascadePlant(_cascade(plant)), Disturbances(list(d)))
    assert _rel(res.u, u_ref) < RTOL
    for i in range(S):
        assert _rel(res.y[i], y_ref[i]) < RTOL


def test_the_oracle_is_the_two_stage_oracle_for_S_2():
    # A cross-check of the two oracles, written independently: for S = 2 they must agree.
    from independent_paper import run_paper_law

    plant = [([1.0, -1.607, 0.6086], [0.0, 1.239, -0.9282]), ([1.0, -0.85], [1.0])]  # (42)-(43)
    model = [([1.0, -0.995], [0.0, 0.0, 1.0]), ([1.0, -0.8], [1.0])]  # (46)-(47)
    yr, d = _signals(2, 3, 40, seed=3)
    y, u = run_chain_law(plant, model, 5, 2, 1.0, 10.0, 100.0, 200 * yr, 5 * d)  # Table 1
    y0, y1, u2 = run_paper_law(plant, model, 5, 2, 1.0, 10.0, 100.0, 200 * yr, 5 * d[0], 5 * d[1])
    assert _rel(u, u2) < RTOL and _rel(y[0], y0) < RTOL and _rel(y[1], y1) < RTOL
