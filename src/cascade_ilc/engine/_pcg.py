"""NumPy's PCG64 draws, compiled: the numbers of ``Generator(PCG64)``, to the bit.

:func:`fill` writes the noise of drawn disturbances (:class:`DisturbanceDraw`) the way
``_Reader.draw_into`` does with ``rng.random(out=...)`` or
``rng.standard_normal(out=...)`` and its arithmetic in place, in one compiled pass with
the generator in registers (no call per number, no second pass over the block). The
generator is NumPy's ``PCG64``: a 128-bit linear congruential state ``s <- a s + c``
(``a`` the PCG default multiplier, ``c`` the stream's increment) and the XSL-RR output
``rotr64(hi(s) ^ lo(s), s >> 122)`` of the state after each step; ``random()`` is
``(x >> 11) 2**-53`` of one output ``x``, ``standard_normal()`` NumPy's ziggurat
(``random_standard_normal`` of its distributions library, whose tables numba ships for
its own ``np.random.Generator`` support). The state is read from the generator's public
``bit_generator.state`` (:func:`state_of`) and advanced in a ``uint64`` array that later
draws of the same stream continue from; :func:`put_state` writes such a state back into a
generator (the engine does not: the generators of compiled-drawn stages are not read again).

This module imports numba: it is imported only by the compiled engine. The kernels
that draw their disturbances (:mod:`cascade_ilc._kernels`) compile :func:`draw` and
:func:`row` into their machine code, which numba's disk cache does not tie to this file:
a change here must bump ``_kernels.VERSION``.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic
from numba.np.random._constants import (
    fi_double,
    ki_double,
    wi_double,
    ziggurat_nor_inv_r,
    ziggurat_nor_r,
)

#: Kinds of a stage's rows: left to ``_Reader.block`` (a values table, or noise that may
#: overflow), ``random()`` or ``standard_normal()`` noise on the repeatable part, or the
#: repeatable part alone (no noise: nothing drawn). :func:`fill` draws UNIFORM and NORMAL.
SKIP, UNIFORM, NORMAL, BASE = 0, 1, 2, 3

_MASK, _MASK128 = (1 << 64) - 1, (1 << 128) - 1
_MULT = 0x2360ED051FC65DA44385DF649FCCF645  # PCG_DEFAULT_MULTIPLIER_128
_MH, _ML = np.uint64(_MULT >> 64), np.uint64(_MULT & _MASK)
_U0, _U1, _U8, _U11 = np.uint64(0), np.uint64(1), np.uint64(8), np.uint64(11)
_U58, _U63, _U64, _UFF = np.uint64(58), np.uint64(63), np.uint64(64), np.uint64(0xFF)
_MANTISSA = np.uint64(0x000FFFFFFFFFFFFF)


def state_of(rng: np.random.Generator) -> np.ndarray:
    """``(state >> 64, state mod 2**64, inc >> 64, inc mod 2**64)`` of a PCG64 generator."""
    pcg = rng.bit_generator.state["state"]
    s, c = pcg["state"], pcg["inc"]
    return np.array([s >> 64, s & _MASK, c >> 64, c & _MASK], dtype=np.uint64)


def put_state(rng: np.random.Generator, words: np.ndarray) -> None:
    """Set the 128-bit state of ``rng``'s PCG64 to that of ``words`` (see :func:`state_of`)."""
    state = rng.bit_generator.state
    hi, lo = (int(w) for w in words[:2])
    state["state"]["state"] = (hi << 64) | lo
    rng.bit_generator.state = state


# numpy.random.SeedSequence's constants (numpy/random/bit_generator.pyx)
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R, _M32 = 0xCA01F9DD, 0x4973F715, 0xFFFFFFFF


def seeded(seeds: list[int], stages: int) -> np.ndarray:
    """The states (:func:`state_of`) of ``PCG64(SeedSequence(seed, spawn_key=(i,)))``.

    For every seed and stream ``i < stages`` at once, ``(len(seeds), stages, 4)``: what
    ``DisturbanceDraw._streams`` makes one generator at a time (SeedSequence's
    ``mix_entropy`` and ``generate_state(4, uint64)``, then PCG64's seeding), in uint32
    arrays (their products wrap as SeedSequence's do). Seeds below ``2**128`` (four
    words of entropy); ``None`` for a larger one.
    """
    if not seeds or max(seeds) >= 1 << 128:
        return None
    words = [np.array([(s >> (32 * w)) & _M32 for s in seeds], dtype=np.uint32) for w in range(4)]
    hc = [_INIT_A]

    def hashmix(value: np.ndarray) -> np.ndarray:
        value = value ^ np.uint32(hc[0])
        hc[0] = (hc[0] * _MULT_A) & _M32
        value = value * np.uint32(hc[0])
        return value ^ (value >> np.uint32(16))

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.uint32(_MIX_L) * x - np.uint32(_MIX_R) * y
        return r ^ (r >> np.uint32(16))

    E = len(seeds)
    out = np.empty((E, stages, 4), dtype=np.uint64)
    for i in range(stages):  # entropy: the seed's four words, then the spawn key i
        hc[0] = _INIT_A
        pool = [hashmix(w) for w in words]
        for src in range(4):
            for dst in range(4):
                if src != dst:
                    pool[dst] = mix(pool[dst], hashmix(pool[src]))
        key = np.full(E, i, dtype=np.uint32)
        for dst in range(4):
            pool[dst] = mix(pool[dst], hashmix(key))
        h, state = _INIT_B, []
        for w in range(8):  # generate_state: 8 uint32, little-endian pairs
            h_new = (h * _MULT_B) & _M32
            v = (pool[w % 4] ^ np.uint32(h)) * np.uint32(h_new)
            state.append((v ^ (v >> np.uint32(16))).astype(np.uint64))
            h = h_new
        u64 = [(state[2 * j] | (state[2 * j + 1] << np.uint64(32))).tolist() for j in range(4)]
        rows = []
        for sh, sl, ih, il in zip(*u64, strict=True):  # pcg_setseq_128_srandom_r
            inc = (((ih << 64) | il) << 1 | 1) & _MASK128
            st = ((inc + ((sh << 64) | sl)) * _MULT + inc) & _MASK128
            rows.append((st >> 64, st & _MASK, inc >> 64, inc & _MASK))
        out[:, i] = rows
    return out


@intrinsic
def _mulhi(typingctx: Any, a: Any, b: Any) -> Any:
    """The high 64 bits of the 128-bit product of two uint64 (one ``mul`` instruction)."""
    sig = types.uint64(types.uint64, types.uint64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        wide = ir.IntType(128)
        prod = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(prod, ir.Constant(wide, 64)), ir.IntType(64))

    return sig, codegen


@numba.njit(inline="always")
def _step(hi, lo, ch, cl):
    """``a s + c`` mod 2**128 of the state ``s = (hi, lo)``, ``c = (ch, cl)``."""
    up = _mulhi(lo, _ML) + lo * _MH + hi * _ML
    lo = lo * _ML + cl
    return up + ch + (_U1 if lo < cl else _U0), lo


@numba.njit(inline="always")
def _output(hi, lo):
    """PCG's XSL-RR output of the state ``(hi, lo)``: ``next_uint64``."""
    v = hi ^ lo
    rot = hi >> _U58
    return (v >> rot) | (v << ((_U64 - rot) & _U63))


@numba.njit(inline="always")
def _double(hi, lo, ch, cl):
    """One ``random()``: ``(next_uint64 >> 11) 2**-53``, with the state after it."""
    hi, lo = _step(hi, lo, ch, cl)
    return np.float64(_output(hi, lo) >> _U11) * (1.0 / 9007199254740992.0), hi, lo


@numba.njit
def _normal(hi, lo, ch, cl):
    """One ``standard_normal()``: NumPy's ziggurat, the same draws in the same order."""
    while True:
        hi, lo = _step(hi, lo, ch, cl)
        r = _output(hi, lo)
        idx = np.intp(r & _UFF)
        r >>= _U8
        rabs = (r >> _U1) & _MANTISSA
        x = np.float64(rabs) * wi_double[idx]
        if r & _U1:
            x = -x
        if rabs < ki_double[idx]:
            return x, hi, lo  # 99.3% of the draws
        if idx == 0:
            while True:
                r1, hi, lo = _double(hi, lo, ch, cl)
                r2, hi, lo = _double(hi, lo, ch, cl)
                xx = -ziggurat_nor_inv_r * math.log1p(-r1)
                yy = -math.log1p(-r2)
                if yy + yy > xx * xx:
                    x = ziggurat_nor_r + xx
                    return (-x if (rabs >> _U8) & _U1 else x), hi, lo
        else:
            r1, hi, lo = _double(hi, lo, ch, cl)
            if (fi_double[idx - 1] - fi_double[idx]) * r1 + fi_double[idx] < math.exp(-0.5 * x * x):
                return x, hi, lo


@numba.njit(inline="always")
def draw(kind, scale, base, hi, lo, ch, cl):
    """One sample of a UNIFORM or NORMAL stage (``base`` its repeatable part at ``t``)."""
    if kind == UNIFORM:
        r, hi, lo = _double(hi, lo, ch, cl)
        return scale * (r - 0.5) + base, hi, lo
    n, hi, lo = _normal(hi, lo, ch, cl)
    return scale * n + base, hi, lo


@numba.njit
def row(out, t0, kind, scale, base, hi, lo, ch, cl):
    """Samples ``t0..`` of a batch's row of one stage drawn into ``out``; the new state."""
    for t in range(t0, out.shape[0]):
        out[t], hi, lo = draw(kind, scale, base[t], hi, lo, ch, cl)
    return hi, lo


def _fill(out, states, kinds, scales, bases):
    """Rows ``out[j, i]`` (``(batches, T+1)``) of every UNIFORM or NORMAL stage ``i``.

    ``states[j, i]`` (uint64 ``(hi, lo, inc hi, inc lo)``) is advanced past the draws.
    Uniform: ``scales[i] (r - 0.5) + bases[i, t]``; normal: ``scales[i] n +
    bases[i, t]``, each operation rounded on its own (``_Reader.draw_into``).
    """
    for j in range(out.shape[0]):
        for i in range(out.shape[1]):
            kind = kinds[i]
            if kind != UNIFORM and kind != NORMAL:
                continue
            st = states[j, i]
            hi, lo, ch, cl = st[0], st[1], st[2], st[3]
            scale = scales[i]
            for k in range(out.shape[2]):
                hi, lo = row(out[j, i, k], 0, kind, scale, bases[i], hi, lo, ch, cl)
            st[0], st[1] = hi, lo


try:
    fill = numba.njit(cache=True, nogil=True)(_fill)
except RuntimeError:  # no writable cache directory: compile in every process
    fill = numba.njit(nogil=True)(_fill)
