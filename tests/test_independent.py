"""Compare the library's closed loop against the independent oracle in independent_paper.py.

The oracle was written from the paper and the project's design notes only (now
docs/conventions.md) (dense lifted matrices,
explicit inverses at every step, plain loops for the plant).  Every test runs the same plant,
disturbances and reference through both and requires agreement to 1e-9 relative:
max |x_lib - x_ref| / max |x_ref| for x in (u, y0, y1).
"""

from __future__ import annotations

import numpy as np
import pytest
from independent_paper import lifted_A, lifted_B_inner, lifted_B_strict, paper_cascade_matrices
from independent_paper import run_paper_law as oracle

from cascade_ilc.controllers import BaselineController, IntegratedController, LoopController
from cascade_ilc.design import design_baseline, design_cascade
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate

RTOL = 1e-9

# The paper's scenario: plant (42)-(43), design model (46)-(47), Table 1.  The paper gives
# neither T nor y_r; docs/conventions.md fixes T = 200 and the injection-molding step
# 200 -> 300 at t = 100.
PAPER_PLANT = (([1.0, -1.607, 0.6086], [0.0, 1.239, -0.9282]), ([1.0, -0.85], [1.0]))
PAPER_MODEL = (([1.0, -0.995], [0.0, 0.0, 1.0]), ([1.0, -0.8], [1.0]))
PAPER_T = 200


def _cascade(stages):
    (A0, B0), (A1, B1) = stages
    return Cascade.of(SubProcess(A=A0, B=B0), SubProcess(A=A1, B=B1))


def _rel(lib, ref):
    lib = np.asarray(lib, dtype=float)
    ref = np.asarray(ref, dtype=float)
    assert lib.shape == ref.shape
    return float(np.max(np.abs(lib - ref)) / np.max(np.abs(ref)))


def _paper_signals(K, seed=20240601):
    t = np.arange(PAPER_T + 1)
    yr = np.where(t < 100, 200.0, 300.0)
    d0 = np.tile(5.0 * np.sin(0.05 * t), (K, 1))  # (44), repeatable
    rng = np.random.default_rng(seed)
    d1 = 2.0 * rng.uniform(-1.0, 1.0, size=(K, PAPER_T + 1))  # (45), fresh every t and k
    return yr, d0, d1


def _run_library(solution, plant, model, N, M, alpha, beta, gamma, yr, d0, d1, three_loop=False):
    dist = Disturbances([np.array(d0), np.array(d1)])
    if solution == "solution2":
        design = design_cascade(_cascade(model), N=N, M=M, alpha=alpha, beta=beta, gamma=gamma)
        ctrl_cls = LoopController if three_loop else IntegratedController
        ctrl = ctrl_cls(design, yr)
    else:
        design = design_baseline(_cascade(model), N=N, M=M, alpha=alpha, gamma=gamma)
        ctrl = BaselineController(design, yr)
    return simulate(ctrl, CascadePlant(_cascade(plant)), dist)


# --------------------------------------------------------------------------------------------
# Self-checks of the oracle's lifting (so a wrong oracle cannot silently agree with nothing)
# --------------------------------------------------------------------------------------------
def test_oracle_lifted_matrices_are_the_printed_ones():
    # (14) with n0 = 2, N = 3: rows "a2 a1 1 0 0", shifted by one each row.
    Ap, Af = lifted_A([1.0, 0.3, 0.2], 3)
    full = np.hstack([Ap, Af])
    expected = np.array(
        [[0.2, 0.3, 1.0, 0.0, 0.0], [0.0, 0.2, 0.3, 1.0, 0.0], [0.0, 0.0, 0.2, 0.3, 1.0]]
    )
    np.testing.assert_array_equal(full, expected)
    assert Ap.shape == (3, 2)
    # (15) with m0 = 3, N = 3: N x (N + m0 - 1), rows "b3 b2 b1 0 0".
    Bp, Bf = lifted_B_strict([0.0, 1.0, 2.0, 3.0], 3)
    full = np.hstack([Bp, Bf])
    expected = np.array(
        [[3.0, 2.0, 1.0, 0.0, 0.0], [0.0, 3.0, 2.0, 1.0, 0.0], [0.0, 0.0, 3.0, 2.0, 1.0]]
    )
    np.testing.assert_array_equal(full, expected)
    assert Bp.shape == (3, 2)
    # (17) with m1 = 1, N = 3: N x (N + m1), rows "b11 b10 0 0".
    Bp, Bf = lifted_B_inner([4.0, 5.0], 3)
    full = np.hstack([Bp, Bf])
    expected = np.array([[5.0, 4.0, 0.0, 0.0], [0.0, 5.0, 4.0, 0.0], [0.0, 0.0, 5.0, 4.0]])
    np.testing.assert_array_equal(full, expected)


def _markov(num, den, n):
    """First n impulse-response coefficients of num/den (plain recursion)."""
    h = np.zeros(n)
    for t in range(n):
        acc = num[t] if t < len(num) else 0.0
        for j in range(1, len(den)):
            if t - j >= 0:
                acc -= den[j] * h[t - j]
        h[t] = acc
    return h


def test_oracle_gains_are_toeplitz_of_the_model_responses():
    model = (([1.0, -1.5, 0.56], [0.0, 0.3, 0.2, 0.1]), ([1.0, -0.6, 0.08], [1.0, 0.5]))
    N = 6
    m = paper_cascade_matrices(model, N, 3, 1.0, 2.0, 5.0)
    (A0, B0), (A1, B1) = model
    h0 = _markov(B0, A0, N + 1)  # y0(t+i) responds to Δk y1(t+j) with h0[i - j]
    step1 = np.cumsum(_markov(B1, A1, N))  # Δk y1 responds to ΔkΔt u with the step response
    for i in range(N):
        for j in range(N):
            assert m["G0"][i, j] == pytest.approx(h0[i + 1 - j] if i + 1 - j > 0 else 0.0)
            assert m["G1"][i, j] == pytest.approx(step1[i - j] if i >= j else 0.0)


# --------------------------------------------------------------------------------------------
# The paper's scenario
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("three_loop", [False, True], ids=["integrated", "three_loop"])
def test_paper_solution2_whole_runs(three_loop):
    K = 8
    yr, d0, d1 = _paper_signals(K)
    ref = oracle(PAPER_PLANT, PAPER_MODEL, 5, 2, 1.0, 10.0, 100.0, yr, d0, d1, "solution2")
    res = _run_library(
        "solution2", PAPER_PLANT, PAPER_MODEL, 5, 2, 1.0, 10.0, 100.0, yr, d0, d1, three_loop
    )
    for lib, r in zip((res.u, res.y0, res.y1), (ref[2], ref[0], ref[1]), strict=True):
        assert _rel(lib, r) < RTOL
    sae_ref = np.abs(yr[1:] - ref[0][:, 1:]).sum(axis=1)  # (50)
    np.testing.assert_allclose(res.sae, sae_ref, rtol=RTOL)


def test_paper_solution1_first_batch():
    # Solution 1 is unstable under the paper's mismatch: |u| grows from ~2e2 at t = 20 to
    # ~4e5 at t = 60 and ~1e17 at t = 200 within the first batch (batch 2 overflows soon after,
    # which pytest's warnings-as-errors would turn into a failure).  In an unstable loop a
    # rounding difference grows at the same exponential rate as the signal itself, so the
    # relative difference stays at the rounding level (observed ~1e-13 over the whole first
    # batch): the comparison is meaningful over batch 1, but we also (a) compare the first 60
    # samples on their own, where the numbers are still moderate, and (b) normalise every
    # sample's error by the running max of |u_ref| so early samples are not hidden behind the
    # huge late values.
    yr, d0, d1 = _paper_signals(1)
    y0, y1, u = oracle(PAPER_PLANT, PAPER_MODEL, 5, 2, 1.0, 0.0, 100.0, yr, d0, d1, "solution1")
    res = _run_library("solution1", PAPER_PLANT, PAPER_MODEL, 5, 2, 1.0, None, 100.0, yr, d0, d1)
    assert _rel(res.u[:, :61], u[:, :61]) < RTOL
    assert _rel(res.y0[:, :61], y0[:, :61]) < RTOL
    assert _rel(res.y1[:, :61], y1[:, :61]) < RTOL
    running = np.maximum.accumulate(np.abs(u[0]))
    running[running == 0.0] = 1.0
    assert np.max(np.abs(res.u[0] - u[0]) / running) < RTOL
    for lib, r in zip((res.u, res.y0, res.y1), (u, y0, y1), strict=True):
        assert _rel(lib, r) < RTOL
    assert np.max(np.abs(u)) > 1e10  # it does explode, as the paper reports


# --------------------------------------------------------------------------------------------
# Other cases (all with a plant that differs from the model, except "exact_model")
# --------------------------------------------------------------------------------------------
CASES = {
    # outer n0=2, m0=3; inner n1=2, m1=1 with b10 != 0; M < N
    "higher_orders_M_lt_N": dict(
        plant=(([1.0, -1.45, 0.52], [0.0, 0.35, 0.15, 0.12]), ([1.0, -0.55, 0.06], [1.2, 0.4])),
        model=(([1.0, -1.5, 0.56], [0.0, 0.3, 0.2, 0.1]), ([1.0, -0.6, 0.08], [1.0, 0.5])),
        N=6, M=3, alpha=1.0, beta=2.0, gamma=5.0, T=60, K=5,
    ),
    # M = N with per-index weights alpha_1..N, beta_0..N-1, gamma_0..M-1
    "M_eq_N_vector_weights": dict(
        plant=(([1.0, -0.9], [0.0, 0.5, 0.2]), ([1.0, -0.5], [0.8, 0.3])),
        model=(([1.0, -0.85], [0.0, 0.6, 0.1]), ([1.0, -0.45], [1.0, 0.2])),
        N=4, M=4, alpha=[1.0, 2.0, 0.5, 3.0], beta=[5.0, 1.0, 2.0, 0.3],
        gamma=[50.0, 80.0, 100.0, 20.0], T=40, K=4,
    ),
    # M < N with per-index weights (gamma has length M).  Paper plant/model: Solution 1
    # explodes here too (|u| ~ 3e17 by batch 4, far from overflow); the relative error stays
    # at rounding level (~4e-14) for the reason given in test_paper_solution1_first_batch.
    "M_lt_N_vector_weights": dict(
        plant=(([1.0, -1.607, 0.6086], [0.0, 1.239, -0.9282]), ([1.0, -0.85], [1.0])),
        model=(([1.0, -0.995], [0.0, 0.0, 1.0]), ([1.0, -0.8], [1.0])),
        N=5, M=2, alpha=[1.0, 0.5, 2.0, 1.0, 3.0], beta=[10.0, 5.0, 1.0, 2.0, 8.0],
        gamma=[100.0, 300.0], T=50, K=4,
    ),
    "N_eq_1": dict(
        plant=(([1.0, -0.9], [0.0, 0.5]), ([1.0, -0.5], [1.0])),
        model=(([1.0, -0.85], [0.0, 0.6]), ([1.0, -0.45], [1.0])),
        N=1, M=1, alpha=1.0, beta=1.0, gamma=1.0, T=30, K=4,
    ),
    # T = 10 < N = 8: the horizon reaches past T (held reference and previous-batch y0)
    "short_T_horizon_past_T": dict(
        plant=PAPER_PLANT, model=PAPER_MODEL,
        N=8, M=3, alpha=1.0, beta=10.0, gamma=100.0, T=10, K=5,
    ),
    # plant identical to the model, no disturbance
    "exact_model": dict(
        plant=(([1.0, -1.2, 0.35], [0.0, 0.4, 0.3]), ([1.0, -0.7], [1.0, -0.2])),
        model=(([1.0, -1.2, 0.35], [0.0, 0.4, 0.3]), ([1.0, -0.7], [1.0, -0.2])),
        N=5, M=2, alpha=1.0, beta=0.5, gamma=2.0, T=40, K=4, noise=0.0,
    ),
}  # fmt: skip


def _case_signals(case, seed=7):
    T, K = case["T"], case["K"]
    t = np.arange(T + 1)
    yr = 10.0 + 5.0 * np.sin(0.2 * t) + np.where(t >= T // 2, 3.0, 0.0)
    scale = case.get("noise", 0.1)
    rng = np.random.default_rng(seed)
    d0 = np.tile(0.3 * np.sin(0.1 * t), (K, 1)) * (scale > 0) + scale * rng.normal(size=(K, T + 1))
    d1 = scale * rng.normal(size=(K, T + 1))
    return yr, d0, d1


PARAMS = [
    pytest.param(name, sol, three, id=f"{name}-{sol}{'-3loop' if three else ''}")
    for name in CASES
    for sol, three in (("solution2", False), ("solution2", True), ("solution1", False))
]


@pytest.mark.parametrize(("name", "solution", "three_loop"), PARAMS)
def test_other_cases_whole_runs(name, solution, three_loop):
    c = CASES[name]
    yr, d0, d1 = _case_signals(c)
    args = (c["plant"], c["model"], c["N"], c["M"], c["alpha"], c["beta"], c["gamma"], yr, d0, d1)
    y0, y1, u = oracle(*args, solution)
    if solution == "solution1":
        args = (*args[:5], None, *args[6:])
    res = _run_library(solution, *args, three_loop=three_loop)
    for lib, r in zip((res.u, res.y0, res.y1), (u, y0, y1), strict=True):
        assert _rel(lib, r) < RTOL


def test_solution1_grows_at_the_time_direction_pole():
    # Batch 1 follows batch 0 = zeros, so within it Solution 1 is a time-invariant loop
    # in t: the oracle's |u(t)| grows like |pole|^t at its dominant pole (real here: the
    # ratio |u(t+1)/u(t)| settles to 12 digits by t = 150). time_direction computes that
    # pole from the design and the plant, without simulating.
    from cascade_ilc import time_direction

    yr = _paper_signals(1)[0]
    zero = np.zeros((1, PAPER_T + 1))
    u = oracle(PAPER_PLANT, PAPER_MODEL, 5, 2, 1.0, 0.0, 100.0, yr, zero, zero, "solution1")[2]
    rate = (abs(u[0, 200]) / abs(u[0, 150])) ** (1 / 50)  # 1.2063962355 (as cited in test_cli)
    design = design_baseline(_cascade(PAPER_MODEL), N=5, M=2, alpha=1.0, gamma=100.0)
    assert time_direction(design, _cascade(PAPER_PLANT)).radius == pytest.approx(rate, rel=1e-9)
