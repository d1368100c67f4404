"""CARMA plants as flat arrays, laid out for the compiled kernel.

The law's arrays are the controller's :class:`~cascade_ilc.law.StepLaw` (one law object
for the step-by-step controllers and the engine).
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..models import Cascade

#: What depends only on the plant, kept between calls for as long as the plant lives
#: (what depends only on the design is the controller's :class:`~cascade_ilc.law.StepLaw`).
_PLANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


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
    plants = _PLANTS.get(cascades[0])  # one look-up: a cascade's hash reads its coefficients
    if plants is None:
        plants = _PLANTS[cascades[0]] = _new_plants(cascades)
    return plants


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
