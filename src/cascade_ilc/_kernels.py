"""Closed-loop kernels specialized to one structure of the collapsed law and the plant.

The general kernel of :mod:`cascade_ilc.engine` reads the stage count, the orders of
the plant and the window widths of the law from arrays, so every sample runs loops of
unknown length through indirect indices and keeps the signals in memory. Here the same
arithmetic is written out as Python source for one structure (stages ``S``, orders
``n_i``/``m_i``, the law's windows, the number of moves ``q``): every loop unrolled,
the coefficients and the recent samples of every signal held in local variables (so
the recursion runs in registers), the terms that read only batch ``k - 1`` summed once
per batch before the recursion (``E e(t+1..t+N, k-1)`` and the memory's part of
every window, as in the general kernel). Every sum adds its terms in the order of
:func:`rank` (what was ready long before first, this sample's values last), as the
general kernel does, so the chain from one sample to the next is one multiply-add per
link and every kernel gives the same numbers to the last bit. The learning filter of a
design runs in recursive form after each batch (``learning_filter._recursion``), four
samples per step (:func:`_filter_lines`; the scalar kernel on all signal rows at once,
the lane kernel row by row on the lanes), which changes its rounding only (the memory
agrees with ``Q`` times the batch to about 1e-14 of the batch's size).

The source is written once per structure into a cache directory
(``$CASCADE_ILC_KERNELS``, else ``$XDG_CACHE_HOME/cascade_ilc/kernels`` or
``~/.cache/cascade_ilc/kernels``) and compiled by numba with its disk cache, so a
later process loads the machine code instead of compiling again. Anything that fails
(no writable directory, a compile error) leaves the general kernel in charge.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

__all__: list[str] = []

#: Changes whenever the generated source changes (part of every file name).
VERSION = 10

#: Structures with more unrolled terms than this run the general kernel.
MAX_TERMS = 400

_LOADED: dict[tuple, Any] = {}
_FAILED: set[tuple] = set()


def structure(S: int, n: Any, m: Any, rows: Any, last: Any, width: Any, q: int) -> tuple:
    """The key of a specialized kernel: what the generated source depends on."""
    terms = tuple((int(r), int(o), int(p)) for r, o, p in zip(rows, last, width, strict=True))
    return (VERSION, int(S), tuple(int(x) for x in n), tuple(int(x) for x in m), terms, int(q))


def _needs(key: tuple) -> list[int]:
    """Deepest lag of every signal row (``y_0..y_{S-1}, u``) the recursion reads."""
    _, S, n, m, terms, q = key
    need = [0] * (S + 1)
    for i in range(S):
        need[i] = max(need[i], n[i])
        need[i + 1] = max(need[i + 1], m[i])
    for r, o, p in terms:
        if p:
            need[r] = max(need[r], p - 1 - o)
    need[S] = max(need[S], q + 1, 1)
    return need


def size(key: tuple) -> int:
    """Number of unrolled multiply-adds per sample."""
    _, S, n, m, terms, q = key
    return sum(n) + sum(m) + S + sum(p for _, _, p in terms) + q


def rank(S: int, r: int, lag: int) -> int:
    """When signal row ``r`` at ``t - lag`` is ready in sample ``t``: the order of the sums.

    0: long before (summed first, off the critical path); 1: ``y_{S-1}(t-1)``, the last
    value of the previous sample; 2: a value of this sample. Every sum of the kernels
    (the general one included) adds its terms in increasing rank, so the chain from
    ``y_{S-1}(t-1)`` through ``y_0(t)`` and ``u(t)`` to ``y_{S-1}(t)`` is one
    multiply-add per link.
    """
    return 2 if lag == 0 else (1 if r == S - 1 and lag == 1 else 0)


def _stage_terms(key: tuple, i: int, src: int, fresh: set[int]) -> list[tuple[str, str, int, int]]:
    """``(op, coefficient, row, lag)`` of stage ``i``'s output (1)-(2), added to ``d_i(t)``.

    ``-a_j y_i(t-j)`` then ``+b_j x(t-j)`` (``x`` row ``src``), in increasing
    :func:`rank`; a value not computed yet in this sample (``x(t)`` of the innermost
    stage, read by the stage outside it) is 0 and left out.
    """
    _, S, n, m, _, _ = key
    terms = [("-", f"a{i}_{j}", i, j) for j in range(1, n[i] + 1)]
    terms += [("+", f"b{i}_{j}", src, j) for j in range(m[i] + 1) if j or src in fresh]
    return sorted(terms, key=lambda term: rank(S, term[2], term[3]))


def _law_terms(key: tuple) -> list[tuple[str, int, int]]:
    """``(coefficient, row, lag)`` of the law (33)-(34), added to ``ff(t) + u(t-1)``.

    The windows' terms, then the moves ``g_j (u(t-q+j) - u(t-q+j-1))`` (row ``-1``,
    lag ``q - j``), in increasing :func:`rank` (stable: the windows' order otherwise).
    """
    _, S, _, _, terms, q = key
    out = [(f"w{i}_{j}", r, p - 1 - o - j) for i, (r, o, p) in enumerate(terms) for j in range(p)]
    out += [(f"g{j}", -1, q - j) for j in range(q)]
    return sorted(out, key=lambda term: 0 if term[1] < 0 else rank(S, term[1], term[2]))


def _prologue(put: Any, drawn: bool = False) -> None:
    """The lines every generated kernel starts with: imports, the signature, the sizes.

    ``drawn``: the kernel draws its disturbances (:func:`_draw_lines`), four more
    arguments.
    """
    put(0, "import math")
    put(0, "import numpy as np")
    if drawn:
        put(0, "from cascade_ilc.engine._pcg import draw as _draw, row as _row")
    put(0, "")
    put(0, "")
    put(0, "def kernel(A, n, B, m, law_e, rows, last, width, coef, moves, yr, yr_ext, d, k0,")
    put(0, "           memory, slots, y_out, sae, ssq, status, qmat, qlo, qhi, qrec, qh0,")
    put(0, "           limit, pad" + ("," if drawn else "):"))
    if drawn:
        put(0, "           dscale, dbase, dstate, d_out):")
    put(1, "E = memory.shape[0]")
    put(1, "T = yr.shape[0] - 1")
    put(1, "N = law_e.shape[0]")
    put(1, "P = pad")


def _coefficient_lines(put: Any, key: tuple) -> None:
    """The law's window and move coefficients read into locals ``w{i}_{j}``, ``g{j}``."""
    _, _, _, _, terms, q = key
    for i, (_, _, p) in enumerate(terms):
        for j in range(p):
            put(1, f"w{i}_{j} = coef[{i}, {j}]")
    for j in range(q):
        put(1, f"g{j} = moves[{j}]")


def _batch_terms_lines(
    put: Any, key: tuple, depth: int, lane: str = "", at: str = "mem[{r}, {c}{lane}]"
) -> None:
    """``f -=`` the window terms and the moves on batch ``k - 1`` (the law's part read once).

    ``at`` is the memory's sample ``{c}`` of row ``{r}``; ``lane`` ends every memory
    index (``", l"`` in the lane kernel).
    """
    _, S, _, _, terms, q = key

    def mem(r: int, c: str) -> str:
        return at.format(r=r, c=c, lane=lane)

    for i, (r, o, p) in enumerate(terms):
        for j in range(p):
            put(depth, f"f -= w{i}_{j} * {mem(r, f'c + {o - p + 1 + j}')}")
    for j in range(q):
        old, older = mem(S, f"c - {q - j}"), mem(S, f"c - {q - j + 1}")
        put(depth, f"f -= g{j} * ({old} - {older})")


def _plant_lines(put: Any, key: tuple, depth: int, target: str) -> None:
    """Every stage's ``A``/``B`` coefficients of plant ``pe`` read into ``target``.

    ``target`` names coefficient ``j`` of stage ``i`` of ``{c}`` (``a`` or ``b``).
    """
    _, S, n, m, _, _ = key
    for i in range(S):
        for j in range(1, n[i] + 1):
            put(depth, f"{target.format(c='a', i=i, j=j)} = A[pe, {i}, {j}]")
        for j in range(m[i] + 1):
            put(depth, f"{target.format(c='b', i=i, j=j)} = B[pe, {i}, {j}]")


def source(key: tuple, draws: tuple = ()) -> str:
    """Python source of the kernel for ``key`` (same arguments as the general kernel).

    ``draws``: none, or per stage its kind of ``engine._pcg`` (``UNIFORM``, ``NORMAL``
    or ``BASE``): the kernel then draws the disturbances itself (:func:`_draw_lines`).
    """
    # long: the generated kernel written top to bottom, in the order it runs
    S = key[1]
    dr = _Draws(draws)
    need = _needs(key)
    L: list[str] = []

    def put(depth: int, text: str) -> None:
        L.append("    " * depth + text)

    def x(r: int, lag: int, fresh: set[int]) -> str:
        # row r at t - lag; a row not yet computed at this sample reads 0.0, as the
        # general kernel reads its freshly zeroed buffer
        return "0.0" if lag == 0 and r not in fresh else f"x{r}_{lag}"

    R = _row_lanes(S)
    put(0, f"# generated by cascade_ilc._kernels for {key!r}: do not edit")
    _prologue(put, bool(draws))
    # the batch run and the memory laid out [sample, row] (rows padded to R with zeros):
    # the learning filter runs on all rows at once, one vector per sample
    put(1, f"nxt = np.zeros((P + T + 1, {R}))")
    put(1, f"mem = np.zeros((P + T + 1, {R}))")
    put(1, "ff = np.empty(T + 1)")
    put(1, "err = np.empty(T + 1 + N)")
    dr.setup(put)
    _coefficient_lines(put, key)
    put(1, "for e in range(E):")
    put(2, "if status[e, 0] != 0:")
    put(3, "continue")
    put(2, "pe = e if A.shape[0] > 1 else 0")
    put(2, "de = e if d.shape[0] > 1 else 0")
    _plant_lines(put, key, 2, "{c}{i}_{j}")
    put(2, "for c in range(P + T + 1):")
    for r in range(S + 1):
        put(3, f"mem[c, {r}] = memory[e, {r}, c]")
    dr.member(put)
    put(2, "for kk in range(d.shape[2]):")
    put(3, "k = k0 + kk")
    dr.batch(put)
    # what reads only batch k - 1, once per batch
    put(3, "for j in range(T + 1 + N):")
    put(4, "err[j] = yr_ext[j] - mem[P + min(j, T), 0]")
    put(3, "for t in range(T + 1):")
    put(4, "c = P + t")
    put(4, f"f = mem[c, {S}] - mem[c - 1, {S}]")
    put(4, "for j in range(N):")
    put(5, "f += law_e[j] * err[t + 1 + j]")
    _batch_terms_lines(put, key, 4, at="mem[{c}, {r}]")
    put(4, "ff[t] = f")
    for r in range(S + 1):
        for lag in range(need[r] + 1):
            put(3, f"x{r}_{lag} = 0.0")
    put(3, "code = 0")
    put(3, "stop = T")
    put(3, "acc = 0.0")
    put(3, "acc2 = 0.0")
    put(3, "for t in range(T + 1):")
    put(4, "c = P + t")
    for r in range(S + 1):
        for lag in range(need[r], 0, -1):
            put(4, f"x{r}_{lag} = x{r}_{lag - 1}")
    fresh: set[int] = set()
    dr.sample(put)
    put(4, "bad = False")

    def output(i: int, src: int) -> None:
        put(4, f"x{i}_0 = {dr.at(i)}")
        for op, cf, r, lag in _stage_terms(key, i, src, fresh):
            put(4, f"x{i}_0 {op}= {cf} * {x(r, lag, fresh)}")
        put(4, f"nxt[c, {i}] = x{i}_0")

    for i in range(S - 2, -1, -1):  # (1): the strictly proper stages, innermost first
        output(i, i + 1)
        put(4, f"if not abs(x{i}_0) < limit:")
        put(5, "bad = True")
        fresh.add(i)
    put(4, "if bad:")
    put(5, "code = 1")
    put(4, "if code == 0:")  # the collapsed law (33), (34)
    put(5, f"u = ff[t] + x{S}_1")
    for cf, r, lag in _law_terms(key):
        if r < 0:
            put(5, f"u += {cf} * ({x(S, lag, fresh)} - {x(S, lag + 1, fresh)})")
        else:
            put(5, f"u += {cf} * {x(r, lag, fresh)}")
    put(5, "if not math.isfinite(u):")
    put(6, "code = 2")
    put(4, "if code != 0:")
    put(5, f"nxt[c, {S - 1}] = np.nan")
    put(5, f"nxt[c, {S}] = np.nan")
    put(5, "stop = t")
    put(5, "break")
    put(4, f"x{S}_0 = u")
    put(4, f"nxt[c, {S}] = u")
    fresh.add(S)
    i = S - 1  # (2): the innermost stage responds to u(t)
    output(i, S)
    put(4, f"if not (abs(u) < limit and abs(x{i}_0) < limit):")
    put(5, "code = 1")
    put(5, "stop = t")
    put(5, "break")
    put(4, "if t > 0:")
    put(5, "dev = yr[t] - x0_0")
    put(5, "acc += abs(dev)")
    put(5, "acc2 += dev * dev")
    dr.drain(put)
    put(3, "slot = slots[k]")
    put(3, "if slot >= 0:")
    put(4, f"for r in range({S + 1}):")
    put(5, "for t in range(T + 1):")
    put(6, "y_out[e, r, slot, t] = nxt[P + t, r] if t <= stop else np.nan")
    dr.keep(put, 4, "dcur", "slot")
    put(3, "if code != 0:")
    put(4, "status[e, 0] = code")
    put(4, "status[e, 1] = k")
    put(4, "status[e, 2] = stop")
    dr.rest(put)
    put(4, "break")
    put(3, "sae[e, k] = acc")
    put(3, "ssq[e, k] = acc2")
    dr.swap(put)
    put(3, "if qrec.shape[0] > 0:")
    _filter_lines(put, 4, "nxt[{c}, {v}]", "mem[{c}, {v}]", range(R))
    put(3, "elif qmat.shape[0] == 0:")  # the batch is the memory: swap, not copy
    put(4, "mem, nxt = nxt, mem")
    put(3, "else:")
    put(4, f"for r in range({S + 1}):")
    put(5, "for t in range(T + 1):")
    put(6, "f = 0.0")
    put(6, "for s in range(qlo[t], qhi[t]):")
    put(7, "f += qmat[t, s] * nxt[P + s, r]")
    put(6, "mem[P + t, r] = f")
    put(2, "for c in range(P + T + 1):")  # the memory the next call starts from
    for r in range(S + 1):
        put(3, f"memory[e, {r}, c] = mem[c, {r}]")
    dr.member_end(put)
    return "\n".join(L) + "\n"


class _Draws:
    """The lines of a scalar kernel that draws its disturbances (none for ``draws=()``).

    A drawn run (``engine.DisturbanceDraw``, one member) hands the kernel, instead of
    the disturbances, per stage ``dscale`` (S,), ``dbase`` (S, T+1) and the state of its
    stream ``dstate`` (E, S, 4) (``engine._pcg``), and ``d_out`` (E, S, kept, T+1) for
    the kept batches' disturbances; ``d`` is empty ``(1, S, K', 0)`` and gives ``K'``.
    Stage ``i`` of kind ``draws[i]``: ``BASE`` is ``dbase[i]`` alone, ``UNIFORM`` and
    ``NORMAL`` are drawn, sample after sample of every batch in order (its stream's
    numbers, ``_pcg.draw``), one batch ahead: the samples of batch ``k + 1`` are drawn
    in the sample loop of batch ``k`` (into ``dnxt``; independent of the recursion, so
    they run beside it), the rest of them after a stop, and the batches after a stop
    (kept ones into ``d_out``) before the kernel leaves the member: the stream ends
    where the whole draw of the call's batches ends, whatever the run did. Members
    whose status is already set draw nothing.
    """

    def __init__(self, draws: tuple):
        from .engine import _pcg

        self.kinds = tuple(int(k) for k in draws)
        self.noisy = [i for i, k in enumerate(self.kinds) if k != _pcg.BASE]

    def setup(self, put: Any) -> None:
        """The two rows ``(S, T+1)`` of batch ``k`` and ``k + 1``."""
        if self.kinds:
            put(1, f"dcur = np.empty(({len(self.kinds)}, T + 1))")
            put(1, f"dnxt = np.empty(({len(self.kinds)}, T + 1))")
            put(1, "nb = d.shape[2]")

    def _state(self, i: int) -> str:
        return f"h{i}, l{i}, ch{i}, cl{i}"

    def _row(self, put: Any, depth: int, i: int, into: str, t0: str) -> None:
        kind = self.kinds[i]
        args = f"{into}[{i}], {t0}, {kind}, ds{i}, dbase[{i}], {self._state(i)}"
        put(depth, f"h{i}, l{i} = _row({args})")

    def member(self, put: Any) -> None:
        """Per member: its streams' states into locals, and batch ``k0`` drawn."""
        for i in self.noisy:
            put(2, f"{self._state(i)} = dstate[e, {i}, 0], dstate[e, {i}, 1], "
                   f"dstate[e, {i}, 2], dstate[e, {i}, 3]")  # fmt: skip
            put(2, f"ds{i} = dscale[{i}]")
            self._row(put, 2, i, "dcur", "0")  # batch k0: the one batch not drawn ahead

    def batch(self, put: Any) -> None:
        if self.kinds:
            put(3, "more = kk + 1 < nb")

    def sample(self, put: Any) -> None:
        """Per sample ``t`` of batch ``k``: sample ``t`` of batch ``k + 1`` drawn."""
        if self.noisy:
            put(4, "if more:")  # batch k + 1's sample t
            for i in self.noisy:
                args = f"{self.kinds[i]}, ds{i}, dbase[{i}, t], {self._state(i)}"
                put(5, f"dv, h{i}, l{i} = _draw({args})")
                put(5, f"dnxt[{i}, t] = dv")

    def at(self, i: int) -> str:
        """Stage ``i``'s disturbance at sample ``t`` of batch ``k``."""
        if not self.kinds:
            return f"d[de, {i}, kk, t]"
        return f"dcur[{i}, t]" if i in self.noisy else f"dbase[{i}, t]"

    def drain(self, put: Any) -> None:
        """After the sample loop: the samples of batch ``k + 1`` a stop left undrawn."""
        if self.noisy:
            put(3, "if more:")  # what a stop left of batch k + 1
            for i in self.noisy:
                self._row(put, 4, i, "dnxt", "stop + 1")

    def keep(self, put: Any, depth: int, rows: str, slot: str) -> None:
        """A kept batch's disturbances (``rows``, or ``dbase``) into ``d_out``."""
        for i in range(len(self.kinds)):
            src = f"{rows}[{i}, t]" if i in self.noisy else f"dbase[{i}, t]"
            put(depth, "for t in range(T + 1):")
            put(depth + 1, f"d_out[e, {i}, {slot}, t] = {src}")

    def rest(self, put: Any) -> None:
        """A stop: the call's later batches drawn, the kept ones into ``d_out``."""
        if self.kinds:
            put(4, "for kr in range(kk + 1, nb):")
            put(5, "if kr > kk + 1:")
            for i in self.noisy:
                self._row(put, 6, i, "dnxt", "0")
            put(5, "if slots[k0 + kr] >= 0:")
            self.keep(put, 6, "dnxt", "slots[k0 + kr]")

    def swap(self, put: Any) -> None:
        if self.noisy:  # batch k + 1 is the next one's
            put(3, "dcur, dnxt = dnxt, dcur")

    def member_end(self, put: Any) -> None:
        """The streams' states back into ``dstate``."""
        for i in self.noisy:
            put(2, f"dstate[e, {i}, 0] = h{i}")
            put(2, f"dstate[e, {i}, 1] = l{i}")


#: Doubles in one vector (AVX2): the learning filter's rows are padded to a multiple.
VECTOR = 4


def _row_lanes(S: int) -> int:
    """Rows ``y_0..y_{S-1}, u`` padded to whole vectors of :data:`VECTOR` doubles."""
    return -(-(S + 1) // VECTOR) * VECTOR


def _filter_lines(put: Any, depth: int, src: str, dst: str, vector: range) -> None:
    """The learning filter in recursive form on one vector of signal rows (or lanes).

    The arithmetic of ``learning_filter._apply_recursion`` at ``depth``: ``src``/``dst``
    name sample ``{c}`` of element ``{v}`` of the batch run and of the memory, the
    elements (``vector``) of one SIMD vector: the scalar kernel's rows, ``[sample,
    row]``, or one row's lanes, ``[row, sample, lane]``, in the lane kernel. Every
    statement is written once per element, for LLVM's SLP vectorizer to pack. The
    first section's backward part also writes ``f(T) + h0 g`` (what the other parts
    add to) and turns the batch run into ``g = f - f(T)`` (what the other parts read).
    Each second-order recursion ``Z(i) = c1 Z(i-1) - c2 Z(i-2) + v(i)``, ``v(i) = b1
    g(i-1) + b2 g(i-2)`` (the backward part ``X`` and the forward part ``Y``, in the
    order they run) is advanced four samples at a time from ``Z(i-1), Z(i-2)``:
    ``Z(i+k) = h_{k+1} Z(i-1) - c2 h_k Z(i-2) + w_k``, ``h`` its impulse response
    (``h_0 = 1``, ``h_1 = c1``) and ``w_k = c1 w_{k-1} - c2 w_{k-2} + v(i+k)`` (zero
    state), so the chain from one block to the next is one multiply and two adds for
    four samples instead of a multiply and an add per sample. The first ``T mod 4``
    samples of each part are single steps (bit for bit the general kernel's); a block
    adds in another order (rounding only). Each element's numbers depend on nothing
    else, so the scalar and the lane kernel filter alike to the last bit.
    """

    def at(where: str, memory: str = src) -> str:
        return memory.replace("{c}", where)

    def each(depth: int, *lines: str) -> None:
        for text in lines:
            for v in vector:
                put(depth, text.format(v=v))

    def part(d: int, c: str, sign: str, first: bool = False) -> None:
        """``T`` samples of one part at depth ``d``, sample ``i`` at ``c``.

        ``sign``: its direction in time; ``first``: the first section's backward part.
        """
        ats = ["c", f"c {sign} qo1", f"c {sign} qo2", f"c {sign} qo3"]
        g = ["qg0_{v}", "qg1_{v}", "qg2_{v}", "qu1_{v}"]  # g at ats[k], once loaded

        def load(where: str, name: str) -> list[str]:  # g at sample ``where``
            if first:
                return [f"{name} = {at(where)} - fT_{{v}}", f"{at(where)} = {name}"]
            return [f"{name} = {at(where)}"]

        def add(k: int, z: str) -> str:  # Z(i + k) into the memory; g[k] is g there
            if first:
                return f"{at(ats[k], dst)} = (fT_{{v}} + qh0 * {g[k]}) + {z}"
            return f"{at(ats[k], dst)} += {z}"

        put(d, "for i in range(T % 4):")  # single steps
        put(d + 1, f"c = np.uint64({c})")  # unsigned: indexed without a wrap-around test
        each(d + 1, "qz_{v} = (b1 * qu1_{v} + b2 * qu2_{v} - c2 * qp2_{v}) + c1 * qp1_{v}")
        each(d + 1, "qu2_{v} = qu1_{v}", *load("c", "qu1_{v}"))
        ats[3] = "c"  # a single step: the sample just loaded into qu1
        single = add(3, "qz_{v}")
        ats[3] = f"c {sign} qo3"
        each(d + 1, single, "qp2_{v} = qp1_{v}", "qp1_{v} = qz_{v}")
        put(d, "for i in range(T % 4, T, 4):")  # blocks of four
        put(d + 1, f"c = np.uint64({c})")
        each(d + 1, "qv0_{v} = b1 * qu1_{v} + b2 * qu2_{v}", *load("c", "qg0_{v}"))
        for k in (1, 2, 3):
            new = f"qg{k}_{{v}}" if k < 3 else "qu1_{v}"
            older = "qu1_{v}" if k == 1 else f"qg{k - 2}_{{v}}"
            each(d + 1, f"qv{k}_{{v}} = b1 * qg{k - 1}_{{v}} + b2 * {older}")
            each(d + 1, *load(ats[k], new))
        each(d + 1, "qu2_{v} = qg2_{v}", "qw1_{v} = qv1_{v} + c1 * qv0_{v}")
        each(d + 1, "qw2_{v} = (qv2_{v} - c2 * qv0_{v}) + c1 * qw1_{v}")
        each(d + 1, "qw3_{v} = (qv3_{v} - c2 * qw1_{v}) + c1 * qw2_{v}")
        each(d + 1, "qz0_{v} = (qv0_{v} - c2 * qp2_{v}) + c1 * qp1_{v}")
        for k in (1, 2, 3):
            each(d + 1, f"qz{k}_{{v}} = (qw{k}_{{v}} + qe{k} * qp2_{{v}}) + qh{k + 1} * qp1_{{v}}")
        for k in range(4):
            each(d + 1, add(k, f"qz{k}_{{v}}"))
        each(d + 1, "qp1_{v} = qz3_{v}", "qp2_{v} = qz2_{v}")

    d = depth
    each(d, f"fT_{{v}} = {at('P + T')}", f"{at('P + T', dst)} = fT_{{v}}")  # g(T) = X(T) = 0
    each(d, f"{at('P + T')} = 0.0")  # g(T); the first part makes the rest g
    put(d, "qo1, qo2, qo3 = np.uint64(1), np.uint64(2), np.uint64(3)")
    put(d, "for j in range(qrec.shape[0]):")
    put(d + 1, "c1, c2, b1, b2 = qrec[j, 0], qrec[j, 1], qrec[j, 2], qrec[j, 3]")
    put(d + 1, "qh2 = c1 * c1 - c2")
    put(d + 1, "qh3 = c1 * qh2 - c2 * c1")
    put(d + 1, "qh4 = c1 * qh3 - c2 * qh2")
    put(d + 1, "qe1, qe2, qe3 = -c2 * c1, -c2 * qh2, -c2 * qh3")
    each(d + 1, "qp1_{v} = 0.0", "qp2_{v} = 0.0", "qu1_{v} = 0.0", "qu2_{v} = 0.0")
    put(d + 1, "if j == 0:")  # X(T-1) .. X(0) backwards
    part(d + 2, "P + T - 1 - i", "-", first=True)
    put(d + 1, "else:")
    part(d + 2, "P + T - 1 - i", "-")
    # X(-1) = Y(0); the forward part starts from Y(-1) = X(0) and g(-1) = g(0)
    each(d + 1, "qz_{v} = (b1 * qu1_{v} + b2 * qu2_{v} - c2 * qp2_{v}) + c1 * qp1_{v}")
    each(d + 1, f"{at('P', dst)} += qz_{{v}}", "qp2_{v} = qp1_{v}", "qp1_{v} = qz_{v}")
    each(d + 1, "qu2_{v} = qu1_{v}")
    part(d + 1, "P + 1 + i", "+")  # Y(1) .. Y(T) forwards


def _directory() -> Path:
    env = os.environ.get("CASCADE_ILC_KERNELS")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cascade_ilc" / "kernels"


def _path(key: tuple) -> Path:
    """``key`` is a structure, with the number of lanes (0: one member at a time) last."""
    digest = hashlib.sha1(repr(key).encode()).hexdigest()[:20]
    return _directory() / f"cascade_ilc_kernel_{digest}.py"


def cached(key: tuple) -> bool:
    """Whether the kernel of ``key`` (see :func:`load`) is loaded, or was written before."""
    return key in _LOADED or (key not in _FAILED and _path(key).is_file())


def load(key: tuple, signature: Any) -> Any:
    """The compiled kernel of ``key`` (generated, written and compiled once), or ``None``.

    ``key`` is ``(*structure, lanes)``: :func:`source` when ``lanes`` is 0, else
    :func:`lane_source` with that many lanes; or ``(*structure, 0, draws)``: the scalar
    kernel that draws its disturbances (``source(structure, draws)``).

    ``signature()`` gives the general kernel's numba signature: the specialized one takes
    the same arguments (and those of :class:`_Draws` when it draws), and is compiled for
    them here (or loaded from numba's disk cache).
    """
    if key in _LOADED:
        return _LOADED[key]
    shape, lanes, draws = tuple(key[:6]), key[6], (key[7] if len(key) > 7 else ())
    if key in _FAILED or size(shape) > MAX_TERMS:
        return None
    try:
        import numba

        path = _path(key)
        text = lane_source(shape, lanes) if lanes else source(shape, draws)
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, path)
        name = path.stem
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        from numba.core import config

        slp = config.SLP_VECTORIZE
        # numba leaves LLVM's SLP vectorizer off by default; it is what packs the
        # lanes' (and the learning filter's rows') identical statements into vector
        # instructions (read at compile time)
        config.SLP_VECTORIZE = 1
        sig = signature()  # the argument types
        if draws:
            from numba import types

            f8, u8 = types.float64, types.uint64
            sig = (*sig, f8[::1], f8[:, ::1], u8[:, :, ::1], f8[:, :, :, ::1])
        try:
            kernel = numba.njit(sig, cache=True, nogil=True)(module.kernel)
        finally:
            config.SLP_VECTORIZE = slp
    except Exception:  # whatever fails, the general kernel runs instead
        _FAILED.add(key)
        return None
    _LOADED[key] = kernel
    return kernel


#: Members run side by side in one lane kernel (one AVX2 vector of doubles).
LANES = 4


def lane_source(key: tuple, W: int = LANES) -> str:
    """Python source of the ensemble kernel for ``key``: ``W`` members in SIMD lanes.

    Every sample of every member is the arithmetic of :func:`source`, in the same order
    (so the same numbers, the learning filter's included: :func:`_filter_lines`), but the
    ``W`` members of a block are written out side by
    side, lane by lane, in one straight line without a branch per lane: LLVM's SLP
    vectorizer packs the ``W`` copies of every statement into vector instructions, so
    one sample of ``W`` members costs about one pass of one member. Signals and inputs
    are laid out ``[signal, sample, lane]`` (the lanes contiguous). The sample loop has
    no per-lane branch and no early exit: each lane sums its signals' absolute values
    over the batch, and only a lane whose sum is not below the limit is searched, after
    the batch, for the sample where :func:`source` stops (what it computed after that is
    not used; lanes never mix). A stopped member's lane (and a lane past ``E``) runs on
    zeros in the batches after, which stay zero.
    """
    L: list[str] = []

    def put(depth: int, text: str) -> None:
        L.append("    " * depth + text)

    def each(depth: int, text: str) -> None:
        for ln in range(W):
            put(depth, text.format(l=ln))

    put(0, f"# generated by cascade_ilc._kernels (lanes: {W}) for {key!r}: do not edit")
    _prologue(put)
    _lane_setup_lines(put, each, key, W)
    put(2, "for kk in range(d.shape[2]):")
    put(3, "k = k0 + kk")
    _lane_batch_lines(put, each, key, W)
    _lane_sample_lines(put, each, key, W)
    _lane_end_lines(put, each, key, W)
    return "\n".join(L) + "\n"


def _lane_setup_lines(put: Any, each: Any, key: tuple, W: int) -> None:
    """Work arrays, and per block of ``W`` members their memory and plant coefficients."""
    _, S, n, m, _, _ = key
    put(1, "Z = P + T + 1")
    put(1, f"cur = np.zeros(({S + 1}, Z, {W}))")
    put(1, f"mem = np.zeros(({S + 1}, Z, {W}))")
    put(1, f"ff = np.zeros((T + 1, {W}))")
    put(1, f"err = np.zeros((T + 1 + N, {W}))")
    put(1, f"dl = np.zeros(({S}, T + 1, {W}))")
    put(1, f"aa = np.zeros(({S}, {max(n) + 1}, {W}))")
    put(1, f"bb = np.zeros(({S}, {max(m) + 1}, {W}))")
    put(1, f"tmp = np.zeros({W})")
    put(1, f"acc = np.zeros({W})")
    put(1, f"acc2 = np.zeros({W})")
    put(1, f"chk = np.zeros({W})")
    put(1, f"code = np.zeros({W}, dtype=np.int64)")
    put(1, f"stop = np.zeros({W}, dtype=np.int64)")
    put(1, f"run = np.zeros({W}, dtype=np.bool_)")
    _coefficient_lines(put, key)
    put(1, f"for e0 in range(0, E, {W}):")
    put(2, "alive = 0")
    put(2, f"for l in range({W}):")
    put(3, "e = min(e0 + l, E - 1)")
    put(3, "run[l] = e0 + l < E and status[e, 0] == 0")
    put(3, "alive += run[l]")
    put(3, "pe = e if A.shape[0] > 1 else 0")
    _plant_lines(put, key, 3, "{c}{c}[{i}, {j}, l]")
    put(3, f"for r in range({S + 1}):")
    put(4, "for c in range(Z):")
    put(5, "mem[r, c, l] = memory[e, r, c] if run[l] else 0.0")
    put(2, "if alive == 0:")
    put(3, "continue")
    for i in range(S):
        for j in range(1, n[i] + 1):
            each(2, f"a{i}_{j}_{{l}} = aa[{i}, {j}, {{l}}]")
        for j in range(m[i] + 1):
            each(2, f"b{i}_{j}_{{l}} = bb[{i}, {j}, {{l}}]")


def _lane_batch_lines(put: Any, each: Any, key: tuple, W: int) -> None:
    """What reads only batch ``k - 1`` (``ff``), and the batch's disturbances, per lane.

    A lane that does not run gets zeros (so its signals stay zero).
    """
    S = key[1]
    put(3, f"for l in range({W}):")
    put(4, "de = min(e0 + l, E - 1) if d.shape[0] > 1 else 0")
    put(4, f"for i in range({S}):")
    put(5, "for t in range(T + 1):")
    put(6, "dl[i, t, l] = d[de, i, kk, t] if run[l] else 0.0")
    each(3, "on_{l} = run[{l}]")
    put(3, "for j in range(T + 1 + N):")
    put(4, "jj = P + min(j, T)")
    put(4, "yj = yr_ext[j]")
    each(4, "err[j, {l}] = yj - mem[0, jj, {l}]")
    put(3, "for t in range(T + 1):")
    put(4, "c = P + t")
    each(4, f"f_{{l}} = mem[{S}, c, {{l}}] - mem[{S}, c - 1, {{l}}]")
    put(4, "for j in range(N):")
    put(5, "lj = law_e[j]")
    each(5, "f_{l} += lj * err[t + 1 + j, {l}]")
    terms: list[str] = []
    _batch_terms_lines(lambda depth, text: terms.append(text), key, 0, ", {l}")
    for text in terms:  # "f -= ..." of the scalar kernel, lane by lane
        each(4, "f_{l}" + text[1:])
    each(4, "ff[t, {l}] = f_{l} if on_{l} else 0.0")


def _lane_sample_lines(put: Any, each: Any, key: tuple, W: int) -> None:
    """The sample recursion of every lane: (1), the law (33)-(34), (2), the sums (50)."""
    S = key[1]
    need = _needs(key)
    state = [f"x{r}_{lag}_{{l}}" for r in range(S + 1) for lag in range(need[r] + 1)]
    for name in state:
        each(3, f"{name} = 0.0")
    each(3, "acc_{l} = 0.0")
    each(3, "acc2_{l} = 0.0")
    each(3, "chk_{l} = 0.0")
    each(3, "code[{l}] = 0")
    each(3, "stop[{l}] = T")
    put(3, "for t in range(T + 1):")
    put(4, "c = P + t")
    for r in range(S + 1):
        for lag in range(need[r], 0, -1):
            each(4, f"x{r}_{lag}_{{l}} = x{r}_{lag - 1}_{{l}}")
    fresh: set[int] = set()

    def x(r: int, lag: int) -> str:
        return "0.0" if lag == 0 and r not in fresh else f"x{r}_{lag}_{{l}}"

    def output(i: int, src: int) -> None:
        each(4, f"x{i}_0_{{l}} = dl[{i}, t, {{l}}]")
        for op, cf, r, lag in _stage_terms(key, i, src, fresh):
            each(4, f"x{i}_0_{{l}} {op}= {cf}_{{l}} * {x(r, lag)}")
        each(4, f"cur[{i}, c, {{l}}] = x{i}_0_{{l}}")
        fresh.add(i)

    for i in range(S - 2, -1, -1):  # (1): the strictly proper stages, innermost first
        output(i, i + 1)
    each(4, f"x{S}_0_{{l}} = ff[t, {{l}}] + x{S}_1_{{l}}")  # the collapsed law (33), (34)
    for cf, r, lag in _law_terms(key):
        if r < 0:
            each(4, f"x{S}_0_{{l}} += {cf} * ({x(S, lag)} - {x(S, lag + 1)})")
        else:
            each(4, f"x{S}_0_{{l}} += {cf} * {x(r, lag)}")
    each(4, f"cur[{S}, c, {{l}}] = x{S}_0_{{l}}")
    fresh.add(S)
    output(S - 1, S)  # (2): the innermost stage responds to u(t)
    put(4, "yt = yr[t]")
    put(4, "wt = 0.0 if t == 0 else 1.0")  # (50) sums t = 1..T; 1.0 * x is x exactly
    each(4, "dev_{l} = yt - x0_0_{l}")
    each(4, "acc_{l} += wt * abs(dev_{l})")
    each(4, "acc2_{l} += (wt * dev_{l}) * dev_{l}")  # 0.0, not 0.0 * inf, at t = 0
    checked = " + ".join(f"abs(x{r}_0_{{l}})" for r in range(S + 1))
    each(4, f"chk_{{l}} += {checked}")
    each(3, "chk[{l}] = chk_{l}")
    _lane_stop_lines(put, key, W)


def _lane_stop_lines(put: Any, key: tuple, W: int) -> None:
    """Which lanes stopped in the batch, where and why: the tests of :func:`source`.

    ``chk`` sums every signal's absolute value over the batch: it is below the limit
    only when every term was. Only a lane whose sum is not is searched for the first
    sample that :func:`source` stops at: code 1 (a stage outside the limits; when an
    outer stage was, the innermost row and ``u`` are NaN, as :func:`source` never
    computes them), 2 (``u`` not finite). What the lane computed after it is not used.
    """
    S = key[1]
    put(3, f"for l in range({W}):")
    put(4, "if chk[l] < limit or not run[l]:")
    put(5, "continue")
    put(4, "for t in range(T + 1):")
    put(5, "c = P + t")
    put(5, "fl = 0")
    put(5, f"for i in range({S - 1}):")
    put(6, "if not abs(cur[i, c, l]) < limit:")
    put(7, "fl = 1")
    put(5, f"u = cur[{S}, c, l]")
    put(5, "if fl == 0 and not math.isfinite(u):")
    put(6, "fl = 2")
    put(5, "if fl != 0:")
    put(6, f"cur[{S - 1}, c, l] = np.nan")
    put(6, f"cur[{S}, c, l] = np.nan")
    put(5, f"elif not (abs(u) < limit and abs(cur[{S - 1}, c, l]) < limit):")
    put(6, "fl = 1")
    put(5, "if fl != 0:")
    put(6, "code[l] = fl")
    put(6, "stop[l] = t")
    put(6, "break")


def _lane_end_lines(put: Any, each: Any, key: tuple, W: int) -> None:
    """A batch's end per lane: the kept signals, the status, the sums, the next memory."""
    S = key[1]
    each(3, "acc[{l}] = acc_{l}")
    each(3, "acc2[{l}] = acc2_{l}")
    put(3, "slot = slots[k]")
    put(3, f"for l in range({W}):")
    put(4, "if not run[l]:")
    put(5, "continue")
    put(4, "e = e0 + l")
    put(4, "if slot >= 0:")
    put(5, f"for r in range({S + 1}):")
    put(6, "for t in range(T + 1):")
    put(7, "y_out[e, r, slot, t] = cur[r, P + t, l] if t <= stop[l] else np.nan")
    put(4, "if code[l] != 0:")
    put(5, "status[e, 0] = code[l]")
    put(5, "status[e, 1] = k")
    put(5, "status[e, 2] = stop[l]")
    put(5, "run[l] = False")
    put(5, "alive -= 1")
    put(3, f"for l in range({W}):")
    put(4, "if run[l]:")
    put(5, "sae[e0 + l, k] = acc[l]")
    put(5, "ssq[e0 + l, k] = acc2[l]")
    put(3, "if qrec.shape[0] > 0:")  # row by row, the lanes one vector
    put(4, f"for r in range({S + 1}):")
    _filter_lines(put, 5, "cur[r, {c}, {v}]", "mem[r, {c}, {v}]", range(W))
    put(3, "elif qmat.shape[0] == 0:")
    put(4, f"for r in range({S + 1}):")
    put(5, "for c in range(P, Z):")
    put(6, f"for l in range({W}):")
    put(7, "mem[r, c, l] = cur[r, c, l]")
    put(3, "else:")
    put(4, f"for r in range({S + 1}):")
    put(5, "for t in range(T + 1):")
    put(6, f"for l in range({W}):")
    put(7, "tmp[l] = 0.0")
    put(6, "for s in range(qlo[t], qhi[t]):")
    put(7, "qs = qmat[t, s]")
    put(7, f"for l in range({W}):")
    put(8, "tmp[l] += qs * cur[r, P + s, l]")
    put(6, f"for l in range({W}):")
    put(7, "mem[r, P + t, l] = tmp[l]")
    put(3, "if alive == 0:")
    put(4, "break")
    put(2, f"for l in range({W}):")
    put(3, "if e0 + l < E and status[e0 + l, 0] == 0:")
    put(4, f"for r in range({S + 1}):")
    put(5, "for c in range(Z):")
    put(6, "memory[e0 + l, r, c] = mem[r, c, l]")
