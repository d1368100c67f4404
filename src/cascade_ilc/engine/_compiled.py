"""The compiled closed loop: the numba kernel, its runner and the specialized kernels.

:func:`_run_batches` is the general kernel (structure read from arrays); a run of at
least :data:`SPECIALIZE_SAMPLES` samples, or one whose structure was compiled before,
runs a kernel generated for its structure by :mod:`cascade_ilc._kernels`.
:class:`_Compiled` hands a checked request (:class:`~cascade_ilc.engine._driver._Spec`)
to it block by block.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..exceptions import SimulationError
from ..learning_filter import _recursion
from ..simulation import DIVERGENCE_LIMIT

if TYPE_CHECKING:
    from ._driver import _Spec

_ENGINES = ("auto", "compiled", "python")

_BANDS: dict[int, tuple] = {}  # id of a filter matrix: (it, a copy, its band)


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

    Per member ``e`` and batch, in the causal order of docs/conventions.md ("Signals and
    time"): the stages ``S-2..0`` are measured (1), the collapsed law gives ``u(t)``
    through (34), and the innermost stage (2) responds. ``E`` members, ``S`` stages,
    samples ``t = 0..T``; a per-member array may have one row shared by every member
    (``A.shape[0] == 1``, likewise ``d``).

    The plant (CARMA coefficients, zero-padded to the largest order):
        ``A`` (Ep, S, max n + 1): ``A_i`` of every stage, ``A[., i, 0] = 1``;
        ``n`` (S,) int: orders of ``A_i``; ``B`` (Ep, S, max m + 1): ``B_i``, and
        ``m`` (S,) int their orders.
    The law (first rows of the collapsed law, see :class:`~cascade_ilc.law.StepLaw`):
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
    # long: the general numba kernel, one loop nest over members, batches and samples so
    # that it compiles to one function with no calls on the sample path (docs above)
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
    """Resolve a checked ``engine``; warn once when ``"auto"`` has to fall back."""
    global _WARNED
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
        self.yr_ext = np.empty(T + 1 + N)
        self.yr_ext[: T + 1] = spec.reference
        self.yr_ext[T + 1 :] = spec.reference[-1]
        self.yr = self.yr_ext[: T + 1]  # a view (writable, as the kernel's signature takes it)
        lf = spec.learning_filter
        rec = None if lf is None else _recursion(lf.cutoff, lf.order)
        self.qrec, self.qh0 = _NO_RECURSION if rec is None else (np.array(rec[0]), rec[1])
        if rec is None and lf is not None:  # the banded Q where the recursion does not hold
            mf = lf.matrix(T)
            hit = _BANDS.get(id(mf))
            if hit is None or hit[0] is not mf:
                if len(_BANDS) >= 8:
                    _BANDS.pop(next(iter(_BANDS)))
                hit = _BANDS[id(mf)] = (mf, np.array(mf), *_band(mf))
            self.qmat, self.qlo, self.qhi = hit[1:]
        else:
            self.qmat, self.qlo, self.qhi = _NO_FILTER
        S = plants.stages
        self.memory0 = np.zeros((S + 1, self.pad + T + 1))
        self.memory0[:, self.pad :] = spec.memory

        self.kernel = _specialized(spec) or self.kernel
        self.drawn: tuple | None = None  # (a reader, its drawer)

    def open(self, e0: int, e1: int) -> None:
        self.e0, self.e1 = e0, e1
        self.memory = self.memory0[None].repeat(e1 - e0, axis=0)
        A, B = self.spec.plants.A, self.spec.plants.B
        self.A = A if A.shape[0] == 1 else np.ascontiguousarray(A[e0:e1])
        self.B = B if B.shape[0] == 1 else np.ascontiguousarray(B[e0:e1])

    def drawer(self, reader: Any) -> Any:
        """The kernel that draws ``reader``'s disturbances itself, or ``None``.

        One that is worth it (:func:`_specialized`), for a run of one member whose every
        stage is drawn by ``_pcg`` (:meth:`~._disturbances._Reader.plan`: no values
        table, no noise that may overflow) and one at least with noise.
        """
        from . import _pcg

        if self.spec.members != 1 or reader.pcg is None:
            return None
        if self.drawn is None or self.drawn[0] is not reader:
            kinds = reader.plan()[0]
            ok = not (kinds == _pcg.SKIP).any()
            self.drawn = (reader, _specialized(self.spec, tuple(kinds.tolist())) if ok else None)
        return self.drawn[1]

    def run(self, k0: int, d: np.ndarray, run: _Run, reader: Any = None) -> None:
        """Batches ``k0 ..`` of ``d`` (read-only, ``(1 or e1-e0, S, K', T+1)``).

        With ``reader``, :meth:`drawer`'s kernel draws them itself from the reader's
        streams (``d`` is empty, ``(1, S, K', 0)``) and writes the kept ones into
        ``run.d``.
        """
        law, plants = self.spec.law, self.spec.plants
        e0, e1 = self.e0, self.e1
        kernel, draws = self.kernel, ()
        if reader is not None:
            _, scales, bases = reader.plan()
            kernel, draws = self.drawer(reader), (scales, bases, reader.pcg[1], run.d[e0:e1])
        kernel(
            self.A, plants.n, self.B, plants.m,
            *law.kernel_arrays,
            self.yr, self.yr_ext, d, k0, self.memory, run.slots,
            run.y[e0:e1], run.sae[e0:e1], run.ssq[e0:e1], run.status[e0:e1],
            self.qmat, self.qlo, self.qhi, self.qrec, self.qh0, DIVERGENCE_LIMIT, self.pad,
            *draws,
        )  # fmt: skip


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


def lanes_for(members: int) -> int:
    """Members per block of the lane kernel for an ensemble of ``members`` (0: none)."""
    from .. import _kernels

    return _kernels.LANES if members >= _kernels.LANES else 0


def _specialized(spec: _Spec, draws: tuple = ()) -> Any:
    """The kernel specialized to ``spec``'s structure, when worth it; else ``None``.

    ``draws``: the kinds of the stages (``_pcg``) of the scalar kernel that draws them.
    """
    from .. import _kernels

    law, plants = spec.law, spec.plants
    key = _kernels.structure(plants.stages, plants.n.tolist(), plants.m.tolist(), *law.shape)
    key = (*key, lanes_for(spec.members), *((draws,) if draws else ()))
    samples = spec.members * spec.source.batches * (spec.T + 1)
    if samples < SPECIALIZE_SAMPLES and not _kernels.cached(key):
        return None
    return _kernels.load(key, lambda: _kernel().signatures[0])
