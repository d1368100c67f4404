"""A compiled closed-loop engine for linear CARMA plants, ensembles and long campaigns.

Once a design is made, the control law (33) (or Solution 1's) is the fixed linear
combination :class:`~cascade_ilc.law.CollapsedLaw` of a few regressors, and a CARMA
plant (1)-(2) is a short recursion per stage: one closed-loop sample is a few dozen
multiply-adds. :func:`simulate_fast` and :func:`simulate_fast_ensemble` run exactly
that arithmetic in a loop compiled by numba (``@njit(cache=True)``: the machine code
is kept on disk, so a second process start does not compile again), for any number
of stages ``S >= 2``, any orders of the true process, the cascade law and the
baseline. Their results equal :func:`~cascade_ilc.simulation.simulate` with the
step-by-step controllers to rounding, with the same divergence rule (a run stops at
the first sample beyond :data:`~cascade_ilc.simulation.DIVERGENCE_LIMIT`; later
samples are NaN and the SAE of unfinished batches is ``inf``).

The step-by-step path stays the reference and the fall-back: without numba the same
functions run the step-by-step controllers (with a warning), and a nonlinear
:class:`~cascade_ilc.simulation.BatchPlant` runs through ``simulate`` as before.
:class:`FastController` is a step-by-step controller (as on a machine) that reads the
collapsed law in plain Python floats.

Kernels. The general kernel reads the structure (stages, orders, window widths) from
arrays. A run of at least :data:`SPECIALIZE_SAMPLES` samples, or one whose structure
was compiled before, runs a kernel generated for its structure by
:mod:`cascade_ilc._kernels` (loops unrolled, recent samples in registers, the
previous batch's terms of the law summed once per batch off the recursion); an
ensemble of at least ``_kernels.LANES`` members runs that many side by side in SIMD
lanes. They form every sum in the general kernel's order: the same numbers. What
depends only on the design or the plant (the law's rows, the plant's coefficients,
the learning filter's band) is kept between calls.

Memory. ``keep="all"`` keeps every batch; ``keep=n`` every ``n``-th batch and the
last; ``keep="sae"`` the SAE and RMSE of every batch and the signals of the last one.
With :class:`DisturbanceDraw` the disturbances are drawn batch by batch (the same
numbers as :meth:`Disturbances.draw <cascade_ilc.simulation.Disturbances.draw>`), so
memory does not grow with the number of batches unless signals are kept.

Batch-to-batch memory. At the end of every batch the kernel copies the batch into
the memory the next batch learns from. ``memory_filter`` replaces that copy, e.g.
by a learning filter in the batch direction: a ``(T+1) x (T+1)`` matrix ``Q`` is
applied inside the compiled loop (``memory_i = Q y_i`` for every signal row, outputs
and ``u``); a Python function of the batch's rows is applied between batches (the
kernel then runs one batch per call, from the memory it is given).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
import weakref
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ._arrays import frozen, to_float_array
from ._executor import check_executor, chunked, workers_of
from .controllers import (
    BaselineController,
    BatchController,
    BatchRecord,
    IntegratedController,
    _observed_rows,
    as_reference,
)
from .design import BaselineDesign, CascadeDesign
from .exceptions import DesignError, SimulationError
from .learning_filter import LearningFilter, _recursion
from .models import Cascade, SubProcess
from .simulation import (
    DIVERGENCE_LIMIT,
    CascadePlant,
    Disturbances,
    SignalSpec,
    SimulationResult,
    _kept_or_copied,
    simulate,
)

__all__ = [
    "CampaignResult",
    "DisturbanceDraw",
    "FastController",
    "FastEnsembleResult",
    "SaeSummary",
    "compiled_available",
    "perturbed_plants",
    "sae_summary",
    "simulate_fast",
    "simulate_fast_ensemble",
]

#: Bytes of disturbance samples handed to the kernel at once (draws and copies are
#: made in blocks of about this size, so memory does not grow with the campaign).
BLOCK_BYTES = 4 << 20

#: At most this many batches per drawn block (the next block is drawn meanwhile).
DRAW_BATCHES = 128

_ENGINES = ("auto", "compiled", "python")


# -- the collapsed law and the plant as flat arrays ------------------------------------


@dataclass(frozen=True, eq=False)
class _Law:
    """First rows of a :class:`CollapsedLaw`, laid out for the kernel."""

    error: np.ndarray  # (N,): multiplies e(t+1..t+N, k-1)
    rows: np.ndarray  # (L,) int64: signal row read by each output term
    last: np.ndarray  # (L,) int64: o_i, newest sample of the window relative to t
    width: np.ndarray  # (L,) int64: p_i
    coef: np.ndarray  # (L, max p_i): the coefficients, oldest first
    moves: np.ndarray  # (q,): multiplies ΔkΔt u(t-q .. t-1)

    @functools.cached_property
    def depth(self) -> int:
        """How far back (in samples before ``t``) the law reads."""
        reach = [int(w - o) for w, o in zip(self.width, self.last, strict=True)]
        return max([self.moves.size + 1, 1, *reach])

    @functools.cached_property
    def shape(self) -> tuple:
        """What a specialized kernel depends on (``_kernels.structure``'s law part)."""
        return (self.rows.tolist(), self.last.tolist(), self.width.tolist(), self.moves.size)


#: What depends only on the design (its law's first rows) or the plant, kept between
#: calls for as long as the design or plant lives.
_LAWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_PLANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_BANDS: dict[int, tuple] = {}  # id of a filter matrix: (it, a copy, its band)
_UNFILTERED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _law_of(design: CascadeDesign | BaselineDesign, rows: tuple[int, ...]) -> _Law:
    per_design = _LAWS.setdefault(design, {})
    if rows not in per_design:
        per_design[rows] = _new_law(design, rows)
    return per_design[rows]


def _new_law(design: CascadeDesign | BaselineDesign, rows: tuple[int, ...]) -> _Law:
    law = design.law
    widths = [c.shape[1] for c in law.outputs]
    coef = np.zeros((len(widths), max([1, *widths])))
    for i, c in enumerate(law.outputs):
        coef[i, : c.shape[1]] = c[0]
    return _Law(
        error=np.array(law.error[0]),
        rows=np.array(rows, dtype=np.int64),  # the process stage each term reads
        last=np.array(law.output_last, dtype=np.int64),
        width=np.array(widths, dtype=np.int64),
        coef=coef,
        moves=np.array(law.moves[0]),
    )


@dataclass(frozen=True, eq=False)
class _Plants:
    """Coefficients of one or ``E`` CARMA cascades of equal ``S``, zero-padded."""

    A: np.ndarray  # (Ep, S, max n + 1)
    n: np.ndarray  # (S,) int64: orders of A (largest over members)
    B: np.ndarray  # (Ep, S, max m + 1)
    m: np.ndarray  # (S,) int64

    @property
    def stages(self) -> int:
        return self.A.shape[1]

    @functools.cached_property
    def depth(self) -> int:
        return int(max(self.n.max(), self.m.max()))


def _plants_of(cascades: Sequence[Cascade]) -> _Plants:
    if len(cascades) > 1:
        return _new_plants(cascades)
    if cascades[0] not in _PLANTS:
        _PLANTS[cascades[0]] = _new_plants(cascades)
    return _PLANTS[cascades[0]]


def _new_plants(cascades: Sequence[Cascade]) -> _Plants:
    S = len(cascades[0].stages)
    n = np.zeros(S, dtype=np.int64)
    m = np.zeros(S, dtype=np.int64)
    for c in cascades:
        n = np.maximum(n, [st.n for st in c.stages])
        m = np.maximum(m, [st.m for st in c.stages])
    A = np.zeros((len(cascades), S, n.max() + 1))
    B = np.zeros((len(cascades), S, m.max() + 1))
    for e, c in enumerate(cascades):
        for i, st in enumerate(c.stages):
            A[e, i, : st.A.size] = st.A
            B[e, i, : st.B.size] = st.B
    return _Plants(A=A, n=n, B=B, m=m)


# -- the compiled kernel -----------------------------------------------------------------


def _run_batches(
    A, n, B, m,
    law_e, rows, last, width, coef, moves,
    yr, yr_ext, d,
    k0, memory, slots,
    y_out, sae, ssq, status,
    qmat, qlo, qhi, qrec, qh0,
    limit, pad,
):  # fmt: skip
    """Run batches ``k0 .. k0 + d.shape[2] - 1`` of every member, from ``memory``.

    Per member ``e`` and batch, in the causal order of docs/conventions.md: the stages ``S-2..0``
    are measured (1), the collapsed law gives ``u(t)`` through (34), and the innermost
    stage (2) responds. ``E`` members, ``S`` stages, samples ``t = 0..T``; a per-member
    array may have one row shared by every member (``A.shape[0] == 1``, likewise ``d``).

    The plant (CARMA coefficients, zero-padded to the largest order):
        ``A`` (Ep, S, max n + 1): ``A_i`` of every stage, ``A[., i, 0] = 1``;
        ``n`` (S,) int: orders of ``A_i``; ``B`` (Ep, S, max m + 1): ``B_i``, and
        ``m`` (S,) int their orders.
    The law (first rows of the collapsed law, see ``_Law``):
        ``law_e`` (N,): multiplies ``e(t+1..t+N, k-1)``; ``rows``, ``last``,
        ``width`` (L,) int: signal row, newest lag ``o_i`` and width ``p_i`` of each
        output window; ``coef`` (L, max p): its coefficients, oldest first;
        ``moves`` (q,): multiplies ``ΔkΔt u(t-q..t-1)``.
    The signals: ``yr`` (T+1,): ``y_r``; ``yr_ext`` (T+1+N,): ``y_r`` held beyond
        ``T``; ``d`` (Ed, S, K', T+1), read-only: the equation errors of this call's
        ``K'`` batches.
    The state: ``k0``: index of the first batch; ``memory`` (E, S+1, pad+T+1): signal
        rows ``y_0..y_{S-1}, u`` of the previous batch (``pad`` zeros before
        ``t = 0``) on entry, the memory the next batch learns from on exit (the last
        batch run, filtered when a filter is given); ``slots`` (K,) int: where batch
        ``k`` is kept in ``y_out``, or -1.
    The outputs: ``y_out`` (E, S+1, kept, T+1): the kept batches' rows (row ``S`` is
        ``u``); ``sae``, ``ssq`` (E, K): sums of ``|e|`` and ``e^2`` over ``t = 1..T``;
        ``status`` (E, 3) int: ``(code, k, t)``, code 1 when a signal left
        ``(-limit, limit)`` (the member stops; the samples computed stay, the rest of the
        batch is NaN), 2 when ``u`` was not finite. Members whose status is already set
        are skipped.
    The memory filter (none when ``qmat`` and ``qrec`` have no rows): ``qmat`` (T+1,
        T+1) with the nonzero entries of row ``t`` in ``qlo[t]:qhi[t]`` (int), or the
        learning filter in recursive form ``qrec`` (poles, 4) and ``qh0`` (see
        ``learning_filter._recursion`` and ``_apply_recursion``).
    The limits: ``limit``: the divergence bound; ``pad``: samples before ``t = 0``.
    """
    E = memory.shape[0]
    S = A.shape[1]
    T = yr.shape[0] - 1
    N = law_e.shape[0]
    q = moves.shape[0]
    P = pad
    cur = np.zeros((S + 1, P + T + 1))
    ff = np.empty(T + 1)
    for e in range(E):
        if status[e, 0] != 0:
            continue
        pe = e if A.shape[0] > 1 else 0
        de = e if d.shape[0] > 1 else 0
        mem = memory[e]
        for kk in range(d.shape[2]):
            k = k0 + kk
            cur[:, :] = 0.0
            # Everything that reads only batch k-1, once per batch, off the recursion:
            # E e(t+1..t+N, k-1) (held beyond T), minus the law's terms on the memory,
            # plus u(t, k-1) - u(t-1, k-1) of (34).
            for t in range(T + 1):
                c = P + t
                f = mem[S, c] - mem[S, c - 1]
                for j in range(N):
                    f += law_e[j] * (yr_ext[t + 1 + j] - mem[0, P + min(t + 1 + j, T)])
                for i in range(rows.shape[0]):
                    r = rows[i]
                    s0 = c + last[i] - width[i] + 1
                    for j in range(width[i]):
                        f -= coef[i, j] * mem[r, s0 + j]
                for j in range(q):
                    s = c - q + j
                    f -= moves[j] * (mem[S, s] - mem[S, s - 1])
                ff[t] = f
            code = 0
            stop = T
            acc = 0.0
            acc2 = 0.0
            for t in range(T + 1):
                c = P + t
                # 1. y_i(t) of the strictly proper stages, (1): A_i y_i = B_i y_{i+1} + d_i
                # Every sum adds its terms in the order of _kernels.rank: first what was
                # ready long before, then y_{S-1}(t-1), then this sample's values.
                bad = False
                for i in range(S - 2, -1, -1):
                    y = d[de, i, kk, t]
                    for rk in range(3):
                        for j in range(1, n[i] + 1):
                            if (1 if i == S - 1 and j == 1 else 0) == rk:
                                y -= A[pe, i, j] * cur[i, c - j]
                        for j in range(m[i] + 1):  # y_{S-1}(t) is not computed yet
                            if j == 0 and i + 1 == S - 1:
                                continue
                            if (2 if j == 0 else (1 if i + 1 == S - 1 and j == 1 else 0)) == rk:
                                y += B[pe, i, j] * cur[i + 1, c - j]
                    cur[i, c] = y
                    if not abs(y) < limit:
                        bad = True
                if bad:
                    code = 1
                # 2. the collapsed law (33) and (34)
                if code == 0:
                    u = ff[t] + cur[S, c - 1]
                    for rk in range(3):
                        for i in range(rows.shape[0]):
                            r = rows[i]
                            s0 = c + last[i] - width[i] + 1
                            for j in range(width[i]):
                                lag = c - s0 - j
                                if (2 if lag == 0 else (1 if r == S - 1 and lag == 1 else 0)) == rk:
                                    u += coef[i, j] * cur[r, s0 + j]
                        if rk == 0:
                            for j in range(q):
                                s = c - q + j
                                u += moves[j] * (cur[S, s] - cur[S, s - 1])
                    if not math.isfinite(u):
                        code = 2
                if code != 0:
                    cur[S - 1, c] = np.nan
                    cur[S, c] = np.nan
                    stop = t
                    break
                cur[S, c] = u
                # 3. the innermost stage responds to u(t), (2)
                i = S - 1
                y = d[de, i, kk, t]
                for rk in range(3):
                    for j in range(1, n[i] + 1):
                        if (1 if j == 1 else 0) == rk:
                            y -= A[pe, i, j] * cur[i, c - j]
                    for j in range(m[i] + 1):
                        if (2 if j == 0 else 0) == rk:
                            y += B[pe, i, j] * cur[S, c - j]
                cur[i, c] = y
                if not (abs(u) < limit and abs(y) < limit):
                    code = 1
                    stop = t
                    break
                if t > 0:
                    dev = yr[t] - cur[0, c]
                    acc += abs(dev)
                    acc2 += dev * dev
            slot = slots[k]
            if slot >= 0:
                for r in range(S + 1):
                    for t in range(T + 1):
                        y_out[e, r, slot, t] = cur[r, P + t] if t <= stop else np.nan
            if code != 0:
                status[e, 0] = code
                status[e, 1] = k
                status[e, 2] = stop
                break
            sae[e, k] = acc
            ssq[e, k] = acc2
            if qrec.shape[0] > 0:  # learning_filter._apply_recursion on every row
                for r in range(S + 1):
                    fT = cur[r, P + T]
                    for t in range(T + 1):
                        mem[r, P + t] = fT + qh0 * (cur[r, P + t] - fT)
                    for j in range(qrec.shape[0]):
                        c1, c2, b1, b2 = qrec[j, 0], qrec[j, 1], qrec[j, 2], qrec[j, 3]
                        x1 = x2 = g1 = g2 = 0.0
                        for t in range(T - 1, -2, -1):  # X(T-1) .. X(-1) backwards
                            x1, x2 = (b1 * g1 + b2 * g2 - c2 * x2) + c1 * x1, x1
                            if t >= 0:
                                mem[r, P + t] += x1
                                g1, g2 = cur[r, P + t] - fT, g1
                        g1 = g2 = cur[r, P] - fT
                        mem[r, P] += x1  # Y(0) = X(-1), and Y(-1) = X(0) is x2
                        for t in range(1, T + 1):  # Y(t) forwards
                            x1, x2 = (b1 * g1 + b2 * g2 - c2 * x2) + c1 * x1, x1
                            mem[r, P + t] += x1
                            g1, g2 = cur[r, P + t] - fT, g1
            elif qmat.shape[0] == 0:
                mem[:, :] = cur
            else:  # a linear operator along t on every signal row
                for r in range(S + 1):
                    for t in range(T + 1):
                        f = 0.0
                        for s in range(qlo[t], qhi[t]):  # the nonzero band of row t
                            f += qmat[t, s] * cur[r, P + s]
                        mem[r, P + t] = f


_KERNEL: Any = None
_KERNEL_ERROR: str | None = None
_WARNED = False


def compiled_available() -> bool:
    """Whether the compiled engine can run (numba is importable and compiled the kernel).

    Returns
    -------
    bool
        ``False`` when numba is missing or failed; the engine's functions then run the
        step-by-step controllers instead (``engine="auto"``).
    """
    return _kernel() is not None


def _kernel() -> Any:
    """The numba-compiled :func:`_run_batches` (compiled or loaded from cache once)."""
    global _KERNEL, _KERNEL_ERROR
    if _KERNEL is None and _KERNEL_ERROR is None:
        try:
            import numba
        except ImportError:
            _KERNEL_ERROR = "numba is not installed (pip install numba)"
            return None
        try:
            kernel = numba.njit(cache=True, nogil=True)(_run_batches)
        except RuntimeError:  # no writable cache directory: compile in every process
            kernel = numba.njit(nogil=True)(_run_batches)
        try:
            kernel(*_smoke_arguments())  # compiles (or loads) for the one signature used
        except Exception as exc:  # whatever numba raises, fall back (see _use_compiled)
            _KERNEL_ERROR = f"numba could not compile the engine ({type(exc).__name__}: {exc})"
        else:
            _KERNEL = kernel
    return _KERNEL


def _smoke_arguments() -> tuple:
    """A one-sample closed loop with the argument types of every real call."""
    f, i = np.float64, np.int64
    d = np.zeros((1, 2, 1, 2))
    d.setflags(write=False)  # disturbances are always handed in read-only
    return (
        np.array([[[1.0, -0.5], [1.0, 0.0]]]), np.array([1, 0], dtype=i),
        np.array([[[0.0, 1.0], [1.0, 0.0]]]), np.array([1, 0], dtype=i),
        np.ones(1, dtype=f), np.zeros(1, dtype=i), np.zeros(1, dtype=i),
        np.ones(1, dtype=i), np.zeros((1, 1)), np.zeros(0), np.ones(2), np.ones(3), d, 0,
        np.zeros((1, 3, 5)), np.zeros(1, dtype=i), np.zeros((1, 3, 1, 2)), np.zeros((1, 1)),
        np.zeros((1, 1)), np.zeros((1, 3), dtype=i), np.zeros((0, 0)), np.zeros(0, dtype=i),
        np.zeros(0, dtype=i), np.zeros((0, 4)), 1.0, DIVERGENCE_LIMIT, 3,
    )  # fmt: skip


def _use_compiled(engine: str) -> bool:
    """Resolve ``engine``; warn once when ``"auto"`` has to fall back."""
    global _WARNED
    if engine not in _ENGINES:
        raise SimulationError(
            f"engine must be one of {', '.join(map(repr, _ENGINES))}, got {engine!r}"
        )
    if engine == "python":
        return False
    if _kernel() is not None:
        return True
    if engine == "compiled":
        raise SimulationError(f"the compiled engine is not available: {_KERNEL_ERROR}")
    if not _WARNED:
        warnings.warn(
            f"cascade_ilc.engine: {_KERNEL_ERROR}; running the pure-Python step-by-step "
            "controllers instead (same results, much slower)",
            RuntimeWarning,
            stacklevel=3,
        )
        _WARNED = True
    return False


# -- disturbances: given, or drawn batch by batch ----------------------------------------


def _seeds(value: Any) -> tuple[int, ...]:
    items = [value] if isinstance(value, int | np.integer) else value
    try:
        items = list(items)
    except TypeError:
        items = []
    ok = bool(items) and all(
        isinstance(s, int | np.integer) and not isinstance(s, bool) and s >= 0 for s in items
    )
    if not ok:
        raise SimulationError(
            f"seeds must be an integer >= 0 or a non-empty sequence of them, got {value!r}"
        )
    return tuple(int(s) for s in items)


@dataclass(frozen=True, eq=False)
class DisturbanceDraw:
    """Disturbances drawn batch by batch: the numbers of :meth:`Disturbances.draw`.

    Member ``e`` of an ensemble gets ``Disturbances.draw(specs, batches, T,
    seeds[e])``, drawn in blocks of batches as the run goes, so a long campaign never
    holds every batch's disturbances.

    Parameters
    ----------
    specs : sequence of SignalSpec
        One per stage, outermost first (``d0``, ``d1``, ...).
    batches : int
        Number of batches ``K >= 1``.
    seeds : int or sequence of int
        Seed (``>= 0``) of each member; one for a single run.
    """

    specs: tuple[SignalSpec, ...]
    batches: int
    seeds: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        specs = tuple(self.specs) if isinstance(self.specs, Sequence) else ()
        if len(specs) < 2 or not all(isinstance(s, SignalSpec) for s in specs):
            raise SimulationError(
                f"specs must be a sequence of SignalSpec, one per stage (>= 2), got {self.specs!r}"
            )
        if isinstance(self.batches, bool) or not isinstance(self.batches, int | np.integer):
            raise SimulationError(f"batches must be an integer >= 1, got {self.batches!r}")
        if self.batches < 1:
            raise SimulationError(f"batches must be an integer >= 1, got {self.batches!r}")
        object.__setattr__(self, "specs", specs)
        object.__setattr__(self, "batches", int(self.batches))
        object.__setattr__(self, "seeds", _seeds(self.seeds))

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return len(self.specs)

    def realize(self, T: int, member: int = 0) -> Disturbances:
        """Every batch of one member at once (what :func:`simulate` needs).

        Parameters
        ----------
        T : int
            Last sample index.
        member : int, optional
            Index into :attr:`seeds`.

        Returns
        -------
        Disturbances
            ``Disturbances.draw(specs, batches, T, seeds[member])``.
        """
        ok = isinstance(member, int | np.integer) and not isinstance(member, bool)
        if not ok or not 0 <= member < len(self.seeds):
            raise SimulationError(
                f"member must be an integer in 0..{len(self.seeds) - 1}, got {member!r}"
            )
        return Disturbances.draw(self.specs, self.batches, T, self.seeds[member])

    def _streams(self, member: int) -> list[np.random.Generator]:
        # as Disturbances.draw: one stream per stage spawned from the member's seed
        spawned = np.random.SeedSequence(self.seeds[member]).spawn(self.stages)
        return [np.random.default_rng(s) for s in spawned]


class _Source:
    """Disturbance blocks ``(1 or e1-e0, S, k1-k0, T+1)``, read-only, C-ordered."""

    def __init__(self, value: Any, T: int):
        self.T = T
        self.draw = value if isinstance(value, DisturbanceDraw) else None
        if self.draw is not None:
            self.members = len(self.draw.seeds)
            self.batches = self.draw.batches
            self.stages = self.draw.stages
            return
        items = [value] if isinstance(value, Disturbances) else value
        self.items = list(items)
        self.members = len(self.items)
        self.batches = self.items[0].batches
        self.stages = self.items[0].stages
        for x in self.items:
            if x.T != T:
                raise SimulationError(f"disturbances cover t = 0..{x.T}, the reference t = 0..{T}")
            if (x.batches, x.stages) != (self.batches, self.stages):
                raise SimulationError(
                    "every member's disturbances must have the same shape "
                    f"({self.stages}, {self.batches}, {T + 1}), got {x.d.shape}"
                )

    @property
    def shared(self) -> bool:
        return self.members == 1

    def open(self, e0: int, e1: int) -> _Reader:
        return _Reader(self, e0, e1)

    def whole(self) -> np.ndarray | None:
        """The one shared array (no copy), when there is one."""
        return self.items[0].d[None] if self.draw is None and self.shared else None


class _Reader:
    """Consecutive blocks of batches for members ``e0 .. e1 - 1``."""

    def __init__(self, source: _Source, e0: int, e1: int):
        self.src = source
        self.sel = range(0, 1) if source.shared else range(e0, e1)
        draw = source.draw
        self.rngs = [draw._streams(e) for e in self.sel] if draw is not None else None
        self.repeatable: dict[int, np.ndarray] = {}

    def fixed(self, i: int, spec: SignalSpec) -> np.ndarray:
        if i not in self.repeatable:
            self.repeatable[i] = spec.repeatable(self.src.T)
        return self.repeatable[i]

    def draw_into(self, out: np.ndarray, i: int, spec: SignalSpec, rng: Any) -> None:
        """``spec.realize`` (without a values table) written into ``out``: the same numbers.

        ``realize`` computes ``base + noise * n`` with ``n = uniform(-1, 1) = -1 + 2 r``
        or ``standard_normal()``; here the draws go straight into ``out`` and the
        arithmetic is done in place, in the same order. A stage without noise draws
        nothing (``realize`` would multiply its draws by 0; every stage has its own
        stream, so the others do not change).
        """
        base = self.fixed(i, spec)
        if spec.noise == 0:
            out[:] = base
            return
        bound = np.max(np.abs(base)) + spec.noise * (1.0 if spec.noise_kind == "uniform" else 40.0)
        if not math.isfinite(bound):  # may overflow: realize checks and says so
            out[:] = spec.realize(out.shape[0], self.src.T, rng)
            return
        if spec.noise_kind == "uniform":
            rng.random(out=out)
            out *= 2.0
            out -= 1.0
        else:
            rng.standard_normal(out=out)
        out *= spec.noise
        out += base

    def block(self, k0: int, k1: int) -> np.ndarray:
        src = self.src
        if self.rngs is None:
            whole = src.whole()
            if whole is not None and (k0, k1) == (0, src.batches):
                return whole
            out = np.stack([src.items[e].d[:, k0:k1] for e in self.sel])
        else:
            out = np.empty((len(self.sel), src.stages, k1 - k0, src.T + 1))
            for j, rngs in enumerate(self.rngs):
                for i, (spec, rng) in enumerate(zip(src.draw.specs, rngs, strict=True)):
                    try:
                        if spec.values is None:
                            self.draw_into(out[j, i], i, spec, rng)
                        else:
                            out[j, i] = spec.realize(k1 - k0, src.T, rng, first=k0)
                    except SimulationError as exc:
                        raise SimulationError(f"d{i}: {exc}") from None
        out.setflags(write=False)
        return out


class _Blocks:
    """Disturbance blocks in the order of a plan, the next one drawn meanwhile.

    With ``threaded``, one worker thread draws (numpy's generators release the GIL,
    and so does the compiled kernel): while the kernel runs a block, the next is
    drawn. Draws stay in plan order, so the numbers do not depend on it.
    """

    def __init__(self, source: _Source, *, threaded: bool):
        self.src = source
        self.reader: tuple[int, _Reader] | None = None
        self.pool = ThreadPoolExecutor(max_workers=1) if threaded else None
        self.pending: tuple[tuple[int, ...], Future] | None = None

    def __enter__(self) -> _Blocks:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def _draw(self, item: tuple[int, int, int, int]) -> np.ndarray:
        e0, e1, k0, k1 = item
        if self.reader is None or self.reader[0] != e0:
            self.reader = (e0, self.src.open(e0, e1))
        return self.reader[1].block(k0, k1)

    def get(self, item: tuple[int, ...], following: tuple[int, ...] | None) -> np.ndarray:
        """The block of ``item``; starts drawing ``following`` before returning."""
        if self.pool is None:
            return self._draw(item)
        ahead, self.pending = self.pending, None
        if ahead is not None and ahead[0] == item:
            block = ahead[1].result()
        else:
            if ahead is not None:
                ahead[1].result()  # a guess that is not needed: let it finish first
            block = self.pool.submit(self._draw, item).result()
        if following is not None:
            self.pending = (following, self.pool.submit(self._draw, following))
        return block


# -- runners: the compiled kernel, or the step-by-step controllers -----------------------


def _filtered(kind: type, memory_filter: Any) -> type:
    """``kind`` whose memory becomes the filtered batch just closed (every signal row)."""

    class Filtered(kind):
        def end_batch(self) -> BatchRecord:
            p, S = self._pad, self.stages
            batch = BatchRecord(self._cur[:S, p:], self._cur[S, p:])  # as run, not filtered
            super().end_batch()
            return batch

        def _on_end_batch(self) -> None:
            super()._on_end_batch()
            p = self._pad
            self._prev[:, p:] = _apply_filter(memory_filter, self._prev[:, p:])
            self._y0p_ext = self._held(self._prev[0])

    Filtered.__name__ = f"Filtered{kind.__name__}"
    return Filtered


@dataclass
class _Run:
    """What the driver fills: kept signals, per-batch sums and the members' status."""

    kept: np.ndarray  # batch numbers k (1-based) whose signals are kept
    slots: np.ndarray  # (K,) int64: slot of each batch in y, or -1
    y: np.ndarray  # (E, S + 1, len(kept), T + 1): rows y_0..y_{S-1}, u
    d: np.ndarray  # (E or 1, S, len(kept), T + 1)
    sae: np.ndarray  # (E, K)
    ssq: np.ndarray  # (E, K)
    status: np.ndarray  # (E, 3) int64: code, k (0-based), t


class _Compiled:
    """Runs blocks of batches through the numba kernel."""

    def __init__(self, spec: _Spec):
        self.spec = spec
        self.kernel = _kernel()
        law, plants = spec.law, spec.plants
        self.pad = max(law.depth, plants.depth) + 1
        T, N = spec.T, spec.design.N
        self.yr = np.array(spec.reference)
        self.yr_ext = np.empty(T + 1 + N)
        self.yr_ext[: T + 1] = self.yr
        self.yr_ext[T + 1 :] = self.yr[-1]
        mf = spec.memory_filter
        lf = spec.learning_filter
        rec = None if lf is None else _recursion(lf.cutoff, lf.order)
        self.qrec, self.qh0 = _NO_RECURSION if rec is None else (np.array(rec[0]), rec[1])
        if rec is not None or not isinstance(mf, np.ndarray):  # no matrix, or its recursion
            self.qmat, self.qlo, self.qhi = _NO_FILTER
        else:
            hit = _BANDS.get(id(mf))
            if hit is None or hit[0] is not mf:
                if len(_BANDS) >= 8:
                    _BANDS.pop(next(iter(_BANDS)))
                hit = _BANDS[id(mf)] = (mf, np.array(mf), *_band(mf))
            self.qmat, self.qlo, self.qhi = hit[1:]
        self.between = None if isinstance(mf, np.ndarray) else mf  # a function, or None
        S = plants.stages
        self.memory0 = np.zeros((S + 1, self.pad + T + 1))
        if spec.initial_batch is not None:
            self.memory0[:S, self.pad :] = spec.initial_batch.y
            self.memory0[S, self.pad :] = spec.initial_batch.u

        self.kernel = _specialized(spec) or self.kernel

    def open(self, e0: int, e1: int) -> None:
        self.e0, self.e1 = e0, e1
        self.memory = np.repeat(self.memory0[None], e1 - e0, axis=0)
        A, B = self.spec.plants.A, self.spec.plants.B
        self.A = A if A.shape[0] == 1 else np.ascontiguousarray(A[e0:e1])
        self.B = B if B.shape[0] == 1 else np.ascontiguousarray(B[e0:e1])

    def run(self, k0: int, d: np.ndarray, run: _Run) -> None:
        law, plants = self.spec.law, self.spec.plants
        e0, e1 = self.e0, self.e1
        self.kernel(
            self.A, plants.n, self.B, plants.m,
            law.error, law.rows, law.last, law.width, law.coef, law.moves,
            self.yr, self.yr_ext, d, k0, self.memory, run.slots,
            run.y[e0:e1], run.sae[e0:e1], run.ssq[e0:e1], run.status[e0:e1],
            self.qmat, self.qlo, self.qhi, self.qrec, self.qh0, DIVERGENCE_LIMIT, self.pad,
        )  # fmt: skip
        if self.between is not None:  # one batch per call (see _drive)
            for j in np.flatnonzero(run.status[e0:e1, 0] == 0):
                rows = self.memory[j, :, self.pad :]
                rows[:] = _apply_filter(self.between, rows)


_NO_FILTER = (np.zeros((0, 0)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
_NO_RECURSION = (np.zeros((0, 4)), 1.0)


def _band(qmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and one past the last nonzero column of every row of ``qmat``."""
    if qmat.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    nz = qmat != 0
    lo = np.where(nz.any(axis=1), np.argmax(nz, axis=1), 0)
    hi = np.where(nz.any(axis=1), qmat.shape[1] - np.argmax(nz[:, ::-1], axis=1), 0)
    return lo.astype(np.int64), hi.astype(np.int64)


#: A run of at least this many samples (members x batches x (T + 1)) compiles a kernel
#: specialized to the structure of its law and plant (see :mod:`cascade_ilc._kernels`);
#: a shorter one uses it only when it was compiled before (numba's disk cache).
SPECIALIZE_SAMPLES = 100_000


def _specialized(spec: _Spec) -> Any:
    """The kernel specialized to ``spec``'s structure, when worth it; else ``None``."""
    from . import _kernels

    law, plants = spec.law, spec.plants
    key = _kernels.structure(plants.stages, plants.n.tolist(), plants.m.tolist(), *law.shape)
    lanes = _kernels.LANES if spec.members >= _kernels.LANES else 0  # members in SIMD lanes
    key = (*key, lanes)
    samples = spec.members * spec.source.batches * (spec.T + 1)
    if samples < SPECIALIZE_SAMPLES and not _kernels.cached(key):
        return None
    return _kernels.load(key, lambda: _kernel().signatures[0])


class _Python:
    """Runs blocks of batches through the step-by-step controllers (the reference)."""

    def __init__(self, spec: _Spec):
        self.spec = spec
        design = spec.design
        kind = IntegratedController if isinstance(design, CascadeDesign) else BaselineController
        mf = spec.memory_filter
        self.kind = kind if mf is None else _filtered(kind, mf)

    def _controller(self) -> BatchController:
        spec = self.spec
        if isinstance(spec.design, CascadeDesign):
            return self.kind(
                spec.design, spec.reference, spec.initial_batch, observed=spec.observed
            )
        return self.kind(spec.design, spec.reference, spec.initial_batch, stages=spec.plants.stages)

    def open(self, e0: int, e1: int) -> None:
        self.e0 = e0
        self.members = [
            (self._controller(), CascadePlant(self.spec.cascades[e if self.spec.per_plant else 0]))
            for e in range(e0, e1)
        ]

    def run(self, k0: int, d: np.ndarray, run: _Run) -> None:
        S = self.spec.plants.stages
        for j, (ctrl, plant) in enumerate(self.members):
            e = self.e0 + j
            if run.status[e, 0] != 0:
                continue
            res = simulate(ctrl, plant, Disturbances(d[j if d.shape[0] > 1 else 0]))
            for kk in range(res.batches):
                slot = run.slots[k0 + kk]
                if slot >= 0:
                    run.y[e, :S, slot] = res.y[:, kk]
                    run.y[e, S, slot] = res.u[kk]
            ok = np.all(np.isfinite(res.y), axis=(0, 2)) & np.all(np.isfinite(res.u), axis=1)
            done = k0 + np.flatnonzero(ok)
            run.sae[e, done] = res.sae[ok]
            run.ssq[e, done] = np.sum(np.square(res.error[ok, 1:]), axis=-1)
            if res.diverged_at is not None:
                k, t = res.diverged_at
                run.status[e] = (1, k - 1, t)


# -- the driver ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Spec:
    """A checked request: one design, its reference, one or ``E`` plants, disturbances."""

    design: CascadeDesign | BaselineDesign
    reference: np.ndarray
    cascades: tuple[Cascade, ...]
    source: _Source
    keep: Any
    initial_batch: BatchRecord | None
    memory_filter: Any  # None, a read-only (T+1) x (T+1) matrix, or a function
    learning_filter: LearningFilter | None  # the design's filter (memory_filter is its Q)
    observed: tuple[int, ...]
    law: _Law
    plants: _Plants
    members: int

    @property
    def T(self) -> int:
        return self.reference.size - 1

    @property
    def per_plant(self) -> bool:
        return len(self.cascades) > 1


def _kept(keep: Any, K: int) -> np.ndarray:
    """Batch numbers (1-based) whose signals are kept."""
    if isinstance(keep, str) and keep in ("all", "sae"):
        return np.arange(1, K + 1) if keep == "all" else np.array([K])
    if isinstance(keep, bool) or not isinstance(keep, int | np.integer) or keep < 1:
        raise SimulationError(
            f"keep must be 'all', 'sae' or an integer n >= 1 (every n-th batch and the "
            f"last), got {keep!r}"
        )
    return np.union1d(np.arange(int(keep), K + 1, int(keep)), [K])


def _drive(spec: _Spec, compiled: bool) -> _Run:
    E, src, T = spec.members, spec.source, spec.T
    S, K = spec.plants.stages, src.batches
    kept = _kept(spec.keep, K)
    slots = np.empty(K, dtype=np.int64)  # (np.empty and fill: cheaper than np.full)
    slots.fill(-1)
    slots[kept - 1] = np.arange(kept.size)
    sae, ssq = np.empty((E, K)), np.empty((E, K))
    sae.fill(np.inf)
    ssq.fill(np.inf)
    whole = src.whole()
    if whole is None:
        d = np.empty((src.members, S, kept.size, T + 1))
    else:  # the caller's array, no copy when every batch is kept
        d = whole if kept.size == K else whole[:, :, kept - 1]
    run = _Run(
        kept=kept,
        slots=slots,
        y=np.empty((E, S + 1, kept.size, T + 1)),  # the kernel writes every kept sample
        d=d,
        sae=sae,
        ssq=ssq,
        status=np.zeros((E, 3), dtype=np.int64),
    )
    per_batch = S * (T + 1) * 8
    if callable(spec.memory_filter):
        chunk, group = 1, E  # the memory is filtered in Python between batches
    elif whole is not None:
        chunk, group = K, E
    else:
        # blocks small enough that drawing the next overlaps running this one (_Blocks)
        chunk = min(K, max(1, BLOCK_BYTES // per_batch), DRAW_BATCHES)
        group = E if src.shared else min(E, max(1, BLOCK_BYTES // (chunk * per_batch)))
    runner = _Compiled(spec) if compiled else _Python(spec)
    plan = [
        (e0, min(E, e0 + group), k0, min(K, k0 + chunk))
        for e0 in range(0, E, group)
        for k0 in range(0, K, chunk)
    ]
    with _Blocks(src, threaded=compiled and whole is None and len(plan) > 1) as blocks:
        i = 0
        while i < len(plan):
            e0, e1, k0, k1 = plan[i]
            if k0 == 0:
                runner.open(e0, e1)
            active = not run.status[e0:e1, 0].all()
            if not active and (whole is not None or not (slots[k0:] >= 0).any()):
                while i < len(plan) and plan[i][0] == e0:  # nothing left in this group
                    i += 1
                continue
            if whole is not None and chunk == K:  # the caller's array, whole
                block = whole
            else:
                block = blocks.get(plan[i], plan[i + 1] if i + 1 < len(plan) else None)
            if active:
                runner.run(k0, block, run)
            inside = slots[k0:k1] >= 0
            if whole is None and inside.any() and (e0 == 0 or not src.shared):
                rows = run.d[0:1] if src.shared else run.d[e0:e1]
                rows[:, :, slots[k0:k1][inside]] = block[:, :, inside]
            i += 1
    if run.status[:, 0].any():
        for e in np.flatnonzero(run.status[:, 0]):  # batches after a divergence are NaN
            later = slots[run.status[e, 1] + 1 :]
            run.y[e][:, later[later >= 0]] = np.nan
        _raise_overflow(run.status)
    for arr in (run.y, run.d, run.sae, run.ssq):  # handed over to the results: no copies
        if arr.base is None:
            arr.setflags(write=False)
    return run


def _raise_overflow(status: np.ndarray) -> None:
    for e in np.flatnonzero(status[:, 0] == 2):
        member = f" (ensemble member {e})" if status.shape[0] > 1 else ""
        raise SimulationError(
            f"u(t={status[e, 2]}, k={status[e, 1] + 1}) is not finite{member}: the "
            "measurements are too large for the law (overflow)"
        )


def _diverged(status: np.ndarray) -> tuple[tuple[int, int] | None, ...]:
    return tuple((int(k) + 1, int(t)) if code else None for code, k, t in status.tolist())


# -- checking a request ----------------------------------------------------------------------


def _cascades(plants: Any, *, many: bool) -> tuple[Cascade, ...]:
    def one(p: Any) -> Cascade | None:
        if isinstance(p, Cascade):
            return p
        return p.cascade if isinstance(p, CascadePlant) else None

    items = [plants] if one(plants) is not None or not many else plants
    try:
        items = list(items)
    except TypeError:
        items = [items]
    out = [one(p) for p in items]
    if not out or any(c is None for c in out):
        what = "a Cascade or CascadePlant" + (" or a non-empty sequence of them" if many else "")
        raise SimulationError(
            f"plant{'s' if many else ''} must be {what} (the compiled engine runs CARMA "
            f"cascades; run any other BatchPlant with simulate()), got {plants!r}"
        )
    S = {len(c.stages) for c in out}
    if len(S) != 1:
        raise SimulationError(f"every plant must have the same number of stages, got {sorted(S)}")
    return tuple(out)


def _disturbance_source(value: Any, T: int) -> _Source:
    if isinstance(value, DisturbanceDraw | Disturbances):
        return _Source(value, T)
    try:
        items = list(value)
    except TypeError:
        items = []
    if not items or not all(isinstance(x, Disturbances) for x in items):
        raise SimulationError(
            "disturbances must be Disturbances, a DisturbanceDraw, or a non-empty sequence "
            f"of Disturbances (one per member), got {type(value).__name__}"
        )
    return _Source(items, T)


def _memory_filter(value: Any, T: int) -> Any:
    if value is None or callable(value):
        return value
    q = to_float_array("memory_filter", value, SimulationError, "a (T+1) x (T+1) matrix")
    if q.shape != (T + 1, T + 1) or not np.all(np.isfinite(q)):
        raise SimulationError(
            f"memory_filter must be a function or a finite ({T + 1}, {T + 1}) matrix (applied "
            f"along t to every signal of a batch), got shape {q.shape}"
        )
    return frozen(q)


def _apply_filter(memory_filter: Any, rows: np.ndarray) -> np.ndarray:
    """The memory the next batch learns from, from the rows ``y_0..y_{S-1}, u`` of a batch."""
    if isinstance(memory_filter, np.ndarray):
        return rows @ memory_filter.T
    out = to_float_array("memory_filter's result", memory_filter(np.array(rows)), SimulationError)
    if out.shape != rows.shape or not np.all(np.isfinite(out)):
        raise SimulationError(
            f"memory_filter must return finite rows of shape {rows.shape} (y_0..y_(S-1), u "
            f"over t = 0..T), got shape {out.shape}"
        )
    return out


def _spec(
    design: Any,
    reference: Any,
    plants: Any,
    disturbances: Any,
    *,
    many: bool,
    keep: Any,
    initial_batch: Any,
    memory_filter: Any,
    observed: Any,
) -> _Spec:
    if not isinstance(design, CascadeDesign | BaselineDesign):
        raise DesignError(
            f"design must be a CascadeDesign or BaselineDesign, got {type(design).__name__}"
        )
    reference = as_reference(reference)
    T = reference.size - 1
    q = getattr(design, "filter", None)
    if q is not None:  # Solution 2's learning filter: the engine filters the memory itself
        if memory_filter is not None:
            raise SimulationError(
                "the design has a learning filter (design.filter): memory_filter must not "
                "be given as well"
            )
        memory_filter = q.matrix(T)
        if isinstance(initial_batch, BatchRecord) and initial_batch.T == T:
            # the controllers filter a recorded batch 0 as they filter every memory
            initial_batch = BatchRecord(q.apply(initial_batch.y), q.apply(initial_batch.u))
        if design not in _UNFILTERED:  # the same design object every call: its law is kept
            _UNFILTERED[design] = dataclasses.replace(design, filter=None)
        design = _UNFILTERED[design]
    cascades = _cascades(plants, many=many)
    S = len(cascades[0].stages)
    if isinstance(design, CascadeDesign):
        rows = _observed_rows(observed, design.stages)
        if rows[-1] + 1 != S:
            raise SimulationError(
                f"the plant has {S} stages, the design reads {rows[-1] + 1} (observed={rows})"
            )
    elif observed is not None:
        raise SimulationError("observed applies to a cascade design; the baseline reads y0 only")
    else:
        rows = (0,)
    source = _disturbance_source(disturbances, T)
    if not many and source.members != 1:
        raise SimulationError(
            f"disturbances must describe one run, got {source.members} members "
            "(use simulate_fast_ensemble)"
        )
    if source.stages != S:
        raise SimulationError(f"the plant has {S} stages, the disturbances {source.stages}")
    E = max(len(cascades), source.members)
    for name, count in (("plants", len(cascades)), ("disturbances", source.members)):
        if count not in (1, E):
            raise SimulationError(f"{name} must have 1 or {E} members, got {count}")
    if initial_batch is not None and (
        not isinstance(initial_batch, BatchRecord)
        or initial_batch.T != T
        or initial_batch.stages != S
    ):
        raise SimulationError(
            f"initial_batch must be a BatchRecord with {S} stages and T = {T}, "
            f"got {initial_batch!r}"
        )
    _kept(keep, source.batches)
    return _Spec(
        design=design,
        reference=reference,
        cascades=cascades,
        source=source,
        keep=keep,
        initial_batch=initial_batch,
        memory_filter=_memory_filter(memory_filter, T),
        learning_filter=q,
        observed=rows,
        law=_law_of(design, rows),
        plants=_plants_of(cascades),
        members=E,
    )


# -- results -------------------------------------------------------------------------------


def _taken(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array that cannot be written (copied unless nothing can)."""
    arr = _kept_or_copied(name, value)
    if arr.flags.writeable:
        arr.setflags(write=False)
    return arr


def _check_kept(
    kept: Any, y: Any, u: Any, d: Any, sae: Any, rmse: Any, *, lead: tuple[int, ...]
) -> dict[str, np.ndarray]:
    """Shapes of a campaign's arrays (``lead`` is ``()`` or ``(E,)``), read-only."""
    arrays = {
        name: _taken(name, value)
        for name, value in (("y", y), ("u", u), ("d", d), ("sae", sae), ("rmse", rmse))
    }
    raw = np.asarray(kept)
    if raw.ndim != 1 or raw.size == 0 or raw.dtype.kind not in "iu":
        raise SimulationError(f"kept must be a non-empty sequence of batch numbers, got {kept!r}")
    L = len(lead)
    sae_shape = arrays["sae"].shape
    if len(sae_shape) != L + 1 or sae_shape[:L] != lead:
        raise SimulationError(f"sae has shape {sae_shape}, expected {(*lead, 'K')}")
    K = sae_shape[-1]
    if np.any(np.diff(raw) <= 0) or raw[0] < 1 or raw[-1] > K:
        raise SimulationError(f"kept must be increasing batch numbers in 1..{K}, got {kept!r}")
    y = arrays["y"]
    if y.ndim != L + 3 or y.shape[:L] != lead or y.shape[L] < 2 or y.shape[L + 1] != raw.size:
        raise SimulationError(f"y has shape {y.shape}, expected {(*lead, 'S', raw.size, 'T+1')}")
    S, T1 = y.shape[L], y.shape[-1]
    expected = {"u": (*lead, raw.size, T1), "d": (*lead, S, raw.size, T1), "rmse": sae_shape}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise SimulationError(f"{name} has shape {arrays[name].shape}, expected {shape}")
    arrays["kept"] = np.array(raw, dtype=np.int64)
    arrays["kept"].setflags(write=False)
    return arrays


@dataclass(frozen=True, eq=False)
class CampaignResult:
    """A run of ``K`` batches that kept the signals of some of them (read-only arrays).

    Row ``j`` of ``y``, ``u`` and ``d`` is batch ``kept[j]``; ``sae`` and ``rmse``
    cover every batch. A diverged run has NaN signals after ``diverged_at`` and an
    ``inf`` SAE and RMSE from that batch on, as in
    :class:`~cascade_ilc.simulation.SimulationResult`.

    Parameters
    ----------
    label : str
        Which controller produced it.
    reference : array_like
        ``y_r(0..T)``.
    kept : array_like of int
        Batch numbers ``k`` (from 1, increasing) whose signals are kept.
    y : array_like
        Outputs of every stage of the kept batches, ``(S, len(kept), T + 1)``.
    u : array_like
        Input of the kept batches, ``(len(kept), T + 1)``.
    d : array_like
        Disturbances of the kept batches, ``(S, len(kept), T + 1)``.
    sae : array_like
        SAE (50) of every batch, ``(K,)``.
    rmse : array_like
        RMSE over ``t = 1..T`` of every batch, ``(K,)``.
    diverged_at : tuple of int or None, optional
        ``(k, t)`` where the run was stopped, if it was.
    """

    label: str
    reference: np.ndarray
    kept: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    sae: np.ndarray
    rmse: np.ndarray
    diverged_at: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        arrays = _check_kept(self.kept, self.y, self.u, self.d, self.sae, self.rmse, lead=())
        arrays["reference"] = _reference_of(self.reference, self.y)
        for name, value in arrays.items():
            object.__setattr__(self, name, value)

    @property
    def batches(self) -> int:
        """Number of batches ``K`` run."""
        return self.sae.shape[-1]

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.reference.size - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.y.shape[0]

    @property
    def y0(self) -> np.ndarray:
        """Outermost output of the kept batches."""
        return self.y[0]

    @property
    def y1(self) -> np.ndarray:
        """Output of stage 1 of the kept batches."""
        return self.y[1]

    @property
    def error(self) -> np.ndarray:
        """``y_r - y0`` of the kept batches."""
        return self.reference - self.y[0]


def _reference_of(reference: Any, y: np.ndarray) -> np.ndarray:
    ref = as_reference(reference)
    if ref.size != y.shape[-1]:
        raise SimulationError(f"reference has {ref.size} samples, the signals {y.shape[-1]}")
    return ref


@dataclass(frozen=True, eq=False)
class SaeSummary:
    """Statistics of the SAE (50) over the members of an ensemble, batch by batch.

    A member whose run diverged has ``SAE = inf`` from that batch on: it counts in
    ``diverged``, ``worst`` and the quantiles, not in ``mean`` and ``std``.

    Attributes
    ----------
    members : int
        Number of members ``E``.
    levels : numpy.ndarray
        Probability levels of :attr:`quantiles`, in ``[0, 1]``.
    mean : numpy.ndarray
        Mean over the members that had not diverged, ``(K,)`` (NaN if none).
    std : numpy.ndarray
        Sample standard deviation (``ddof = 1``) over the same members (NaN if fewer
        than 2).
    quantiles : numpy.ndarray
        ``(len(levels), K)``: the nearest-rank quantile, the smallest SAE that at
        least a fraction ``level`` of the members do not exceed (level 0: the best).
    best, worst : numpy.ndarray
        Smallest and largest SAE, ``(K,)``.
    diverged : numpy.ndarray
        Number of members whose run had diverged by each batch, ``(K,)``.
    """

    members: int
    levels: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    quantiles: np.ndarray
    best: np.ndarray
    worst: np.ndarray
    diverged: np.ndarray


def sae_summary(sae: Any, levels: Sequence[float] = (0.05, 0.5, 0.95)) -> SaeSummary:
    """Mean, spread, quantiles and extremes of the SAE per batch over an ensemble.

    Parameters
    ----------
    sae : array_like
        ``(E, K)``: the SAE of every member and batch (``inf`` where a run diverged).
    levels : sequence of float, optional
        Probability levels of the quantiles, each in ``[0, 1]``.

    Returns
    -------
    SaeSummary
        One value per batch for every statistic.
    """
    x = to_float_array("sae", sae, SimulationError, "an (E, K) table of numbers")
    if x.ndim != 2 or x.size == 0 or np.any(np.isnan(x)) or np.any(x < 0):
        raise SimulationError(
            f"sae must be a non-empty (E, K) table of SAE values >= 0 (inf where a run "
            f"diverged), got shape {x.shape}"
        )
    q = to_float_array("levels", list(levels), SimulationError, "a sequence of numbers")
    if q.ndim != 1 or not np.all((q >= 0) & (q <= 1)):
        raise SimulationError(f"levels must be numbers in [0, 1], got {list(levels)!r}")
    E = x.shape[0]
    ok = np.isfinite(x)
    count = ok.sum(axis=0)
    total = np.where(ok, x, 0.0).sum(axis=0)
    mean = np.divide(total, count, out=np.full(count.shape, np.nan), where=count > 0)
    dev2 = np.where(ok, np.square(x - np.where(ok, mean, 0.0)), 0.0).sum(axis=0)
    std = np.sqrt(np.divide(dev2, count - 1, out=np.full(count.shape, np.nan), where=count > 1))
    ranked = np.sort(x, axis=0)
    ranks = np.maximum(np.ceil(q * E).astype(int) - 1, 0)  # nearest rank
    return SaeSummary(
        members=E,
        levels=frozen(q),
        mean=frozen(mean),
        std=frozen(std),
        quantiles=frozen(ranked[ranks]),
        best=frozen(ranked[0]),
        worst=frozen(ranked[-1]),
        diverged=frozen(E - count).astype(np.int64),
    )


@dataclass(frozen=True, eq=False)
class FastEnsembleResult:
    """``E`` runs of one design on a leading ensemble axis (read-only arrays).

    Parameters
    ----------
    label : str
        Which controller produced it.
    reference : array_like
        ``y_r(0..T)``.
    kept : array_like of int
        Batch numbers ``k`` (from 1, increasing) whose signals are kept.
    y : array_like
        ``(E, S, len(kept), T + 1)``.
    u : array_like
        ``(E, len(kept), T + 1)``.
    d : array_like
        ``(E, S, len(kept), T + 1)``: the disturbances of the kept batches.
    sae, rmse : array_like
        ``(E, K)``: every batch of every member.
    diverged_at : tuple
        Per member, ``(k, t)`` where its run was stopped, or ``None``.
    """

    label: str
    reference: np.ndarray
    kept: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    sae: np.ndarray
    rmse: np.ndarray
    diverged_at: tuple[tuple[int, int] | None, ...]

    def __post_init__(self) -> None:
        E = np.shape(self.sae)[0] if np.ndim(self.sae) == 2 else -1
        arrays = _check_kept(self.kept, self.y, self.u, self.d, self.sae, self.rmse, lead=(E,))
        arrays["reference"] = _reference_of(self.reference, arrays["y"])
        div = tuple(self.diverged_at)
        if len(div) != E:
            raise SimulationError(
                f"diverged_at must have one entry per member ({E}), got {len(div)}"
            )
        for name, value in arrays.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "diverged_at", div)

    def __len__(self) -> int:
        return self.sae.shape[0]

    def __getitem__(self, e: int) -> SimulationResult | CampaignResult:
        if not isinstance(e, int | np.integer) or not -len(self) <= e < len(self):
            raise SimulationError(
                f"member index must be an integer in 0..{len(self) - 1}, got {e!r}"
            )
        if self.kept.size == self.batches:
            return SimulationResult(
                label=self.label,
                reference=self.reference,
                y=self.y[e],
                u=self.u[e],
                d=self.d[e],
                diverged_at=self.diverged_at[e],
            )
        return CampaignResult(
            label=self.label,
            reference=self.reference,
            kept=self.kept,
            y=self.y[e],
            u=self.u[e],
            d=self.d[e],
            sae=self.sae[e],
            rmse=self.rmse[e],
            diverged_at=self.diverged_at[e],
        )

    @property
    def batches(self) -> int:
        """Number of batches ``K`` run."""
        return self.sae.shape[-1]

    @property
    def T(self) -> int:
        """Last sample index."""
        return self.reference.size - 1

    @property
    def stages(self) -> int:
        """Number of stages ``S``."""
        return self.y.shape[1]

    @property
    def y0(self) -> np.ndarray:
        """Outermost outputs of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.y[:, 0]

    @property
    def y1(self) -> np.ndarray:
        """Outputs of stage 1 of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.y[:, 1]

    @property
    def error(self) -> np.ndarray:
        """``y_r - y0`` of the kept batches, ``(E, len(kept), T + 1)``."""
        return self.reference - self.y[:, 0]

    def summary(self, levels: Sequence[float] = (0.05, 0.5, 0.95)) -> SaeSummary:
        """SAE per batch over the members: mean, spread, quantiles, best and worst.

        Parameters
        ----------
        levels : sequence of float, optional
            Probability levels of the quantiles.

        Returns
        -------
        SaeSummary
            See :func:`sae_summary`.
        """
        return sae_summary(self.sae, levels)


# -- the public entry points -----------------------------------------------------------------


def simulate_fast(
    design: CascadeDesign | BaselineDesign,
    reference: Any,
    plant: Cascade | CascadePlant,
    disturbances: Disturbances | DisturbanceDraw,
    *,
    keep: str | int = "all",
    initial_batch: BatchRecord | None = None,
    memory_filter: Any = None,
    observed: Sequence[int] | None = None,
    label: str = "",
    engine: str = "auto",
) -> SimulationResult | CampaignResult:
    """Run ``K`` closed-loop batches of a design against a CARMA cascade, compiled.

    The same closed loop as :func:`~cascade_ilc.simulation.simulate` with an
    :class:`~cascade_ilc.controllers.IntegratedController` (a
    :class:`~cascade_ilc.design.CascadeDesign`) or a
    :class:`~cascade_ilc.controllers.BaselineController` (a
    :class:`~cascade_ilc.design.BaselineDesign`) and a
    :class:`~cascade_ilc.simulation.CascadePlant`, computed through the collapsed law.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The law to run.
    reference : array_like
        ``y_r(0..T)``.
    plant : Cascade or CascadePlant
        The true process: any number of stages (those a cascade design reads, see
        ``observed``) and orders.
    disturbances : Disturbances or DisturbanceDraw
        Equation errors of every stage, batch and sample; a :class:`DisturbanceDraw`
        (one seed) draws them batch by batch. They set ``K``.
    keep : {"all", "sae"} or int, optional
        Signals to keep: every batch (a ``SimulationResult``), every ``n``-th batch and
        the last, or the last only (a :class:`CampaignResult`; SAE and RMSE of every
        batch are always kept).
    initial_batch : BatchRecord, optional
        Recorded batch 0; zeros when omitted.
    memory_filter : array_like or callable, optional
        What the next batch learns from instead of the batch just run: a
        ``(T+1) x (T+1)`` matrix ``Q`` applied along ``t`` to each signal (inside the
        compiled loop), or a function taking the batch's rows ``y_0..y_{S-1}, u``
        (an ``(S+1, T+1)`` array) and returning the memory's rows (called between
        batches).
    observed : sequence of int, optional
        For a cascade design with fewer stages than the plant, the plant stage each
        design stage reads (as for :class:`~cascade_ilc.controllers.IntegratedController`).
    label : str, optional
        Stored in the result.
    engine : {"auto", "compiled", "python"}, optional
        ``"auto"`` compiles when numba is available and otherwise warns and runs the
        step-by-step controllers; ``"python"`` always runs them (the reference).

    Returns
    -------
    SimulationResult or CampaignResult
        ``SimulationResult`` when ``keep="all"``.
    """
    spec = _spec(
        design, reference, plant, disturbances,
        many=False, keep=keep, initial_batch=initial_batch, memory_filter=memory_filter,
        observed=observed,
    )  # fmt: skip
    run = _drive(spec, _use_compiled(engine))
    S = spec.plants.stages
    diverged = _diverged(run.status)[0]
    if isinstance(keep, str) and keep == "all":
        return SimulationResult(
            label=label,
            reference=spec.reference,
            y=run.y[0, :S],
            u=run.y[0, S],
            d=run.d[0],
            diverged_at=diverged,
        )
    return CampaignResult(
        label=label,
        reference=spec.reference,
        kept=run.kept,
        y=run.y[0, :S],
        u=run.y[0, S],
        d=run.d[0],
        sae=run.sae[0],
        rmse=np.sqrt(run.ssq[0] / spec.T),
        diverged_at=diverged,
    )


def simulate_fast_ensemble(
    design: CascadeDesign | BaselineDesign,
    reference: Any,
    plants: Cascade | CascadePlant | Sequence[Cascade | CascadePlant],
    disturbances: Disturbances | DisturbanceDraw | Sequence[Disturbances],
    *,
    keep: str | int = "all",
    initial_batch: BatchRecord | None = None,
    memory_filter: Any = None,
    observed: Sequence[int] | None = None,
    label: str = "",
    engine: str = "auto",
    executor: Any = None,
) -> FastEnsembleResult:
    """Run ``E`` closed loops of one design at once: other noise, other plants, or both.

    Member ``e`` is the run of :func:`simulate_fast` with plant ``e`` and disturbances
    ``e`` (a single plant or realization is shared by every member).

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The law every member runs.
    reference : array_like
        ``y_r(0..T)``.
    plants : Cascade, CascadePlant, or sequence of them
        One true process for every member, or one per member (e.g. from
        :func:`perturbed_plants`).
    disturbances : Disturbances, DisturbanceDraw, or sequence of Disturbances
        One realization for every member, one per member, or a
        :class:`DisturbanceDraw` with one seed per member (drawn batch by batch, the
        numbers of ``Disturbances.draw`` with that seed).
    keep : {"all", "sae"} or int, optional
        Signals to keep, as in :func:`simulate_fast`.
    initial_batch : BatchRecord, optional
        Recorded batch 0 of every member; zeros when omitted.
    memory_filter : array_like or callable, optional
        As in :func:`simulate_fast`.
    observed : sequence of int, optional
        As in :func:`simulate_fast`.
    label : str, optional
        Stored in the result.
    engine : {"auto", "compiled", "python"}, optional
        As in :func:`simulate_fast`.
    executor : concurrent.futures.Executor, optional
        Run the members on it, in chunks of consecutive members (each member's run is
        independent of the others: the same numbers as without). A ``memory_filter``
        function must then be importable (no closure or lambda).

    Returns
    -------
    FastEnsembleResult
        Signals of the kept batches and the SAE of every batch, on a leading
        ensemble axis; :meth:`FastEnsembleResult.summary` gives its statistics.
    """
    spec = _spec(
        design, reference, plants, disturbances,
        many=True, keep=keep, initial_batch=initial_batch, memory_filter=memory_filter,
        observed=observed,
    )  # fmt: skip
    executor = check_executor(executor)
    if executor is not None and spec.members > 1:
        options = {"keep": keep, "initial_batch": initial_batch, "memory_filter": memory_filter,
                   "observed": observed, "label": label, "engine": engine}  # fmt: skip
        return _ensemble_on(executor, design, spec, disturbances, options)
    run = _drive(spec, _use_compiled(engine))
    S, E = spec.plants.stages, spec.members
    return FastEnsembleResult(
        label=label,
        reference=spec.reference,
        kept=run.kept,
        y=run.y[:, :S],
        u=run.y[:, S],
        d=np.broadcast_to(run.d, (E, *run.d.shape[1:])),
        sae=run.sae,
        rmse=np.sqrt(run.ssq / spec.T),
        diverged_at=_diverged(run.status),
    )


def _members(value: Any, a: int, b: int) -> Any:
    """Members ``a..b-1`` of plants or disturbances (one shared by all stays as it is)."""
    if isinstance(value, DisturbanceDraw):
        shared = len(value.seeds) == 1
        return value if shared else dataclasses.replace(value, seeds=value.seeds[a:b])
    if isinstance(value, Disturbances) or len(value) == 1:
        return value
    return list(value)[a:b]


def _ensemble_part(
    part: tuple[int, int],
    design: Any,
    reference: np.ndarray,
    plants: Any,
    disturbances: Any,
    options: dict[str, Any],
) -> FastEnsembleResult:
    """Members ``part[0]..part[1]-1`` of an ensemble (what an executor's worker runs)."""
    a, b = part
    return simulate_fast_ensemble(
        design, reference, _members(plants, a, b), _members(disturbances, a, b), **options
    )


def _ensemble_on(
    executor: Any, design: Any, spec: _Spec, disturbances: Any, options: dict[str, Any]
) -> FastEnsembleResult:
    """An ensemble run in chunks of consecutive members on an executor, put back together."""
    E = spec.members
    size = math.ceil(E / (4 * workers_of(executor)))
    parts = [(c[0], c[-1] + 1) for c in chunked(range(E), size)]
    fixed = (design, spec.reference, spec.cascades, disturbances, options)
    done = [f.result() for f in [executor.submit(_ensemble_part, p, *fixed) for p in parts]]
    joined = {
        name: np.concatenate([getattr(r, name) for r in done])
        for name in ("y", "u", "d", "sae", "rmse")
    }
    return FastEnsembleResult(
        label=done[0].label,
        reference=done[0].reference,
        kept=done[0].kept,
        diverged_at=tuple(x for r in done for x in r.diverged_at),
        **joined,
    )


def perturbed_plants(cascade: Cascade, count: int, scale: float, seed: int) -> tuple[Cascade, ...]:
    """True processes scattered around a cascade: every coefficient scaled by ``1 + scale n``.

    ``n`` is standard normal, drawn afresh for every coefficient of every member;
    the lag-0 coefficient of ``A`` (1) and zero coefficients (e.g. ``b_0 = 0`` of a
    strictly proper stage) are left as they are, so the structure is kept.

    Parameters
    ----------
    cascade : Cascade
        The nominal process.
    count : int
        Number of members ``E >= 1``.
    scale : float
        Relative standard deviation of the coefficients, ``>= 0``.
    seed : int
        Seed (``>= 0``) of the generator: same seed, same plants.

    Returns
    -------
    tuple of Cascade
        ``count`` cascades with the stage names of ``cascade``.
    """
    if not isinstance(cascade, Cascade):
        raise SimulationError(f"cascade must be a Cascade, got {type(cascade).__name__}")
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
        raise SimulationError(f"count must be an integer >= 1, got {count!r}")
    sc = to_float_array("scale", scale, SimulationError, "a number")
    if sc.ndim or not np.isfinite(sc) or sc < 0:
        raise SimulationError(f"scale must be a finite number >= 0, got {scale!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SimulationError(f"seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    out = []
    for _ in range(int(count)):
        stages = []
        for st in cascade.stages:
            a = st.A * (1.0 + float(sc) * rng.standard_normal(st.A.size))
            b = st.B * (1.0 + float(sc) * rng.standard_normal(st.B.size))
            a[0] = 1.0
            stages.append(SubProcess(a, b, st.name))
        out.append(Cascade(tuple(stages)))
    return tuple(out)


# -- a step-by-step controller on the collapsed law ---------------------------------------


class FastController(BatchController):
    """Solution 2 or Solution 1, one sample at a time, read from the collapsed law.

    Gives the inputs of :class:`~cascade_ilc.controllers.IntegratedController` (for a
    :class:`~cascade_ilc.design.CascadeDesign`) or of
    :class:`~cascade_ilc.controllers.BaselineController` (for a
    :class:`~cascade_ilc.design.BaselineDesign`) to rounding, with the same calls,
    checks and errors, at a fraction of the cost per call: the part of the law that
    reads only the previous batch, ``E e(t+1..t+N, k-1)``, is computed for the whole
    batch when the previous one closes, and a step evaluates the remaining few terms
    of :class:`~cascade_ilc.law.CollapsedLaw` in plain Python floats, then (34).

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design to run.
    reference : array_like
        ``y_r(0..T)``.
    initial_batch : BatchRecord, optional
        Recorded batch 0; zeros when omitted.
    stages : int, optional
        Number of stages of the process, for a baseline design (default 2), whose law
        reads ``y0`` only. For a cascade design it follows from ``observed``.
    observed : sequence of int, optional
        For a cascade design with fewer stages than the process, the process stage
        each design stage reads (see :class:`~cascade_ilc.controllers.BatchController`).
    """

    form: ClassVar[str] = "the collapsed law"

    def __init__(
        self,
        design: CascadeDesign | BaselineDesign,
        reference: Any,
        initial_batch: BatchRecord | None = None,
        *,
        stages: int | None = None,
        observed: Sequence[int] | None = None,
    ):
        if not isinstance(design, CascadeDesign | BaselineDesign):
            raise DesignError(
                f"{self.form} needs a CascadeDesign or BaselineDesign, got {type(design).__name__}"
            )
        cascade = isinstance(design, CascadeDesign)
        if not cascade and observed is not None:
            raise SimulationError("observed applies to a cascade design; the baseline reads y0")
        natural = _observed_rows(observed, design.stages)[-1] + 1 if cascade else 2
        count = natural if stages is None else stages
        bad = isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 2
        if bad or (cascade and count != natural):
            expected = f"{natural} (the design's)" if cascade else "an integer >= 2"
            raise SimulationError(f"stages must be {expected}, got {stages!r}")
        self._stages = int(count)
        self._needs = cascade
        super().__init__(design, reference, initial_batch, observed=observed)
        law = design.law
        self._terms = tuple(
            (self.observed[i], tuple(c[0].tolist()), last - c.shape[1] + 1)
            for i, (c, last) in enumerate(zip(law.outputs, law.output_last, strict=True))
            if c.shape[1]
        )
        self._moves = tuple(law.moves[0].tolist())
        self._error = np.array(law.error[0])
        self._load_memory()
        self._fresh_batch()

    @property
    def stages(self) -> int:
        """Number of stages ``S`` whose outputs are recorded."""
        return self._stages

    @property
    def needs_inner(self) -> bool:  # type: ignore[override]
        """Whether :meth:`observe_inner` is required (not for the baseline)."""
        return self._needs

    def _load_memory(self) -> None:
        """Lists of the memory, and ``E e(t+1..t+N, k-1)`` for every ``t`` of the batch."""
        self._pl = [row.tolist() for row in self._prev]
        with np.errstate(over="ignore", invalid="ignore"):  # step() refuses what overflows
            e = self._yr_ext - self._y0p_ext  # y_r - y0(., k-1), held beyond T
            windows = np.lib.stride_tricks.sliding_window_view(e[1:], self.design.N)
            self._ffe = (windows[: self.T + 1] @ self._error).tolist()

    def _fresh_batch(self) -> None:
        size = self._cur.shape[1]
        self._cl = [[0.0] * size for _ in range(self._stages + 1)]  # this batch
        self._dk = [[0.0] * size for _ in range(self._stages + 1)]  # its Δk

    def _on_end_batch(self) -> None:
        self._load_memory()

    def _restore_extra(self, state: Any) -> None:
        self._load_memory()  # the memory restored by BatchController.restore (a store)

    def start_batch(self) -> None:
        """Begin batch ``k``: every signal of the new batch starts from rest."""
        super().start_batch()
        self._fresh_batch()

    def step(self, y: Any) -> float:
        """Take the outputs measured at the current sample and return ``u(t, k)``.

        Parameters
        ----------
        y : float or sequence of float
            ``y0(t, k)``; for a chain of ``S > 2`` stages, ``y_0(t)..y_{S-2}(t)``.

        Returns
        -------
        float
            ``u(t, k)``.
        """
        t = self._t + 1
        if self._phase == "idle" or (self._phase == "y1" and self._needs) or t > self.T:
            return super().step(y)  # raises the call-order error
        S = self._stages
        if S == 2 and isinstance(y, float | int) and not isinstance(y, bool) and math.isfinite(y):
            values = (float(y),)
        else:
            values = self._measured(y, t)  # checks, and raises on bad input
        p = self._pad + t
        cl, dk, pl = self._cl, self._dk, self._pl
        for i, x in enumerate(values):
            cl[i][p] = x
            dk[i][p] = x - pl[i][p]
        v = self._ffe[t]
        for row, coefs, offset in self._terms:
            w, s = dk[row], p + offset
            for c in coefs:
                v += c * w[s]
                s += 1
        if self._moves:
            du, s = dk[S], p - len(self._moves)
            for c in self._moves:
                v += c * (du[s] - du[s - 1])
                s += 1
        cu, pu = cl[S], pl[S]
        u = cu[p - 1] + pu[p] - pu[p - 1] + v  # (34)
        if not math.isfinite(u):
            for i in range(len(values)):
                cl[i][p] = dk[i][p] = 0.0  # as if this step had not been called
            raise SimulationError(
                f"u(t={t}, k={self.k}) is {u}: the measurements are too large for the law "
                "(overflow); the controller's memory is unchanged"
            )
        cu[p] = u
        dk[S][p] = u - pu[p]
        self._t = t
        self._phase = "y1"
        return u

    def observe_inner(self, y: float, *, applied_u: float | None = None) -> None:
        """Take the innermost output ``y_{S-1}(t, k)``, measured after ``u(t, k)``.

        Parameters
        ----------
        y : float
            Innermost output at the current sample.
        applied_u : float, optional
            The input the actuator really applied at ``t`` (see :meth:`report_applied`).
        """
        S = self._stages
        p = self._pad + self._t
        fast = applied_u is None and isinstance(y, float) and math.isfinite(y)
        if self._phase == "y1" and fast:
            x = float(y)
            self._phase = "y0"
        else:
            self._sync()
            commanded = self._cl[S][p] if self._phase == "y1" else None
            try:
                super().observe_inner(y, applied_u=applied_u)  # checks; raises on bad input
            except Exception:
                if commanded is not None:
                    self._set_u(commanded)  # the memory is as before the call
                raise
            x = float(self._cur[S - 1, p])
            self._set_u(float(self._cur[S, p]))
        self._cl[S - 1][p] = x
        self._dk[S - 1][p] = x - self._pl[S - 1][p]

    def report_applied(self, u: float) -> None:
        """Store the input the actuator really applied at the current sample.

        Parameters
        ----------
        u : float
            The applied input ``u(t, k)``, finite; it replaces ``u(t, k)`` in the
            memory, as in :meth:`BatchController.report_applied`.
        """
        super().report_applied(u)  # checks the call order and the value
        self._set_u(float(self._cur[self._stages, self._pad + self._t]))

    def _set_u(self, u: float) -> None:
        p, S = self._pad + self._t, self._stages
        self._cl[S][p] = u
        self._dk[S][p] = u - self._pl[S][p]

    def _sync(self) -> None:
        """Write this batch's lists into the arrays the base class reads."""
        if self._phase != "idle":
            self._cur[:] = self._cl

    @property
    def current(self) -> BatchRecord:
        """The batch in progress as stored (see :attr:`BatchController.current`)."""
        self._sync()
        return super().current

    def end_batch(self) -> BatchRecord:
        """Close batch ``k`` and make it the memory of batch ``k + 1``.

        Returns
        -------
        BatchRecord
            The batch just closed.
        """
        self._sync()
        return super().end_batch()

    def abort_batch(self, *, learn: bool = False) -> int:
        """End batch ``k`` early, as :meth:`BatchController.abort_batch` does.

        Parameters
        ----------
        learn : bool, optional
            Learn from the samples given so far (default ``False``).

        Returns
        -------
        int
            The number of complete samples of the batch.
        """
        self._sync()
        samples = super().abort_batch(learn=learn)
        self._load_memory()
        return samples
