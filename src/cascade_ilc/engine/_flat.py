"""CARMA plants as flat arrays, laid out for the compiled kernel.

The law's arrays are the controller's :class:`~cascade_ilc.law.StepLaw` (one law object
for the step-by-step controllers and the engine); a single cascade's are kept on the
cascade, for as long as it lives.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..models import Cascade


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
    # kept on the (immutable) cascade itself: it lives and dies with it, and is found
    # without hashing the coefficients
    plants = cascades[0].__dict__.get("_flat")
    if plants is None:
        plants = _new_plants(cascades)
        object.__setattr__(cascades[0], "_flat", plants)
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
