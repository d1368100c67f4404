"""Benchmark of the closed-loop engine against a compiled reference kernel.

Prints, in one run on this machine, closed-loop samples per second of

- the pure-Python step-by-step loop (``simulate`` with ``IntegratedController``),
- the compiled engine on one run (paper scenario, T = 200, K = 50),
- an ensemble of E = 1000 runs,
- a long batch (T = 1e5, K = 5) and a long campaign (T = 200, K = 1e4, SAE only),
- the step-by-step API's cost per call (``IntegratedController.step`` and
  ``BaselineController.step``),

each beside the reference kernel ``ref_kernel.c`` (the same arithmetic: the collapsed
law plus the CARMA recursion, a plain C loop compiled here with gcc -O3
-march=native and called through ctypes), with its ratio and the peak memory of the
call (tracemalloc: numpy's arrays are traced). Then how the cost grows with T, K, E
and N, the resident memory of campaigns of growing K, and whether a fresh
``cascade-ilc reproduce`` spends less time compiling and simulating than drawing its
figures (cold and warm numba cache).

Run ``python bench/bench_engine.py`` or ``make bench``.
"""

from __future__ import annotations

import ctypes
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numba
import numpy as np

from cascade_ilc import (
    BaselineController,
    CascadePlant,
    DisturbanceDraw,
    Disturbances,
    IntegratedController,
    design_cascade,
    paper_scenario,
    perturbed_plants,
    simulate,
    simulate_ensemble,
)
from cascade_ilc.design import CascadeDesign
from cascade_ilc.scenarios import make_design
from cascade_ilc.simulation import DIVERGENCE_LIMIT

HERE = Path(__file__).resolve().parent


def law(design, reference, stages=2):
    """A fresh controller of ``design``: what simulate() compiles (it advances it)."""
    if isinstance(design, CascadeDesign):
        return IntegratedController(design, reference)
    return BaselineController(design, reference, stages=stages)


def engine_run(design, reference, plant, dist, keep="all"):
    """One run of the compiled engine, from a fresh controller."""
    return simulate(law(design, reference, len(plant.stages)), plant, dist, keep=keep)


def engine_ensemble(design, reference, plants, dist, keep="all"):
    """An ensemble of the compiled engine (the controller is not advanced)."""
    S = len((plants[0] if isinstance(plants, list | tuple) else plants).stages)
    return simulate_ensemble(law(design, reference, S), plants, dist, keep=keep)


PAPER = paper_scenario()
SPECS = PAPER.disturbances
SOL2 = make_design(PAPER, "solution2")
SOL1 = make_design(PAPER, "solution1")


# -- the reference kernel ------------------------------------------------------------------


def layout(design, reference, cascades, d) -> tuple:
    """The arguments of ``ref_run`` (ref_kernel.c) up to ``d``, for these inputs."""
    law = design.law
    S = len(cascades[0].stages)
    E = max(len(cascades), d.shape[0])
    T, K = reference.size - 1, d.shape[2]
    n = np.array([max(c.stages[i].n for c in cascades) for i in range(S)], dtype=np.int64)
    m = np.array([max(c.stages[i].m for c in cascades) for i in range(S)], dtype=np.int64)
    A = np.zeros((len(cascades), S, n.max() + 1))
    B = np.zeros((len(cascades), S, m.max() + 1))
    for e, c in enumerate(cascades):
        for i, st in enumerate(c.stages):
            A[e, i, : st.A.size] = st.A
            B[e, i, : st.B.size] = st.B
    widths = np.array([c.shape[1] for c in law.outputs], dtype=np.int64)
    coef = np.zeros((widths.size, max(1, widths.max())))
    for i, c in enumerate(law.outputs):
        coef[i, : c.shape[1]] = c[0]
    last = np.array(law.output_last, dtype=np.int64)
    q = law.moves.shape[1]
    P = int(max(n.max(), m.max(), (widths - last).max(), q + 1)) + 1
    yr = np.ascontiguousarray(reference, dtype=float)
    args = (
        E, S, T, K, P, len(cascades), n.max(), m.max(), A, B, n, m,
        law.N, widths.size, coef.shape[1], q, np.array(law.error[0]),
        np.arange(widths.size, dtype=np.int64), last, widths, coef,
        np.ascontiguousarray(law.moves[0]), yr, np.concatenate([yr, np.full(law.N, yr[-1])]),
        d.shape[0], np.ascontiguousarray(d),
    )  # fmt: skip
    return args


class RefKernel:
    """``ref_kernel.c`` compiled into a temporary directory, called through ctypes."""

    def __init__(self) -> None:
        if shutil.which("gcc") is None:
            raise RuntimeError("the reference kernel is compiled with gcc, which is not on PATH")
        self.dir = tempfile.mkdtemp(prefix="cascade_ilc_ref_")
        lib = Path(self.dir) / "ref_kernel.so"
        cmd = ["gcc", "-O3", "-march=native", "-shared", "-fPIC", "-o", str(lib)]
        subprocess.run([*cmd, str(HERE / "ref_kernel.c"), "-lm"], check=True)
        self.lib = ctypes.CDLL(str(lib))
        f64 = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        i64 = np.ctypeslib.ndpointer(np.int64, flags="C_CONTIGUOUS")
        c_int, c_dbl = ctypes.c_int, ctypes.c_double
        self.lib.ref_run.restype = c_int
        self.lib.ref_run.argtypes = [
            *[c_int] * 5,  # E, S, T, K, P
            *[c_int] * 3,
            f64,
            f64,
            i64,
            i64,  # EA, na, nb, A, B, n, m
            *[c_int] * 4,
            f64,
            i64,
            i64,
            i64,
            f64,
            f64,  # N, L, pmax, q, law
            f64,
            f64,  # yr, yr_ext
            c_int,
            f64,  # Ed, d
            ctypes.c_void_p,
            f64,
            i64,
            c_dbl,  # y_out, sae, status, limit
        ]

    def close(self) -> None:
        """Remove the compiled library."""
        shutil.rmtree(self.dir, ignore_errors=True)

    def bind(self, design, reference, cascades, d, *, store: bool):
        """A call of the closed loop on these inputs, laid out once (not timed).

        ``d`` is ``(1 or E, S, K, T+1)``. The call allocates its outputs (the SAE, and
        every signal when ``store``) and returns ``(sae, y or None)``.
        """
        args = layout(design, reference, cascades, d)
        E, S, T, K = args[:4]
        call = self.lib.ref_run

        def run():
            y = np.empty((E, S + 1, K, T + 1)) if store else None
            sae = np.empty((E, K))
            status = np.empty((E, 3), dtype=np.int64)
            rc = call(*args, None if y is None else y.ctypes.data, sae, status, DIVERGENCE_LIMIT)
            assert rc == 0, "the reference kernel could not allocate its buffers"
            return sae, y

        return run

    def run(self, design, reference, cascades, d, *, store: bool):
        """One call of :meth:`bind`'s closed loop."""
        return self.bind(design, reference, cascades, d, store=store)()


# -- measuring -----------------------------------------------------------------------------


def best_of(fn, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls (after one untimed warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def paired(fn, ref_fn, repeats: int) -> tuple[float, float]:
    """Smallest wall times of ``fn`` and ``ref_fn``, called in turn.

    Both see the same load of a shared machine, so their ratio is steadier than that
    of separate timings.
    """
    fn()
    ref_fn()
    best = best_ref = float("inf")
    for _ in range(repeats):
        a = time.perf_counter()
        fn()
        b = time.perf_counter()
        ref_fn()
        c = time.perf_counter()
        best, best_ref = min(best, b - a), min(best_ref, c - b)
    return best, best_ref


def peak_mb(fn) -> float:
    """Peak of traced allocations (numpy arrays included) during one call, in MB."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def ref_for(T: int) -> np.ndarray:
    """The paper's reference shape (200, then 300 from half-way) over T + 1 samples."""
    return np.where(np.arange(T + 1) < (T + 1) // 2, 200.0, 300.0)


def draw4(K: int, T: int, seeds) -> np.ndarray:
    """Disturbances of every member, stacked ``(E, S, K, T + 1)``, for the kernel."""
    return np.stack([Disturbances.draw(SPECS, K, T, s).d for s in seeds])


ROWS: list[dict] = []


def measure(name, samples, fn, ref_fn, repeats, note=""):
    """Time ``fn`` against the reference kernel's ``ref_fn``; print and keep the line."""
    seconds, ref_seconds = paired(fn, ref_fn, repeats)
    memory = peak_mb(fn)
    r = {
        "case": name,
        "samples": samples,
        "seconds": seconds,
        "samples_per_s": samples / seconds,
        "ns_per_sample": seconds / samples * 1e9,
        "ref_seconds": ref_seconds,
        "ref_samples_per_s": samples / ref_seconds,
        "ratio_to_ref": ref_seconds / seconds,
        "peak_mb": memory,
        "note": note,
    }
    ROWS.append(r)
    print(
        f"{name:<50} {r['samples_per_s']:10.3g} {r['ref_samples_per_s']:10.3g} "
        f"{r['ratio_to_ref']:7.4f} {r['ns_per_sample']:9.1f} {memory:8.1f}  {note}",
        flush=True,
    )
    return r


def header():
    """Print the main table's header."""
    print(
        f"{'case':<50} {'samples/s':>10} {'ref kern/s':>10} {'ratio':>7} {'ns/sample':>9} "
        f"{'peak MB':>8}"
    )


# -- the cases -----------------------------------------------------------------------------


def kernel_on(ref_kernel, design, reference, cascades, d, store):
    """A call of the reference kernel on the same inputs (laid out beforehand)."""
    return ref_kernel.bind(design, reference, cascades, d, store=store)


def python_loop(ref_kernel):
    """The loop a user would write: simulate() with a step-by-step controller."""
    T, K = PAPER.T, 50
    dist = Disturbances.draw(SPECS, K, T, 0)
    n = K * (T + 1)
    ref = kernel_on(ref_kernel, SOL2, PAPER.reference, (PAPER.plant,), dist.d[None], True)
    for name, kind in (("IntegratedController", IntegratedController),):

        def go(kind=kind):
            simulate(kind(SOL2, PAPER.reference), CascadePlant(PAPER.plant), dist, engine="python")

        measure(f"pure-Python loop: simulate() + {name}", n, go, ref, 1, "T=200, K=50")


def one_run(ref_kernel):
    """One run of the paper scenario, T = 200, K = 50."""
    T, K = PAPER.T, 50
    dist = Disturbances.draw(SPECS, K, T, 0)
    d4 = dist.d[None]
    n = K * (T + 1)
    _, y_ref = ref_kernel.run(SOL2, PAPER.reference, (PAPER.plant,), d4, store=True)
    res = engine_run(SOL2, PAPER.reference, PAPER.plant, dist)
    agree = float(np.max(np.abs(res.u - y_ref[0, 2]) / np.max(np.abs(res.u))))
    print(f"  (engine and reference kernel agree on u to {agree:.1e} relative)")
    out = {}
    for key, design, keep, name in (
        ("all", SOL2, "all", "engine, one run (paper, T=200, K=50), keep all"),
        ("sae", SOL2, "sae", "engine, one run, SAE only"),
        ("baseline", SOL1, "all", "engine, one run, Solution 1 (baseline), keep all"),
    ):

        def go(design=design, keep=keep):
            engine_run(design, PAPER.reference, PAPER.plant, dist, keep=keep)

        ref = kernel_on(ref_kernel, design, PAPER.reference, (PAPER.plant,), d4, keep == "all")
        out[key] = measure(name, n, go, ref, 200)
    return out, agree


def ensemble(ref_kernel):
    """E = 1000 runs of the paper design: noise seeds, perturbed plants."""
    T, K, E = PAPER.T, 50, 1000
    n = E * K * (T + 1)
    seeds = range(E)
    draw = DisturbanceDraw(SPECS, K, tuple(seeds))
    d4 = draw4(K, T, seeds)
    dists = [Disturbances(list(d4[e]), K) for e in range(E)]
    plants = perturbed_plants(PAPER.plant, E, 0.05, seed=0)
    out = {}
    cases = (
        ("given_all", dists, "all", (PAPER.plant,), "given disturbances, keep all", ""),
        ("given_sae", dists, "sae", (PAPER.plant,), "given disturbances, SAE only", ""),
        ("drawn_all", draw, "all", (PAPER.plant,), "drawn by seed, keep all", "draws the noise"),
        ("drawn_sae", draw, "sae", (PAPER.plant,), "drawn by seed, SAE only", "draws the noise"),
        ("plants_sae", dists, "sae", plants, "perturbed plants + noise, SAE only", ""),
    )
    for key, dist, keep, cascades, name, note in cases:
        ens_plants = cascades if len(cascades) > 1 else cascades[0]

        def go(dist=dist, keep=keep, ens_plants=ens_plants):
            engine_ensemble(SOL2, PAPER.reference, ens_plants, dist, keep=keep)

        ref = kernel_on(ref_kernel, SOL2, PAPER.reference, cascades, d4, keep == "all")
        out[key] = measure(f"ensemble E=1000, {name}", n, go, ref, 2, note)
    res = engine_ensemble(SOL2, PAPER.reference, PAPER.plant, draw, keep="sae")
    s = res.summary()
    print(
        f"  (SAE over the 1000 seeds, batch 1 / 5 / 50: mean {s.mean[0]:.1f} / {s.mean[4]:.1f}"
        f" / {s.mean[-1]:.1f}, std {s.std[-1]:.1f}, worst {s.worst[-1]:.1f})"
    )
    return out


def long_runs(ref_kernel):
    """A long batch (T = 1e5, K = 5) and a long campaign (T = 200, K = 1e4, SAE only)."""
    out = {}
    T, K = 100_000, 5
    ref = ref_for(T)
    dist = Disturbances.draw(SPECS, K, T, 0)
    out["long_batch"] = measure(
        "long batch T=1e5, K=5, keep all",
        K * (T + 1),
        lambda: engine_run(SOL2, ref, PAPER.plant, dist),
        kernel_on(ref_kernel, SOL2, ref, (PAPER.plant,), dist.d[None], True),
        5,
    )
    T, K = PAPER.T, 10_000
    given = Disturbances.draw(SPECS, K, T, 0)
    ref_fn = kernel_on(ref_kernel, SOL2, PAPER.reference, (PAPER.plant,), given.d[None], False)
    draw = DisturbanceDraw(SPECS, K, 0)
    for key, dist, name, note in (
        ("campaign", draw, "drawn", "draws the noise"),
        ("campaign_given", given, "given", ""),
    ):
        out[key] = measure(
            f"long campaign T=200, K=1e4, SAE only, {name}",
            K * (T + 1),
            lambda dist=dist: engine_run(SOL2, PAPER.reference, PAPER.plant, dist, keep="sae"),
            ref_fn,
            5,
            note,
        )
    return out


def step_api(ref_ns):
    """Median cost per call of step() (and of step() + observe_inner()), as a machine calls them."""
    T = PAPER.T
    out = {}
    rng = np.random.default_rng(0)
    ys = (rng.normal(size=(2, T + 1)) * 10 + 200).tolist()

    def per_call(ctrl, batches=5):
        # the median over calls: one stall of the machine must not swing the figure
        steps, pairs = [], []
        clock = time.perf_counter
        for _ in range(batches):
            ctrl.start_batch()
            for t in range(T + 1):
                a = clock()
                ctrl.step(ys[0][t])
                b = clock()
                ctrl.observe_inner(ys[1][t])
                c = clock()
                steps.append(b - a)
                pairs.append(c - a)
            ctrl.end_batch()
        return float(np.median(steps)), float(np.median(pairs))

    clock_cost = min(-(time.perf_counter() - time.perf_counter()) for _ in range(1000))
    cases = {
        "IntegratedController (matrix form)": IntegratedController(SOL2, PAPER.reference),
        "BaselineController (matrix form)": BaselineController(SOL1, PAPER.reference),
    }
    print(f"{'step-by-step API':<52} {'step() us':>10} {'+observe us':>11} {'kernel/step':>11}")
    for name, ctrl in cases.items():
        per_call(ctrl, 1)  # warm up
        step, pair = per_call(ctrl)
        step -= clock_cost
        pair -= clock_cost
        out[name] = {
            "step_us": step * 1e6,
            "step_and_observe_us": pair * 1e6,
            "ratio_to_ref_per_sample": ref_ns * 1e-9 / pair,
        }
        print(f"{name:<52} {step * 1e6:10.3f} {pair * 1e6:11.3f} {ref_ns * 1e-9 / pair:11.4f}")
    return out


def scaling(ref_kernel):
    """Cost per sample as T, K, E and N grow (SAE only, so that memory is not the cost)."""
    table = []
    print(
        f"{'grows':<6} {'value':>8} {'samples':>10} {'engine s':>9} {'ns/sample':>9} "
        f"{'ref ns':>7} {'peak MB':>8}"
    )

    def add(what, value, design, T, K, E):
        ref = ref_for(T)
        draw = DisturbanceDraw(SPECS, K, tuple(range(E)))
        n = E * K * (T + 1)

        def go():
            engine_ensemble(design, ref, PAPER.plant, draw, keep="sae")

        ref_fn = kernel_on(ref_kernel, design, ref, (PAPER.plant,), draw4(K, T, range(E)), False)
        sec, ref_sec = paired(go, ref_fn, max(2, min(50, int(4e6 // n))))
        mem = peak_mb(go)
        r = {
            "grows": what,
            "value": value,
            "samples": n,
            "seconds": sec,
            "ns_per_sample": sec / n * 1e9,
            "ref_ns_per_sample": ref_sec / n * 1e9,
            "peak_mb": mem,
        }
        table.append(r)
        print(
            f"{what:<6} {value:>8} {n:>10} {sec:9.4f} {r['ns_per_sample']:9.1f} "
            f"{r['ref_ns_per_sample']:7.1f} {mem:8.2f}"
        )

    for T in (100, 1_000, 10_000, 100_000):
        add("T", T, SOL2, T, 5, 1)
    for K in (10, 100, 1_000, 10_000):
        add("K", K, SOL2, 200, K, 1)
    for E in (10, 100, 1_000):
        add("E", E, SOL2, 200, 20, E)
    w = PAPER.design
    for N in (5, 10, 20, 40, 80):
        design = design_cascade(PAPER.model, N, 2, w.alpha[0], w.beta[0], w.gamma[0])
        add("N", N, design, 200, 50, 1)
    return table


CAMPAIGN_RSS = """
import sys, time
from cascade_ilc import DisturbanceDraw, paper_scenario, simulate
from cascade_ilc.scenarios import make_controller


def peak_rss_mb():  # VmHWM: this process's peak resident set (reset at exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024


p = paper_scenario()
simulate(make_controller(p, "solution2"), p.plant, DisturbanceDraw(p.disturbances, 2, 0))
before = peak_rss_mb()
K = int(sys.argv[1])
t = time.perf_counter()
c = make_controller(p, "solution2")
simulate(c, p.plant, DisturbanceDraw(p.disturbances, K, 0), keep="sae")
t = time.perf_counter() - t
print(before, peak_rss_mb(), t)
"""


def campaign_memory():
    """Peak resident memory of a fresh process running a campaign of K batches, SAE only."""
    out = []
    print(f"{'K':>8} {'peak RSS before MB':>19} {'peak RSS after MB':>18} {'seconds':>8}")
    for K in (1_000, 10_000, 100_000):
        res = subprocess.run(
            [sys.executable, "-c", CAMPAIGN_RSS, str(K)], check=True, capture_output=True, text=True
        )
        before, after, sec = res.stdout.split()
        r = {
            "K": K,
            "rss_before_mb": float(before),
            "rss_after_mb": float(after),
            "seconds": float(sec),
        }
        out.append(r)
        print(f"{K:>8} {r['rss_before_mb']:19.1f} {r['rss_after_mb']:18.1f} {r['seconds']:8.2f}")
    return out


REPRODUCE = """
import json, sys, time
t0 = time.perf_counter()
import cascade_ilc.cli as cli
t_import = time.perf_counter() - t0
phases = {"simulate": 0.0, "figures": 0.0}
def timed(name, fn):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            phases[name] += time.perf_counter() - start
    return wrapper
cli.run_scenario = timed("simulate", cli.run_scenario)
cli._figures = timed("figures", cli._figures)
engine = sys.argv[2]
if engine == "python":
    import functools
    cli.run_scenario = timed("simulate", functools.partial(
        __import__("cascade_ilc.scenarios").scenarios.run_scenario, engine="python"))
import contextlib, io
with contextlib.redirect_stdout(io.StringIO()):
    status = cli.main(["reproduce", "--out", sys.argv[1]])
phases["import"] = t_import
phases["total"] = time.perf_counter() - t0
phases["status"] = status
print(json.dumps(phases))
"""


def reproduce():
    """Phases of a fresh ``cascade-ilc reproduce``: compiling + simulating vs figures."""
    out = {}
    cache = tempfile.mkdtemp(prefix="cascade_ilc_numba_cache_")
    outdir = tempfile.mkdtemp(prefix="cascade_ilc_reproduce_")
    try:
        runs = [
            ("cold numba cache", cache, "auto"),
            ("warm numba cache", cache, "auto"),
            ("warm, second time", cache, "auto"),
            ("pure Python", cache, "python"),
        ]
        print(
            f"{'cascade-ilc reproduce':<24} {'import s':>8} {'compile+simulate s':>18} "
            f"{'figures s':>9} {'total s':>8}"
        )
        for name, cdir, eng in runs:
            env = dict(os.environ, NUMBA_CACHE_DIR=cdir)
            start = time.perf_counter()
            res = subprocess.run(
                [sys.executable, "-c", REPRODUCE, outdir, eng],
                env=env,
                check=True,
                capture_output=True,
                text=True,
            )
            wall = time.perf_counter() - start
            phases = json.loads(res.stdout.strip().splitlines()[-1])
            phases["wall"] = wall
            out[name] = phases
            print(
                f"{name:<24} {phases['import']:8.2f} {phases['simulate']:18.3f} "
                f"{phases['figures']:9.2f} {wall:8.2f}"
            )
        warm = out["warm numba cache"]
        out["warm_simulate_less_than_figures"] = warm["simulate"] < warm["figures"]
        print(
            f"  with the cache warm, compiling + simulating ({warm['simulate']:.3f} s) "
            f"{'<' if out['warm_simulate_less_than_figures'] else '>='} drawing the figures "
            f"({warm['figures']:.2f} s)"
        )
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(outdir, ignore_errors=True)
    return out


# -- the floor: a plain C program of the same loop, and the targets of issue 10 --------------


class Floor:
    """``floor.c`` compiled once (gcc -O3 -march=native): the whole simulation in C."""

    def __init__(self) -> None:
        if shutil.which("gcc") is None:
            raise RuntimeError("the floor is compiled with gcc, which is not on PATH")
        self.dir = Path(tempfile.mkdtemp(prefix="cascade_ilc_floor_"))
        self.exe = self.dir / "floor"
        cmd = ["gcc", "-O3", "-march=native", "-I", str(HERE), "-o", str(self.exe)]
        subprocess.run([*cmd, str(HERE / "floor.c"), "-lm"], check=True)
        self.count = 0

    def close(self) -> None:
        """Remove the program and its inputs."""
        shutil.rmtree(self.dir, ignore_errors=True)

    def inputs(self, design, reference, cascades, d, *, store: bool = False) -> Path:
        """Write the inputs of one simulation to a file; return its path."""
        args = layout(design, reference, cascades, d)
        self.count += 1
        path = self.dir / f"input{self.count}.bin"
        with open(path, "wb") as fh:
            head = [*args[:8], *args[12:16], args[24], int(store)]
            np.array(head, dtype=np.int64).tofile(fh)
            for a in (*args[8:12], *args[16:24], args[25]):
                np.ascontiguousarray(a).tofile(fh)
        return path

    def run(self, path: Path, repeats: int) -> tuple[float, float]:
        """Best seconds of one simulation over ``repeats``, and the sum of its SAE."""
        out = subprocess.run(
            [str(self.exe), str(path), str(repeats)], check=True, capture_output=True, text=True
        )
        seconds, total = out.stdout.split()
        return float(seconds), float(total)


def versus_floor(fn, floor: Floor, path: Path, rounds: int, inner: int) -> dict:
    """Interleaved: ``rounds`` times the best of ``inner`` calls of ``fn``, then the floor.

    Both see the same load of the shared machine; the best of each is kept.
    """
    fn()
    best = best_floor = float("inf")
    for _ in range(rounds):
        for _ in range(inner):
            a = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - a)
        best_floor = min(best_floor, floor.run(path, inner)[0])
    return {"seconds": best, "floor_seconds": best_floor, "ratio_to_floor": best_floor / best}


TARGETS: list[dict] = []


def target(name: str, value: float, goal: str, ok: bool, note: str = "") -> None:
    """Print one measured figure beside its target and keep it."""
    TARGETS.append({"figure": name, "value": value, "target": goal, "met": ok, "note": note})
    print(f"{name:<58} {value:9.3g}  target {goal:<8} {'met' if ok else 'NOT met':<8} {note}")


def engine_targets(floor: Floor, full: bool) -> dict:
    """Every figure of the engine's targets (issue 10, item 2) beside its target."""
    T = PAPER.T
    rounds = 5 if full else 3
    out = {"load_before": os.getloadavg()[0]}
    print(f"{'figure':<58} {'value':>9}  (ratio = floor time / engine time)")

    def sae_only(design, dist, plants=PAPER.plant, ensemble=False):
        if ensemble:
            return lambda: engine_ensemble(design, PAPER.reference, plants, dist, keep="sae")
        return lambda: engine_run(design, PAPER.reference, plants, dist, keep="sae")

    for K, goal, inner in ((1000, 1.0, 5), (50, 0.8, 50)):
        dist = Disturbances.draw(SPECS, K, T, 0)
        fn = sae_only(SOL2, dist)
        path = floor.inputs(SOL2, PAPER.reference, (PAPER.plant,), dist.d[None])
        r = versus_floor(fn, floor, path, rounds, inner)
        total = float(np.sum(fn().sae))
        r["sae_rel_diff"] = abs(total - floor.run(path, 1)[1]) / total
        out[f"one_run_K{K}"] = r
        target(
            f"one run T=200, K={K}, SAE only: engine vs C floor", r["ratio_to_floor"],
            f">= {goal}", r["ratio_to_floor"] >= goal, f"SAE equal to {r['sae_rel_diff']:.0e}",
        )  # fmt: skip
    E, K = 1000, 50
    d4 = draw4(K, T, range(E))
    dists = [Disturbances(list(d4[e]), K) for e in range(E)]
    fn = sae_only(SOL2, dists, ensemble=True)
    path = floor.inputs(SOL2, PAPER.reference, (PAPER.plant,), d4)
    r = versus_floor(fn, floor, path, 2, 1)
    total = float(np.sum(fn().sae))
    r["sae_rel_diff"] = abs(total - floor.run(path, 1)[1]) / total
    out["ensemble_E1000"] = r
    target(
        "ensemble E=1000, K=50, SAE only, one core: vs C floor", r["ratio_to_floor"], ">= 2.0",
        r["ratio_to_floor"] >= 2.0, f"SAE equal to {r['sae_rel_diff']:.0e}",
    )  # fmt: skip
    K = 1000
    given = Disturbances.draw(SPECS, K, T, 0)
    draw = DisturbanceDraw(SPECS, K, 0)
    from cascade_ilc import LearningFilter

    w = PAPER.design
    filtered = design_cascade(
        PAPER.model, w.N, w.M, w.alpha, w.beta, w.gamma, learning_filter=LearningFilter(1.0, 2)
    )
    seeds = range(250)
    base = sae_only(SOL2, given)
    ens_base = sae_only(SOL2, dists, ensemble=True)  # the lane kernel
    pairs = {
        "learning filter / unfiltered (T=200, K=1000)": (sae_only(filtered, given), base, 1.3),
        "learning filter / unfiltered, ensemble E=1000, K=50": (
            sae_only(filtered, dists, ensemble=True),
            ens_base,
            1.3,
        ),
        "drawn / given disturbances (T=200, K=1000)": (sae_only(SOL2, draw), base, 1.2),
        "drawn / given disturbances, ensemble (E=250, K=50)": (
            sae_only(SOL2, DisturbanceDraw(SPECS, 50, tuple(seeds)), ensemble=True),
            sae_only(SOL2, [Disturbances.draw(SPECS, 50, T, s) for s in seeds], ensemble=True),
            1.2,
        ),
    }
    for name, (fn, ref_fn, goal) in pairs.items():
        sec, sec_base = paired(fn, ref_fn, (5 if ref_fn is base else 2) * rounds)
        out[name] = {"seconds": sec, "base_seconds": sec_base, "ratio": sec / sec_base}
        target(name, sec / sec_base, f"<= {goal}", sec / sec_base <= goal)
    out["load_after"] = os.getloadavg()[0]
    print(
        f"(load average {out['load_before']:.1f} before these figures, {out['load_after']:.1f} "
        f"after, on {os.cpu_count()} cores: every ratio is the best of interleaved repeats)"
    )
    return out


def machine():
    """What the figures were measured on."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gcc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "gcc": gcc.splitlines()[0] if gcc else "?",
    }


def run(full: bool = False) -> dict:
    """Print every target figure beside its target; with ``full`` the long tables too."""
    info = machine()
    print(", ".join(f"{k} {v}" for k, v in info.items()))
    print(f"load average {os.getloadavg()[0]:.1f} (a shared machine: ratios are interleaved)")
    start = time.perf_counter()
    engine_run(SOL2, PAPER.reference, PAPER.plant, Disturbances.zeros(1, PAPER.T))
    print(f"first engine call in this process: {time.perf_counter() - start:.2f} s\n")
    TARGETS.clear()
    floor = Floor()
    try:
        result = {"machine": info, "engine_targets": engine_targets(floor, full)}
    finally:
        floor.close()
    if full:
        result.update(_full())
    result["targets"] = list(TARGETS)
    result["peak_rss_mb_this_process"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _full() -> dict:
    """The long tables: every case against the ctypes kernel, scaling, memory, caches."""
    ref_kernel = RefKernel()
    try:
        header()
        ROWS.clear()
        one, agree = one_run(ref_kernel)
        ref_ns = one["sae"]["ref_seconds"] / one["sae"]["samples"] * 1e9
        python_loop(ref_kernel)
        ens = ensemble(ref_kernel)
        long = long_runs(ref_kernel)
        print()
        api = step_api(ref_ns)
        print("\ncost as T, K, E, N grow (engine, SAE only; ref = the C kernel, given d)")
        table = scaling(ref_kernel)
        print("\nresident memory of a fresh process, campaign T=200, SAE only")
        rss = campaign_memory()
        print()
        rep = reproduce()
    finally:
        ref_kernel.close()
    return {
        "engine_ref_agreement": agree,
        "one_run": one,
        "ensemble": ens,
        "rows": list(ROWS),
        "step_api": api,
        "scaling": table,
        "campaign_rss": rss,
        "reproduce": rep,
        "long": long,
    }


if __name__ == "__main__":
    result = run(full="--full" in sys.argv)
    out = HERE.parent / "out" / "bench_engine.json"
    out.parent.mkdir(exist_ok=True)
    sys.path.insert(0, str(HERE))
    from run import _plain

    out.write_text(json.dumps(_plain(result), indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out}")
