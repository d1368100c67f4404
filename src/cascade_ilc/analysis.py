"""Will it converge? The closed loop as a 2D system, within a batch and across batches.

Once designed, both solutions are linear laws over known regressors
(:class:`~cascade_ilc.law.CollapsedLaw`). Against a linear true plant (a
:class:`~cascade_ilc.models.Cascade` of any orders, which may differ from the model),
one batch of the closed loop is then an affine map of the previous batch's signals::

    X_k = Φ X_{k-1} + c_k,    X = [y_0(0..T), ..., y_{S-1}(0..T), u(0..T)]

(the controller's whole memory: :class:`~cascade_ilc.controllers.BatchRecord`). In
lifted form, with lower-triangular Toeplitz matrices ``P_i`` (the true plant from ``u`` to
``y_i``), ``Y_i`` and ``U`` (the law's feedback on ``Δk y_i`` and on past moves), ``D_t``
(``1 - q^-1``) and the banded matrix ``E`` that reads the previous error over the horizon
(held beyond ``T``), the law (33)/(34) reads::

    Λ u_k = (I - U) D_t ũ_{k-1} - sum_i Y_i ỹ_{i,k-1} + E (y_r - ỹ_{0,k-1}) + sum_i Y_i y^d_i
    Λ = (I - U) D_t - sum_i Y_i P_i                    (the within-batch loop, LTI in t)

where ``ỹ``, ``ũ`` are the stored signals after the learning filter ``Q`` (identity
without one) and ``y^d`` the plant's response to this batch's disturbances. Hence
``Φ = Γ Ψ`` with ``Γ = [P_0; ...; P_{S-1}; I]`` (the plant) and ``Ψ`` (the law). Without a
filter the input map is ``Φ_u = Ψ Γ = I - Λ^-1 E P_0`` and the error obeys
``e_k = (I - P_0 Λ^-1 E) e_{k-1}`` for repeatable disturbances: the classic ILC form
with the learning operator ``Λ^-1 E``. docs/analysis.md has the derivation, the
meaning of every figure and how the verdict is decided.

- Time direction (:func:`time_direction`): the roots of the characteristic polynomial
  of ``Λ`` (times the plant's ``A``).
- Batch direction (:func:`analyze`): the spectrum and norms of ``Φ`` on the part of the
  state that reaches the measured error and that the law learns from, the modes that do
  not (reported apart), the exact transient ``max_k ||Φ^k||``, the predicted SAE of every
  batch and its limit, and the long-batch learning gain (:func:`learning_gain`).
- :func:`verdict`, :func:`robustness`, :func:`largest_perturbation`,
  :func:`choose_filter` and :func:`tuning_map` build on them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg

from ._arrays import frozen, one_blas_thread, to_float_array
from ._executor import check_executor, map_chunked
from .controllers import as_reference
from .design import BaselineDesign, CascadeDesign, Weights, design_baseline, design_cascade
from .exceptions import CascadeILCError, DesignError, ModelError, NumericalError, SimulationError
from .learning_filter import LearningFilter
from .long_run import LongRun, long_run
from .metrics import sae
from .models import Cascade, SubProcess
from .simulation import SignalSpec

__all__ = [
    "FILTER_PLACEMENTS",
    "VERDICTS",
    "Analysis",
    "BatchDirection",
    "FilterChoice",
    "LearningGain",
    "LiftedMap",
    "Robustness",
    "TimeDirection",
    "TuningMap",
    "Verdict",
    "analyze",
    "analyze_scenario",
    "choose_filter",
    "largest_perturbation",
    "learning_gain",
    "lifted_map",
    "robustness",
    "time_direction",
    "tuning_map",
    "uncertainty_set",
    "verdict",
]

#: The four verdicts, in the order they are decided.
VERDICTS = ("diverges in time", "marginal", "diverges across batches", "converges")

#: What the learning filter may act on: the whole stored record (the consistent
#: choice the controllers implement), only the stored input, only the stored outputs
#: (the error and the Δk y regressors), or only the error term of the law.
FILTER_PLACEMENTS = ("record", "input", "outputs", "error")

#: |pole| within this distance of 1 is on the unit circle (marginal in time).
TIME_TOL = 1e-9
#: Spectral radius within this distance of 1 (beyond its error estimate) is marginal.
BATCH_TOL = 1e-6
#: Singular values of the learning operator below this (relative) are unlearned directions.
UNLEARNED_TOL = 1e-10
#: With unlearned directions, the SAE limit is the error after 2**LIMIT_DOUBLINGS batches.
LIMIT_DOUBLINGS = 30
#: Norms beyond this are reported as infinite (the powers would overflow).
HUGE = 1e200
_EPS = np.finfo(float).eps


# --- the law and the plant as polynomials -----------------------------------------------


def _lag_poly(coefs: np.ndarray, lags: Sequence[int]) -> np.ndarray:
    """``sum_l coefs[l] q^-lags[l]`` as a polynomial by lag."""
    out = np.zeros(max([0, *lags]) + 1)
    for c, lag in zip(coefs, lags, strict=True):
        out[lag] += c
    return out


def _padd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(max(a.size, b.size))
    out[: a.size] += a
    out[: b.size] += b
    return out


@dataclass(frozen=True, eq=False)
class _LawTerms:
    """The first move of a design's law as polynomials (plant-independent)."""

    E0: np.ndarray  # weights on e(t+1..t+N)
    Y: tuple[tuple[int, np.ndarray], ...]  # (process stage, polynomial by lag) of Δk y_i
    U: np.ndarray  # polynomial by lag (lag 0 is 0) of ΔkΔt u
    stages: int  # S of the process
    filter: LearningFilter | None

    @property
    def N(self) -> int:
        return self.E0.size


def _law_terms(design: Any, observed: Sequence[int] | None, stages: int) -> _LawTerms:
    """Read the collapsed law: ``v0 = E0 e + sum Y_i Δk y_i + U ΔkΔt u`` (first rows)."""
    if not isinstance(design, CascadeDesign | BaselineDesign):
        raise DesignError(
            f"design must be a CascadeDesign or a BaselineDesign, got {type(design).__name__}"
        )
    law = design.law
    count = len(law.outputs)
    if observed is None:
        rows = tuple(range(count)) if isinstance(design, CascadeDesign) else (0,)
        if isinstance(design, CascadeDesign) and count != stages:
            raise DesignError(
                f"the design has {count} stages and the plant {stages}: give observed= (the "
                "process stage each design stage reads)"
            )
    else:
        try:
            rows = tuple(int(i) for i in observed)
        except (TypeError, ValueError):
            rows = ()
        ok = len(rows) == count and rows[0] == 0 and rows[-1] <= stages - 1
        if not ok or any(b <= a for a, b in itertools.pairwise(rows)):
            raise DesignError(
                f"observed must give the process stage of each of the law's {count} stages, "
                f"increasing from 0, got {observed!r}"
            )
        if isinstance(design, CascadeDesign) and rows[-1] != stages - 1:
            raise DesignError(
                f"observed must end with the innermost process stage {stages - 1}, got {rows!r}"
            )
    Y = []
    for coef, last, row in zip(law.outputs, law.output_last, rows, strict=True):
        p = coef.shape[1]
        # column l multiplies Δk y(t + o - p + 1 + l): lag p - 1 - l - o
        Y.append((row, _lag_poly(coef[0], [p - 1 - col - last for col in range(p)])))
    q = law.moves.shape[1]
    U = _lag_poly(law.moves[0], [q - col for col in range(q)]) if q else np.zeros(1)
    filt = getattr(design, "filter", None)
    return _LawTerms(E0=law.error[0].copy(), Y=tuple(Y), U=U, stages=stages, filter=filt)


def _check_plant(plant: Any) -> Cascade:
    if not isinstance(plant, Cascade):
        raise ModelError(f"plant must be a Cascade (the true process), got {type(plant).__name__}")
    return plant


@dataclass(frozen=True, eq=False)
class _PlantTerms:
    """The true plant from ``u`` to each ``y_i``, and the within-batch characteristic."""

    num: tuple[np.ndarray, ...]  # u -> y_i numerators (by lag)
    den: tuple[np.ndarray, ...]
    char: np.ndarray  # χ: Λ = Π A^-1 χ as polynomials by lag
    prod_a: np.ndarray  # Π A_i
    delay: int  # first non-zero Markov parameter of u -> y0


def _plant_terms(law: _LawTerms, plant: Cascade) -> _PlantTerms:
    S = len(plant.stages)
    num, den = [None] * S, [None] * S
    n, d = np.ones(1), np.ones(1)
    for i in range(S - 1, -1, -1):
        n = np.convolve(n, plant.stages[i].B)
        d = np.convolve(d, plant.stages[i].A)
        num[i], den[i] = n, d
    prod_a = d
    # χ = (1 - q^-1)(1 - U) Π A - sum_i Y_i B_i..B_{S-1} A_0..A_{i-1}   (Λ Π A = χ)
    char = np.convolve(np.convolve([1.0, -1.0], _padd(np.ones(1), -law.U)), prod_a)
    for row, poly in law.Y:
        above = np.ones(1)
        for st in plant.stages[:row]:
            above = np.convolve(above, st.A)
        char = _padd(char, -np.convolve(poly, np.convolve(num[row], above)))
    nz = np.flatnonzero(num[0])
    return _PlantTerms(num=tuple(num), den=tuple(den), char=char, prod_a=prod_a, delay=int(nz[0]))


def _lfilter(b: Any, a: Any, x: np.ndarray) -> np.ndarray:
    """``(b/a)(q^-1)`` applied along axis 0 from rest, as ``scipy.signal.lfilter(b, a, x, axis=0)``.

    Written out (a short FIR sum, then the recursion in ``a``) so that importing this
    module does not import :mod:`scipy.signal`.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) / a[0]
    a = a / a[0]
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    w = np.zeros(x.shape)
    for j, c in enumerate(b[:n]):
        if c != 0.0:
            w[j:] += c * x[: n - j]
    p = int(np.max(np.flatnonzero(a), initial=0))
    if p == 0:
        return w
    back = a[p:0:-1]  # a_p .. a_1, oldest first
    y = np.zeros((p + n, *x.shape[1:]))
    for t in range(n):
        y[p + t] = w[t] - back @ y[t : t + p]
    return y[p:]


def _markov(pt: _PlantTerms, i: int, n: int) -> np.ndarray:
    """First ``n`` Markov parameters of the plant from ``u`` to ``y_i``."""
    imp = np.zeros(n)
    imp[0] = 1.0
    return _lfilter(pt.num[i], pt.den[i], imp)


def _lower_toeplitz(h: np.ndarray) -> np.ndarray:
    return scipy.linalg.toeplitz(h, np.zeros(h.size))


def _causal(b: np.ndarray, a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``(b/a)(q^-1)`` applied to every column of ``M`` (a lower-triangular Toeplitz product)."""
    with np.errstate(all="ignore"):
        return _lfilter(b, a, M)


def _window(E0: np.ndarray, T: int) -> scipy.sparse.csr_matrix:
    """``E``: row ``t`` is ``sum_j E0[j] e(min(t + 1 + j, T))`` (held beyond ``T``)."""
    import scipy.sparse  # here: importing the module does not pay for scipy.sparse

    n = T + 1
    rows = np.repeat(np.arange(n), E0.size)
    cols = np.minimum(rows + 1 + np.tile(np.arange(E0.size), n), T)
    vals = np.tile(E0, n)
    return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))


def _disturbance_response(plant: Cascade, d: np.ndarray) -> np.ndarray:
    """Outputs of every stage for equation errors ``d`` (``(S, T+1)``) with ``u = 0``."""
    S = len(plant.stages)
    out = np.zeros_like(d)
    x = np.zeros(d.shape[1])
    for i in range(S - 1, -1, -1):
        st = plant.stages[i]
        out[i] = _lfilter([1.0], st.A, _lfilter(st.B, [1.0], x) + d[i])
        x = out[i]
    return out


def _placement(law: _LawTerms, filter_on: str) -> tuple[bool, bool, bool]:
    """Whether the stored input, the stored outputs (Δk y terms) and the error are filtered."""
    if filter_on not in FILTER_PLACEMENTS:
        raise DesignError(
            f"filter_on must be one of {', '.join(map(repr, FILTER_PLACEMENTS))}, got {filter_on!r}"
        )
    if law.filter is None:
        return False, False, False
    return (
        filter_on in ("record", "input"),
        filter_on in ("record", "outputs"),
        filter_on in ("record", "outputs", "error"),
    )


# --- the lifted map ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LiftedMap:
    """One batch of the closed loop as an affine map, ``X_k = Φ X_{k-1} + c_k``.

    ``X`` stacks the previous batch's signals, ``[y_0(0..T), ..., y_{S-1}(0..T), u(0..T)]``:
    exactly what the controller remembers (a :class:`BatchRecord`), so that ``Φ`` acts on
    any record, recorded or filtered, not only on the plant's own responses. Build it
    with :func:`lifted_map`. All arrays are read-only.

    Attributes
    ----------
    T : int
        Last sample index.
    stages : int
        ``S``, stages of the true plant.
    outputs : tuple of numpy.ndarray
        ``P_i``, ``(T+1) x (T+1)`` lower-triangular Toeplitz: the true plant from
        ``u(0..T)`` to ``y_i(0..T)``; with the identity they form ``Γ``.
    law : numpy.ndarray
        ``Ψ``, ``(T+1) x (S+1)(T+1)``: the law's map from the stored record (after the
        learning filter) to the next batch's input.
    input_map : numpy.ndarray
        ``Φ_u = Ψ Γ``, ``(T+1) x (T+1)``: input to input when the record is the
        plant's response; ``Φ = Γ Ψ`` has the same non-zero eigenvalues.
    reference_input : numpy.ndarray
        ``Λ^-1 E y_r``: the part of ``u_k`` set by the reference.
    characteristic : numpy.ndarray
        ``χ`` by lag: ``Λ^-1`` is ``Π A_i / χ`` (the within-batch closed loop).
    plant : Cascade
        The true plant (for the disturbance part of ``c``).
    feedback : tuple of tuple
        ``(stage, Y_i)``: the law's polynomial on ``Δk y_i`` of each stage it reads.
    """

    T: int
    stages: int
    outputs: tuple[np.ndarray, ...]
    law: np.ndarray
    input_map: np.ndarray
    reference_input: np.ndarray
    characteristic: np.ndarray
    plant: Cascade
    feedback: tuple[tuple[int, np.ndarray], ...]

    @property
    def size(self) -> int:
        """Length of ``X``, ``(S + 1)(T + 1)``."""
        return (self.stages + 1) * (self.T + 1)

    def matrix(self) -> np.ndarray:
        """``Φ = Γ Ψ`` as a dense matrix (``O(S² T²)`` numbers: small ``T`` only).

        Returns
        -------
        numpy.ndarray
            Shape ``(size, size)``.
        """
        return np.vstack([*(P @ self.law for P in self.outputs), self.law])

    def disturbance_input(self, d: Any) -> np.ndarray:
        """The part of ``u_k`` set by this batch's disturbances, ``Λ^-1 sum_i Y_i y^d_i``.

        Parameters
        ----------
        d : array_like
            Equation errors ``d_i(0..T, k)`` of every stage, shape ``(S, T + 1)``.

        Returns
        -------
        numpy.ndarray
            Length ``T + 1``.
        """
        yd = _disturbance_response(self.plant, self._check_d(d))
        ff = np.zeros(self.T + 1)
        for row, poly in self.feedback:
            ff += _lfilter(poly, [1.0], yd[row])
        prod_a = np.ones(1)
        for st in self.plant.stages:
            prod_a = np.convolve(prod_a, st.A)
        return _causal(prod_a, self.characteristic, ff)

    def offset(self, d: Any) -> np.ndarray:
        """``c_k`` for the disturbances of batch ``k``.

        Parameters
        ----------
        d : array_like
            Equation errors of batch ``k``, shape ``(S, T + 1)``.

        Returns
        -------
        numpy.ndarray
            Length :attr:`size`: ``Γ (Λ^-1 E y_r + Λ^-1 sum_i Y_i y^d_i) + [y^d; 0]``.
        """
        d = self._check_d(d)
        u = self.reference_input + self.disturbance_input(d)
        yd = _disturbance_response(self.plant, d)
        return np.concatenate([*(P @ u + y for P, y in zip(self.outputs, yd, strict=True)), u])

    def step(self, X: Any, d: Any) -> np.ndarray:
        """One batch: ``Φ X + c``, without forming ``Φ``.

        Parameters
        ----------
        X : array_like
            The previous batch's record, length :attr:`size`.
        d : array_like
            Equation errors of this batch, shape ``(S, T + 1)``.

        Returns
        -------
        numpy.ndarray
            This batch's record.
        """
        X = to_float_array("X", X, SimulationError, "a record of numbers")
        if X.shape != (self.size,):
            raise SimulationError(f"X must have shape ({self.size},), got {X.shape}")
        u = self.law @ X
        c = self.offset(d)
        return np.concatenate([*(P @ u for P in self.outputs), u]) + c

    def _check_d(self, d: Any) -> np.ndarray:
        arr = to_float_array("d", d, SimulationError, "a table of numbers")
        if arr.shape != (self.stages, self.T + 1) or not np.all(np.isfinite(arr)):
            raise SimulationError(
                f"d must be finite, of shape ({self.stages}, {self.T + 1}), got {arr.shape}"
            )
        return arr


@dataclass(frozen=True, eq=False)
class _Built:
    """Everything :func:`analyze` needs of one (design, plant, T): built once."""

    law: _LawTerms
    plant: _PlantTerms
    T: int
    P: tuple[np.ndarray, ...]  # P_i dense
    inv: Any  # M -> Λ^-1 M
    Ew: scipy.sparse.csr_matrix
    Q: np.ndarray | None
    filtered: tuple[bool, bool, bool]  # input, outputs, error
    psi: np.ndarray
    phi_u: np.ndarray


def _build(law: _LawTerms, plant: Cascade, T: int, filter_on: str) -> _Built:
    pt = _plant_terms(law, plant)
    if pt.delay > T:
        raise SimulationError(
            f"the plant's delay from u to y0 is {pt.delay} samples, beyond T = {T}: the input "
            "cannot act on the error within a batch"
        )
    n, S = T + 1, len(plant.stages)
    P = tuple(_lower_toeplitz(_markov(pt, i, n)) for i in range(S))

    def inv(M: np.ndarray) -> np.ndarray:
        return _causal(pt.prod_a, pt.char, M)

    Ew = _window(law.E0, T)
    filt_u, filt_y, filt_e = _placement(law, filter_on)
    Q = law.filter.matrix(T) if law.filter is not None else None
    eye = np.eye(n)

    def q(M: np.ndarray, on: bool) -> np.ndarray:
        """``Q M`` where the filter acts, ``M`` elsewhere."""
        return Q @ M if on else M

    ydt = np.convolve([1.0, -1.0], _padd(np.ones(1), -law.U))  # (1 - U)(1 - q^-1)
    psi = np.zeros((n, (S + 1) * n))
    Y = {}
    for row, poly in law.Y:
        Y[row] = _padd(Y.get(row, np.zeros(1)), poly)
    for i in range(S):
        block = -_causal(Y[i], [1.0], q(eye, filt_y)) if i in Y else np.zeros((n, n))
        if i == 0:
            block = block - (Ew @ Q if filt_e else Ew.toarray())
        psi[:, i * n : (i + 1) * n] = inv(block)
    psi[:, S * n :] = inv(_causal(ydt, [1.0], q(eye, filt_u)))
    with np.errstate(all="ignore"):
        EQP = Ew @ q(P[0], filt_e)
        if filt_u or filt_y:
            inner = _causal(ydt, [1.0], q(eye, filt_u)) - EQP
            for row, poly in Y.items():
                inner -= _causal(poly, [1.0], q(P[row], filt_y))
            phi_u = inv(inner)
        else:  # Φ_u = I - Λ^-1 E Q_e P_0 exactly (Λ^-1 Λ = I), keeping exact zeros
            phi_u = eye - inv(EQP)
    return _Built(law, pt, T, P, inv, Ew, Q, (filt_u, filt_y, filt_e), psi, phi_u)


def _prepare(
    design: Any, plant: Any, reference: Any, observed: Sequence[int] | None
) -> tuple[_LawTerms, Cascade, np.ndarray]:
    plant = _check_plant(plant)
    ref = as_reference(reference)
    return _law_terms(design, observed, len(plant.stages)), plant, ref


@one_blas_thread
def lifted_map(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
) -> LiftedMap:
    """Build ``Φ`` and ``c`` of one batch exactly, from the structure (no simulation).

    ``P_i`` are Toeplitz matrices of the plant's Markov parameters; ``Λ^-1`` is applied
    as the recursive filter ``Π A / χ``; the law's terms are short polynomials and the
    horizon matrix ``E`` is banded. ``Ψ`` costs ``O(S T²)`` operations (``O(S T³)`` with a
    learning filter: products with the dense ``Q``).

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        Solution 2 (its ``filter`` included) or Solution 1.
    plant : Cascade
        The true plant (any orders; may differ from the design model).
    reference : array_like
        ``y_r(0..T)``.
    observed : sequence of int, optional
        For a design with fewer stages than the plant: the plant stage each design stage
        reads (as for the controllers).
    filter_on : str, optional
        Which stored signals the design's learning filter acts on, one of
        :data:`FILTER_PLACEMENTS`; ``"record"`` (all of them) is what the controllers do,
        the others are for comparison.

    Returns
    -------
    LiftedMap
        ``Φ`` (as ``Γ`` and ``Ψ``) and the parts of ``c``.
    """
    law, plant, ref = _prepare(design, plant, reference, observed)
    b = _build(law, plant, ref.size - 1, filter_on)
    return LiftedMap(
        T=b.T,
        stages=len(plant.stages),
        outputs=tuple(frozen(P) for P in b.P),
        law=frozen(b.psi),
        input_map=frozen(b.phi_u),
        reference_input=frozen(b.inv(b.Ew @ ref)),
        characteristic=frozen(b.plant.char),
        plant=plant,
        feedback=law.Y,
    )


# --- time direction ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TimeDirection:
    """The within-batch closed loop: linear and time-invariant in ``t``.

    Attributes
    ----------
    characteristic : numpy.ndarray
        ``χ`` by lag: ``(1 - q^-1)(1 - U) Π A_i - sum_i Y_i Π_{j<i} A_j Π_{j>=i} B_j``,
        with the law's ``U``, ``Y_i`` and the true plant's ``A_j``, ``B_j``.
    poles : numpy.ndarray
        Roots of ``z^n χ(1/z)`` (poles at the origin left out), by decreasing modulus.
    radius : float
        Largest ``|pole|``.
    stable : bool
        Every pole strictly inside the unit circle.
    growth : float
        ``radius^T``: how much a within-batch mode can grow over one batch.
    """

    characteristic: np.ndarray
    poles: np.ndarray
    radius: float
    stable: bool
    growth: float


def _time(pt: _PlantTerms, T: int) -> TimeDirection:
    char = np.trim_zeros(pt.char, "b")
    poles = np.roots(char) if char.size > 1 else np.zeros(0, complex)
    poles = poles[np.argsort(-np.abs(poles), kind="stable")]
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    with np.errstate(over="ignore"):
        growth = float(min(np.float64(radius) ** T, np.inf))  # a Python float raises
    return TimeDirection(
        characteristic=frozen(pt.char),
        poles=_frozen_complex(poles),
        radius=radius,
        stable=radius < 1.0 - TIME_TOL,
        growth=growth,
    )


@one_blas_thread
def time_direction(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    *,
    observed: Sequence[int] | None = None,
) -> TimeDirection:
    """Poles of the within-batch closed loop of a design on a true plant.

    Within a batch the law feeds back ``Δk y_i`` and past moves through the integrator
    ``u(t,k) = u(t-1,k) + ... + ΔkΔt u`` (34): a linear time-invariant loop whose
    characteristic polynomial is ``χ``. A pole outside the unit circle makes every
    batch grow like ``|pole|^t`` whatever was learned: Solution 1 on the paper's plant
    has a real pole near 1.21, so the first batch already reaches ``1.21^200 ≈ 1e16``.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The true plant.
    observed : sequence of int, optional
        Plant stage each design stage reads (for a design with fewer stages).

    Returns
    -------
    TimeDirection
        Poles and stability.
    """
    plant = _check_plant(plant)
    law = _law_terms(design, observed, len(plant.stages))
    return _time(_plant_terms(law, plant), 1)


# --- frequency view ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LearningGain:
    """Batch-to-batch gain of each frequency for long batches (the symbol of ``Φ``).

    Away from the ends of a long batch every matrix above is Toeplitz, and a sinusoid of
    frequency ``ω`` in the error is multiplied each batch by ``G(ω)`` (with the filter's
    gain ``H``: ``H(ω) L(ω)``, ``L = 1 - P_0 E / D``, ``D`` the within-batch loop).
    Frequencies with ``|G| > 1`` grow from batch to batch: a long enough batch diverges
    there, whatever the finite-``T`` eigenvalues say for short ones.

    Attributes
    ----------
    omega : numpy.ndarray
        Frequencies in ``[0, π]``, radians per sample.
    response : numpy.ndarray
        ``G(e^{jω})`` (complex).
    magnitude : numpy.ndarray
        ``|G|``.
    peak : float
        ``max |G|``.
    peak_frequency : float
        Where it is reached.
    growing : tuple of tuple of float
        The bands ``(ω_lo, ω_hi)`` where ``|G| > 1``.
    """

    omega: np.ndarray
    response: np.ndarray
    magnitude: np.ndarray
    peak: float
    peak_frequency: float
    growing: tuple[tuple[float, float], ...]


def _freq(law: _LawTerms, pt: _PlantTerms, filter_on: str, points: int) -> LearningGain:
    w = np.linspace(0.0, np.pi, points)
    zi = np.exp(-1j * w)  # q^-1 on the unit circle

    def ev(p: np.ndarray) -> np.ndarray:
        return np.polyval(p[::-1], zi)

    with np.errstate(all="ignore"):
        P = [ev(n) / ev(d) for n, d in zip(pt.num, pt.den, strict=True)]
        E = sum(c * np.exp(1j * w * (j + 1)) for j, c in enumerate(law.E0))
        dt = (1 - zi) * (1 - ev(law.U))
        fb = sum(ev(poly) * P[row] for row, poly in law.Y)
        D = dt - fb
        filt_u, filt_y, filt_e = _placement(law, filter_on)
        H = law.filter.gain(w) if law.filter is not None else np.ones_like(w)
        qu, qe = (H if filt_u else 1.0), (H if filt_e else 1.0)
        qfb = sum(ev(poly) * P[row] * (H if filt_y else 1.0) for row, poly in law.Y)
        G = (dt * qu - qfb - E * qe * P[0]) / D
    mag = np.abs(G)
    mag = np.where(np.isfinite(mag), mag, np.inf)
    i = int(np.argmax(mag))
    return LearningGain(
        omega=frozen(w),
        response=_frozen_complex(G),
        magnitude=frozen(mag),
        peak=float(mag[i]),
        peak_frequency=float(w[i]),
        growing=_bands(w, mag > 1.0),
    )


def _frozen_complex(z: np.ndarray) -> np.ndarray:
    out = np.array(z, dtype=complex, copy=True)
    out.setflags(write=False)
    return out


def _bands(w: np.ndarray, mask: np.ndarray) -> tuple[tuple[float, float], ...]:
    out = []
    for key, group in itertools.groupby(range(w.size), key=lambda j: bool(mask[j])):
        idx = list(group)
        if key:
            out.append((float(w[idx[0]]), float(w[idx[-1]])))
    return tuple(out)


@one_blas_thread
def learning_gain(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    points: int = 1025,
) -> LearningGain:
    """The long-batch learning gain versus frequency: which frequencies grow.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design (with its learning filter, if any).
    plant : Cascade
        The true plant.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the filter acts, one of :data:`FILTER_PLACEMENTS`.
    points : int, optional
        Number of frequencies in ``[0, π]``.

    Returns
    -------
    LearningGain
        ``G(ω)`` and the bands where ``|G| > 1``.
    """
    plant = _check_plant(plant)
    law = _law_terms(design, observed, len(plant.stages))
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < 2:
        raise DesignError(f"points must be an integer >= 2, got {points!r}")
    return _freq(law, _plant_terms(law, plant), filter_on, int(points))


# --- batch direction --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BatchDirection:
    """The batch-to-batch map ``Φ`` on the part that reaches the error and is learned.

    Attributes
    ----------
    eigenvalues : numpy.ndarray
        Eigenvalues of that part, by decreasing modulus.
    spectral_radius : float
        Their largest modulus: the asymptotic factor per batch.
    spectral_radius_error : float
        Estimate of its rounding error (``Φ`` is far from normal): the larger of the
        first-order bound after a diagonal similarity ``diag(r^t)`` that makes the
        dominant eigenvector flat, and the spread over nearby similarities
        (docs/analysis.md). About ``1e-3`` for the paper's ``T = 200``.
    norm : float
        Induced 2-norm of ``Φ`` on that part: below 1, the record converges
        monotonically in the 2-norm.
    norms : numpy.ndarray
        ``||Φ^k||_2`` for ``k = 1..K`` on that part (exact; ``inf`` past ``1e200``).
    transient_growth : float
        ``max_k ||Φ^k||_2`` over ``k <= K``.
    peak_batch : int
        The ``k`` where it is reached.
    norm_growth : float
        ``(||Φ^K|| / ||Φ^(K-q)||)^(1/q)`` over the last quarter of the ``K`` batches
        (``q = K // 4``): how ``||Φ^k||`` grows per batch at the end of the horizon.
        Singular values are well conditioned where the eigenvalues are not: when the
        spectral radius is 1 within its error, this decides (docs/analysis.md).
    invisible_inputs : tuple of int
        Samples ``t`` of ``u`` whose effect falls beyond ``T`` (the plant's delay):
        they never reach the error. Without a filter each sits on the unit circle
        (``u(t)`` is a pure integrator across batches).
    invisible_eigenvalues : numpy.ndarray
        Eigenvalues of ``Φ`` on those inputs.
    unlearned : tuple of int
        Directions of the error that the learning does not act on (``Φ v = v``): a
        sample the law never reads (the model's delay exceeds the plant's), a blind
        spot of the horizon (an error shape ``λ^t`` at the start of the batch, ``λ`` a
        root of the first row of ``E`` inside the unit disc, of gain ``|λ|^T``), an input
        shape the plant does not pass (the zero of a non-minimum-phase plant, of gain
        ``|zero|^-T``). Each has eigenvalue 1 (to ``UNLEARNED_TOL``), is left out of the
        spectral radius and keeps the value the first batches give it; reported by the
        sample where it peaks.
    uncontrollable : tuple of int
        Samples ``t`` of the error that no input can change (``t`` below the plant's
        delay): constant from batch to batch.
    input_drift : float
        At the limit, ``max |u(t,k) - u(t,k-1)|`` over the invisible inputs (0 when they
        settle; otherwise they ramp without bound while the error stays put).
    predicted_sae : numpy.ndarray
        SAE (50) of batches ``1..K`` predicted by iterating the exact map (no noise).
    error_limit : numpy.ndarray or None
        Converged error ``y_r - y0`` over ``t = 0..T`` (the fixed point reached from a
        zero batch 0), ``None`` when the learning does not converge.
    sae_limit : float or None
        Its SAE.
    drifting : bool
        The learned part converges but the unlearned directions are driven at the
        limit: they ramp by the same amount every batch (a marginal case).
    long_run : LongRun or None
        Growth rate bounds, worst transient over all batches and the batch where the
        error settles or blows up (:mod:`cascade_ilc.long_run`); ``None`` when the batch
        does not stay finite in time.
    """

    eigenvalues: np.ndarray
    spectral_radius: float
    spectral_radius_error: float
    norm: float
    norms: np.ndarray
    transient_growth: float
    peak_batch: int
    norm_growth: float
    invisible_inputs: tuple[int, ...]
    invisible_eigenvalues: np.ndarray
    unlearned: tuple[int, ...]
    uncontrollable: tuple[int, ...]
    input_drift: float
    predicted_sae: np.ndarray
    error_limit: np.ndarray | None
    sae_limit: float | None
    drifting: bool
    long_run: LongRun | None


def _scaled(A: np.ndarray, r: float) -> np.ndarray:
    s = r ** np.arange(A.shape[0])
    return s[:, None] * A / s[None, :]


def _spectrum(A: np.ndarray, skip: int = 0) -> tuple[np.ndarray, float, float]:
    """Eigenvalues, spectral radius and its error bound, with a flattening similarity.

    The ``skip`` eigenvalues nearest 1 (the unlearned directions, known to sit at 1)
    are left out.

    Non-normal Toeplitz-like matrices have exponentially localized eigenvectors and
    eigenvalues with condition numbers near ``1e13``. ``diag(r^t) A diag(r^-t)`` has the
    same eigenvalues; choosing ``r`` to flatten the dominant right eigenvector brings
    its condition number down to about 1 (the left one is its mirror image).
    """
    m = A.shape[0]
    if m == 0:
        return np.zeros(0, complex), 0.0, 0.0
    if not np.all(np.isfinite(A)):
        return np.full(m, np.nan + 0j), math.inf, math.inf
    if not np.any(np.triu(A, 1)) or not np.any(np.tril(A, -1)):
        # triangular (e.g. a law that reads a single sample of the horizon): the
        # eigenvalues are the diagonal, exactly, however defective
        w = np.diag(A).astype(complex)
        w = np.delete(w, np.argsort(np.abs(w - 1.0), kind="stable")[:skip])
        rho = float(np.max(np.abs(w))) if w.size else 0.0
        return w[np.argsort(-np.abs(w), kind="stable")], rho, 0.0
    limit = 300.0 / max(m - 1, 1)  # keep r^±(m-1) within 1e±130
    r, best, spread = 1.0, None, []
    for _ in range(3):
        As = _scaled(A, r)
        w, vl, vr = scipy.linalg.eig(As, left=True, right=True)
        learned = np.argsort(np.abs(w - 1.0), kind="stable")[skip:]
        if learned.size == 0:
            return np.zeros(0, complex), 0.0, 0.0
        w, vl, vr = w[learned], vl[:, learned], vr[:, learned]
        i = int(np.argmax(np.abs(w)))
        x, y = vr[:, i], vl[:, i]
        with np.errstate(all="ignore"):
            kappa = np.linalg.norm(x) * np.linalg.norm(y) / abs(np.vdot(y, x))
            bound = float(kappa * _EPS * np.linalg.norm(As))
        spread.append(float(abs(w[i])))
        if best is None or not bound >= best[2]:
            best = (w, float(abs(w[i])), bound, r)
        lx = np.log(np.abs(x) + 1e-300)
        keep = lx > lx.max() - 500.0
        t = np.arange(m)[keep]
        if t.size < 2 or bound < 1e-12:
            break
        slope = float(np.polyfit(t, lx[keep], 1)[0])
        r_new = float(np.clip(r * math.exp(-slope), math.exp(-limit), math.exp(limit)))
        if abs(math.log(r_new / r)) < 1e-6:
            break
        r = r_new
    w, rho, bound, r = best
    # The spread over nearby similarities measures what the first-order bound misses
    # when the dominant eigenvalues cluster (the computed values scatter by more).
    for rr in (r * math.exp(-0.05), r * math.exp(0.05)):
        wr = np.linalg.eigvals(_scaled(A, rr))
        wr = wr[np.argsort(np.abs(wr - 1.0), kind="stable")[skip:]]
        if wr.size and np.all(np.isfinite(wr)):
            spread.append(float(np.max(np.abs(wr))))
    bound = max(bound, float(np.ptp(spread))) if len(spread) > 1 else bound
    return w[np.argsort(-np.abs(w), kind="stable")], rho, bound


def _powers_norms(R1: np.ndarray, A: np.ndarray, R2: np.ndarray, K: int) -> np.ndarray:
    """``||R1 A^(k-1) R2'||_2`` for ``k = 1..K``, by a singular value decomposition each.

    (Iterative estimates converge badly: the top singular values of these near-Toeplitz
    matrices cluster.)
    """
    M = R2.T.copy()
    out = np.full(K, math.inf)
    with np.errstate(all="ignore"):
        for k in range(K):
            B = R1 @ M
            if not np.all(np.isfinite(B)):
                break
            out[k] = _norm2(B)
            if not out[k] < HUGE:
                out[k:] = math.inf
                break
            M = A @ M
    return out


def _repeatable(d: Any, plant: Cascade, T: int) -> np.ndarray:
    """Repeatable equation errors ``(S, T+1)`` from an array, SignalSpecs, or None."""
    S = len(plant.stages)
    if d is None:
        return np.zeros((S, T + 1))
    if isinstance(d, Sequence) and d and all(isinstance(s, SignalSpec) for s in d):
        if len(d) != S:
            raise SimulationError(f"disturbances must give {S} SignalSpec (one per stage)")
        rows = []
        for spec in d:
            row = spec.repeatable(T)
            if spec.values is not None and spec.values.ndim == 1:
                if spec.values.size != T + 1:
                    raise SimulationError(
                        f"disturbance values have {spec.values.size} samples, expected {T + 1}"
                    )
                row = row + spec.values
            rows.append(row)
        return np.stack(rows)
    arr = to_float_array("disturbances", d, SimulationError, "a table of numbers")
    if arr.shape != (S, T + 1) or not np.all(np.isfinite(arr)):
        raise SimulationError(
            f"disturbances must be finite, of shape ({S}, {T + 1}) (repeated in every "
            f"batch), or {S} SignalSpec, got shape {arr.shape}"
        )
    return arr


def _tail(b: _Built) -> int:
    """Start of the invisible inputs: ``u(s)``, ``s >= start``, never reach the error."""
    n = b.T + 1
    start = max(n - b.plant.delay, 1)  # P_0[:, s] = 0 for s > T - delay
    assert not np.any(b.P[0][:, start:]), "inputs beyond T - delay reach y0"
    while start < n and np.any(b.phi_u[:start, start:] != 0.0):
        start += 1  # a filter on the stored input mixes them back: not invisible
    return start


@dataclass(frozen=True, eq=False)
class _Learning:
    """The learned part of the batch map: its spectrum, and the limit of the error."""

    eigenvalues: np.ndarray
    rho: float
    rho_err: float
    unlearned: tuple[int, ...]  # sample where each unlearned direction peaks
    e_star: np.ndarray | None  # error at the limit (None if it drifts)
    drift: np.ndarray  # increment per batch of the invisible inputs at the limit


def _svd(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``U, s, Vt`` of ``M``, with fallbacks when LAPACK's default driver does not converge.

    ``gesdd`` (numpy) first, then ``gesvd`` (QR iteration, slower and more robust), then
    ``gesvd`` on ``M`` scaled to unit norm with subnormal entries flushed to zero.
    :class:`NumericalError` if all fail.
    """
    try:
        return np.linalg.svd(M)
    except np.linalg.LinAlgError:
        pass
    try:
        return scipy.linalg.svd(M, lapack_driver="gesvd")
    except (np.linalg.LinAlgError, ValueError):
        pass
    scale = float(np.max(np.abs(M))) if M.size else 1.0
    try:
        Ms = M / scale if scale > 0 and math.isfinite(scale) else M
        Ms = np.where(np.abs(Ms) < np.finfo(float).tiny, 0.0, Ms)
        U, sv, Vt = scipy.linalg.svd(Ms, lapack_driver="gesvd")
        return U, sv * scale, Vt
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NumericalError(
            f"the singular value decomposition of a {M.shape[0]}x{M.shape[1]} matrix did not "
            f"converge (gesdd, gesvd, scaled gesvd): {exc}"
        ) from exc


def _norm2(M: np.ndarray) -> float:
    """Largest singular value of ``M`` (with the fallbacks of :func:`_svd`)."""
    try:
        return float(np.linalg.norm(M, 2))
    except np.linalg.LinAlgError:
        return float(_svd(M)[1][0]) if M.size else 0.0


def _null_split(B: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Numerical nullity ``p`` of ``B`` and its SVD ``U, s, Vt``."""
    if B.size == 0:
        return 0, np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0))
    U, sv, Vt = _svd(B)
    p = int(np.sum(sv <= UNLEARNED_TOL * sv[0])) if sv[0] > 0 else sv.size
    return p, U, sv, Vt


def _error_space(
    b: _Built,
    ref: np.ndarray,
    g: np.ndarray,
    u1: np.ndarray,
    U_: np.ndarray,
    start: int,
    stable: bool,
) -> _Learning:
    """Without a filter on the stored input and outputs: ``e_k = M e_{k-1} + m``.

    ``M = I - B``, ``B = P_0 Λ^-1 E Q_e`` (``Q_e`` the filter on the error alone, if
    any), ``m = -P_0 Λ^-1 E (I - Q_e) y_r``. Samples ``U_`` below the plant's delay are
    constant. On the controllable samples ``C`` the directions the law does not learn
    from (``B z = 0``: an unread sample, an input direction the plant does not pass, such
    as the zero of a non-minimum-phase plant) have eigenvalue 1 and keep the value batch
    1 gives them; the rest converges to ``B e = M_CU e_U + m_C`` when its spectral radius
    is below 1.
    """
    n, P0 = b.T + 1, b.P[0]
    filt_e = b.filtered[2]
    # P_0 Λ^-1 = (B_0..B_{S-1} / Π A)(Π A / χ) = B_0..B_{S-1} / χ: one stable filter (the
    # product of the two matrices would lose the decay of its far entries to cancellation)
    pl = (b.plant.num[0], b.plant.char)
    with np.errstate(all="ignore"):
        EQ = b.Ew @ b.Q if filt_e else b.Ew.toarray()
        PL = _causal(*pl, EQ)
        m = -_causal(*pl, b.Ew @ ref - EQ @ ref) if filt_e else np.zeros(n)
    C = np.setdiff1d(np.arange(n), U_)
    tail = slice(start, n)
    if not np.all(np.isfinite(PL)):
        return _Learning(np.full(C.size, np.nan + 0j), math.inf, math.inf, (), None, np.zeros(0))
    B = PL[np.ix_(C, C)]
    p, Ul, sv, Vt = _null_split(B)
    if not stable:  # Λ^-1 grows like |pole|^T: no singular value is small in earnest
        p = 0
    eigenvalues, rho, err = _spectrum(np.eye(C.size) - B, skip=p)
    force = -PL[np.ix_(C, U_)] @ g[U_] + m[C]  # M_CU e_U + m_C
    keep = sv.size - p
    e_p = Vt[:keep].T @ ((Ul[:, :keep].T @ force) / sv[:keep])  # least squares, B e = f
    e1 = (g - P0 @ u1)[C]
    e_c = e_p
    unlearned: tuple[int, ...] = ()
    if p:
        # Which fixed point batch 1 leads to: iterate e <- (I - B) e + f for 2^LIMIT_DOUBLINGS
        # batches by repeated squaring. (A spectral projector Z (W'Z)^-1 W' onto the
        # directions of tiny singular value is not it: for a far-from-normal B a tiny
        # singular value need not be an eigenvalue near 0, and W'Z is then ill-conditioned.)
        Z = Vt[keep:].T
        A, c = np.eye(C.size) - B, force
        with np.errstate(all="ignore"):
            for _ in range(LIMIT_DOUBLINGS):
                A, c = A @ A, A @ c + c
            e_c = A @ e1 + c
        unlearned = tuple(int(C[np.argmax(np.abs(Z[:, j]))]) for j in range(p))
    scale = max(float(np.max(np.abs(g))), 1.0)
    drifts = np.linalg.norm(B @ e_p - force) > 1e-9 * scale * math.sqrt(C.size)
    e_star = np.array(g, dtype=float)
    e_star[C] = e_c
    # u_k - u_{k-1} = Λ^-1 E (y_r - Q_e y0_{k-1}) at the limit: 0 but on the invisible inputs
    with np.errstate(all="ignore"):
        inc = b.inv(b.Ew @ ref - EQ @ (ref - e_star))[tail]
    ok = not drifts and np.all(np.isfinite(e_star))
    return _Learning(eigenvalues, rho, err, unlearned, e_star if ok else None, inc)


def _input_space(b: _Built, f: np.ndarray, g: np.ndarray, start: int) -> _Learning:
    """With a filter on the stored record: ``u_k = Φ_u u_{k-1} + f`` is the learning part.

    (The filter mixes the inputs beyond the plant's delay back in: there is no invisible
    part unless ``Φ_u`` happens to keep one, ``start < T + 1``.)
    """
    A = b.phi_u[:start, :start]
    eigenvalues, rho, err = _spectrum(A, skip=0)
    with np.errstate(all="ignore"):
        try:
            uh = np.linalg.solve(np.eye(start) - A, f[:start])
        except np.linalg.LinAlgError:
            uh = np.full(start, np.nan)
        e_star = g - b.P[0][:, :start] @ uh
        tt = b.phi_u[start:, start:]
        if np.array_equal(tt, np.eye(tt.shape[0])):  # integrators: their increment
            inc = b.phi_u[start:, :start] @ uh + f[start:]
        elif tt.size and np.max(np.abs(np.linalg.eigvals(tt))) >= 1.0:
            inc = np.full(tt.shape[0], np.inf)
        else:
            inc = np.zeros(tt.shape[0])
    ok = bool(np.all(np.isfinite(e_star)))
    return _Learning(eigenvalues, rho, err, (), e_star if ok else None, inc)


def _batch(
    b: _Built,
    ref: np.ndarray,
    d: np.ndarray,
    K: int,
    transient: bool,
    plant: Cascade,
    stable: bool,
) -> BatchDirection:
    n = b.T + 1
    filt_u, filt_y, _ = b.filtered
    start = _tail(b)
    tail = np.arange(start, n)
    P0 = b.P[0]
    yd = _disturbance_response(plant, d)
    g = ref - yd[0]  # error with zero input
    # batch 1 (batch 0 is all zeros), then u_k = Φ_u u_{k-1} + f
    ff = np.zeros(n)
    for row, poly in b.law.Y:
        ff += _lfilter(poly, [1.0], yd[row])
    with np.errstate(all="ignore"):
        u1 = b.inv(b.Ew @ ref + ff)
        f = b.psi @ np.concatenate([*yd, np.zeros(n)]) + u1
    predicted = np.full(K, math.inf)
    u = u1
    with np.errstate(all="ignore"):
        for k in range(K):
            s = float(sae(g - P0 @ u))
            if not s < HUGE:
                break
            predicted[k] = s
            u = b.phi_u @ u + f
    U_ = np.flatnonzero(~np.any(P0 != 0.0, axis=1))
    if filt_u or filt_y:
        lrn = _input_space(b, f, g, start)
    else:
        lrn = _error_space(b, ref, g, u1, U_, start, stable)
    inv_eigs = np.linalg.eigvals(b.phi_u[start:, start:]) if tail.size else np.zeros(0, complex)
    drift = float(np.max(np.abs(lrn.drift))) if lrn.drift.size and lrn.e_star is not None else 0.0
    A = b.phi_u[:start, :start]
    finite = stable and bool(np.all(np.isfinite(b.psi)) and np.all(np.isfinite(b.phi_u)))
    norms = np.full(K, math.nan)
    lr = None
    if finite:
        R1, R2, Zu = _sandwich(b, start, len(lrn.unlearned))
        if transient:
            norms = _powers_norms(R1, A, R2, K)
        limit = float(sae(lrn.e_star)) if lrn.e_star is not None else None
        lr = long_run(
            A, f[:start], u1[:start], g, P0[:, :start], R1, R2, Zu, predicted, norms, limit
        )
    converging = lr is not None and lr.decided == "converges" and lrn.e_star is not None
    error_limit = frozen(lrn.e_star) if converging else None
    valid = ~np.isnan(norms)
    peak = int(np.argmax(np.where(valid, norms, -1.0))) + 1
    q = max(1, K // 4)
    with np.errstate(all="ignore"):
        growth_rate = float((norms[-1] / norms[-1 - q]) ** (1.0 / q)) if K > q else math.nan
    return BatchDirection(
        eigenvalues=_frozen_complex(lrn.eigenvalues),
        spectral_radius=lrn.rho,
        spectral_radius_error=lrn.rho_err,
        norm=float(norms[0]),
        norms=frozen(norms),
        transient_growth=float(np.max(norms[valid])) if np.any(valid) else math.nan,
        peak_batch=peak,
        norm_growth=growth_rate,
        invisible_inputs=tuple(int(t) for t in tail),
        invisible_eigenvalues=_frozen_complex(inv_eigs),
        unlearned=lrn.unlearned,
        uncontrollable=tuple(int(t) for t in U_),
        input_drift=drift,
        predicted_sae=frozen(predicted),
        error_limit=error_limit,
        sae_limit=float(sae(error_limit)) if error_limit is not None else None,
        drifting=lrn.e_star is None and lr is not None and lr.decided == "converges",
        long_run=lr,
    )


def _sandwich(b: _Built, start: int, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R1``, ``R2`` with ``||Φ^k|| = ||R1 A^(k-1) R2'||`` on the learning part, and ``Z``.

    ``Φ^k = Γ Φ_u^(k-1) Ψ``. The invisible inputs and the outputs they drive form an
    invariant subspace of ``Φ`` that never reaches the rest: rows and columns ``W`` of
    ``X`` outside it carry ``Φ_WW^k = Γ_W A^(k-1) Ψ_W``. The ``p`` unlearned directions
    (``Φ v = v``, ``v = Γ_W z``, ``z`` in the null space ``Z`` of ``I - A``) are factored
    out by projecting both sides onto their orthogonal complement (the quotient norm).
    ``G = Q1 R1`` and ``Ψ' = Q2 R2`` with orthonormal ``Q1``, ``Q2``: the norm is that of
    the square ``R1 A^(k-1) R2'``.
    """
    n = b.T + 1
    Gam = np.vstack([*b.P, np.eye(n)])
    W = ~np.any(Gam[:, start:] != 0.0, axis=1)
    G = Gam[np.ix_(W, np.arange(start))]
    Psi = b.psi[:start][:, W]
    A = b.phi_u[:start, :start]
    Zu = np.zeros((start, 0))
    if p:
        Zu = _svd(np.eye(start) - A)[2][start - p :].T
        V = scipy.linalg.qr(G @ Zu, mode="economic")[0]
        G = G - V @ (V.T @ G)
        Psi = Psi - (Psi @ V) @ V.T
    R1 = scipy.linalg.qr(G, mode="r")[0][: G.shape[1]]
    R2 = scipy.linalg.qr(Psi.T, mode="r")[0][: Psi.shape[0]]
    return R1, R2, Zu


# --- verdict ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    """Will it converge: the answer and the figures behind it.

    Attributes
    ----------
    kind : str
        One of :data:`VERDICTS`.
    reason : str
        One sentence with the deciding numbers.
    time_radius : float
        Largest within-batch pole modulus.
    spectral_radius : float
        Of ``Φ`` on its learning part.
    spectral_radius_error : float
        Estimate of its rounding error.
    norm : float
        ``||Φ||_2`` on the learning part (< 1: monotonic convergence).
    transient_growth : float
        ``max_k ||Φ^k||_2`` over the first ``batches`` batches.
    batches : int
        ``K`` of ``transient_growth``.
    norm_growth : float
        Growth of ``||Φ^k||`` per batch over the last quarter of the ``K`` batches.
    learning_gain_peak : float
        Largest long-batch learning gain ``max_ω |G(ω)|``.
    sae_limit : float or None
        Converged SAE (50), when it converges.
    invisible_modes : int
        Modes left out of the spectral radius: invisible inputs plus unlearned samples.
    input_drift : float
        Drift per batch of the invisible inputs at the limit.
    growth_rate : float
        Growth rate of the error per batch in the long run (repeated squaring of the
        batch map, :mod:`cascade_ilc.long_run`), NaN when the batch is not finite.
    growth_rate_low, growth_rate_high : float
        Proven bounds on it (rounding included); "marginal" only when 1 lies between.
    precision : str
        Arithmetic of those bounds (``"double"``, ``"longdouble"``, ``""`` if none).
    worst_transient : float
        ``max_k ||Φ^k||_2`` over all batches (NaN without the norms).
    worst_transient_batch : int
        Where it is reached.
    horizon_batch : int or None
        Converging: the batch from which the noise-free SAE stays within 1 % of its
        limit. Diverging: the first batch after the best one where it exceeds twice the
        best. ``None`` otherwise.
    best_sae : float
        Smallest noise-free SAE over all batches.
    """

    kind: str
    reason: str
    time_radius: float
    spectral_radius: float
    spectral_radius_error: float
    norm: float
    transient_growth: float
    batches: int
    norm_growth: float
    learning_gain_peak: float
    sae_limit: float | None
    invisible_modes: int
    input_drift: float
    growth_rate: float = math.nan
    growth_rate_low: float = math.nan
    growth_rate_high: float = math.nan
    precision: str = ""
    worst_transient: float = math.nan
    worst_transient_batch: int = 0
    horizon_batch: int | None = None
    best_sae: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """The verdict as JSON-ready data (non-finite numbers as ``None``).

        Returns
        -------
        dict of str to Any
            Every field.
        """
        return {k: _json(v) for k, v in self.__dict__.items()}


def _json(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _rate_text(lr: LongRun) -> str:
    return (
        f"growth rate {lr.rate:.10g} per batch, in [{lr.rate_low:.10g}, {lr.rate_high:.10g}] "
        f"({lr.precision}, powers to batch 2^{lr.doublings})"
    )


def _decide(time: TimeDirection, batch: BatchDirection, freq: LearningGain, K: int) -> Verdict:
    """The verdict: within-batch poles first, then the long run of the batch map."""
    rho, err, lr = batch.spectral_radius, batch.spectral_radius_error, batch.long_run
    horizon = None
    if time.radius > 1.0 + TIME_TOL:
        kind = "diverges in time"
        reason = (
            f"a within-batch pole has modulus {time.radius:.6g} > 1: every batch grows like "
            f"{time.radius:.4g}^t (x{time.growth:.3g} over the batch)"
        )
    elif time.radius >= 1.0 - TIME_TOL:
        kind = "marginal"
        reason = f"a within-batch pole sits on the unit circle (|p| = {time.radius:.12g})"
    elif not np.isfinite(rho) or lr is None:
        kind = "diverges in time"
        reason = "the batch map is not finite: the within-batch loop overflows"
    elif lr.decided == "diverges":
        kind = "diverges across batches"
        horizon = lr.horizon_batch
        reason = f"{_rate_text(lr)} > 1: the error grows without bound"
        if horizon is not None:
            reason += (
                f"; its SAE exceeds twice its best ({lr.best_sae:.4g}, batch {lr.best_batch}) "
                f"at batch {horizon}"
            )
    elif lr.decided == "converges" and batch.error_limit is not None:
        kind = "converges"
        horizon = lr.horizon_batch
        reason = f"{_rate_text(lr)} < 1; SAE limit {batch.sae_limit:.6g}"
        if horizon is not None:
            reason += f", within 1 % of it from batch {horizon}"
        if math.isfinite(lr.worst_transient):
            reason += (
                f"; max ||Φ^k|| over all batches {lr.worst_transient:.4g} "
                f"(batch {lr.worst_transient_batch})"
            )
        if batch.input_drift > 0:
            reason += f"; invisible inputs drift by {batch.input_drift:.3g} per batch"
    elif lr.decided == "converges":
        kind = "marginal"
        reason = (
            f"{_rate_text(lr)} < 1 on the learned part, but the unlearned directions of the "
            "error are driven at the limit: they ramp by the same amount every batch"
        )
    else:
        kind = "marginal"
        reason = f"{_rate_text(lr)}: 1 lies within these bounds"
    nan = math.nan
    return Verdict(
        kind=kind,
        reason=reason,
        time_radius=time.radius,
        spectral_radius=rho,
        spectral_radius_error=err,
        norm=batch.norm,
        transient_growth=batch.transient_growth,
        batches=K,
        norm_growth=batch.norm_growth,
        learning_gain_peak=freq.peak,
        sae_limit=batch.sae_limit if kind == "converges" else None,
        invisible_modes=len(batch.invisible_inputs) + len(batch.unlearned),
        input_drift=batch.input_drift,
        growth_rate=lr.rate if lr is not None else nan,
        growth_rate_low=lr.rate_low if lr is not None else nan,
        growth_rate_high=lr.rate_high if lr is not None else nan,
        precision=lr.precision if lr is not None else "",
        worst_transient=lr.worst_transient if lr is not None else nan,
        worst_transient_batch=lr.worst_transient_batch if lr is not None else 0,
        horizon_batch=horizon,
        best_sae=lr.best_sae if lr is not None else nan,
    )


@dataclass(frozen=True, eq=False)
class Analysis:
    """2D stability and convergence analysis of one design on one true plant.

    Attributes
    ----------
    T : int
        Last sample index.
    filter_on : str
        Where the learning filter acts (:data:`FILTER_PLACEMENTS`).
    learning_filter : LearningFilter or None
        The design's learning filter.
    time : TimeDirection
        Within-batch poles.
    batch : BatchDirection
        Batch-to-batch figures.
    frequency : LearningGain
        Long-batch learning gain versus frequency.
    verdict : Verdict
        The answer.
    """

    T: int
    filter_on: str
    learning_filter: LearningFilter | None
    time: TimeDirection
    batch: BatchDirection
    frequency: LearningGain
    verdict: Verdict

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (complex numbers as ``[re, im]``, non-finite as ``None``).

        Returns
        -------
        dict of str to Any
            The verdict, and the time, batch and frequency figures.
        """
        b, t, f = self.batch, self.time, self.frequency

        def cx(z: np.ndarray) -> list[list[float]]:
            return [[_json(float(v.real)), _json(float(v.imag))] for v in np.asarray(z)]

        def fl(a: Any) -> Any:
            return None if a is None else [_json(float(v)) for v in np.asarray(a)]

        return {
            "verdict": self.verdict.to_dict(),
            "T": self.T,
            "learning_filter": None
            if self.learning_filter is None
            else ({**self.learning_filter.to_dict(), "filter_on": self.filter_on}),
            "time": {
                "poles": cx(t.poles),
                "radius": _json(t.radius),
                "stable": t.stable,
                "growth_over_batch": _json(t.growth),
                "characteristic": fl(t.characteristic),
            },
            "batch": {
                "spectral_radius": _json(b.spectral_radius),
                "spectral_radius_error": _json(b.spectral_radius_error),
                "eigenvalues": cx(b.eigenvalues[:20]),
                "norm": _json(b.norm),
                "transient_growth": _json(b.transient_growth),
                "peak_batch": b.peak_batch,
                "norm_growth": _json(b.norm_growth),
                "norms": fl(b.norms),
                "invisible_inputs": list(b.invisible_inputs),
                "invisible_eigenvalues": cx(b.invisible_eigenvalues),
                "unlearned_samples": list(b.unlearned),
                "uncontrollable_samples": list(b.uncontrollable),
                "input_drift": _json(b.input_drift),
                "predicted_sae": fl(b.predicted_sae),
                "sae_limit": _json(b.sae_limit) if b.sae_limit is not None else None,
                "error_limit": fl(b.error_limit),
            },
            "frequency": {
                "peak": _json(f.peak),
                "peak_frequency": _json(f.peak_frequency),
                "growing_bands": [list(band) for band in f.growing],
            },
        }


#: Exceptions of a numerical method (not of the input): they mark one grid point or plant.
_NUMERICAL = (NumericalError, np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError)


def _failed(exc: BaseException) -> Verdict:
    """The verdict of a plant or grid point whose analysis failed numerically."""
    nan = math.nan
    return Verdict(
        kind="failed",
        reason=f"the analysis failed numerically: {type(exc).__name__}: {exc}",
        time_radius=nan,
        spectral_radius=nan,
        spectral_radius_error=nan,
        norm=nan,
        transient_growth=nan,
        batches=0,
        norm_growth=nan,
        learning_gain_peak=nan,
        sae_limit=None,
        invisible_modes=0,
        input_drift=nan,
    )


def _count(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise DesignError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _analyze(
    law: _LawTerms,
    plant: Cascade,
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
    points: int = 1025,
) -> Analysis:
    T = ref.size - 1
    b = _build(law, plant, T, filter_on)
    time = _time(b.plant, T)
    batch = _batch(b, ref, _repeatable(d, plant, T), batches, transient, plant, time.stable)
    freq = _freq(law, b.plant, filter_on, points)
    return Analysis(
        T=T,
        filter_on=filter_on,
        learning_filter=law.filter,
        time=time,
        batch=batch,
        frequency=freq,
        verdict=_decide(time, batch, freq, batches),
    )


@one_blas_thread
def analyze(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 100,
    transient: bool = True,
) -> Analysis:
    """Analyse a design on a true plant: time direction, batch direction, frequencies.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        Solution 2 (with its learning filter, if any) or Solution 1.
    plant : Cascade
        The true plant (any orders, ``S >= 2`` stages).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        The repeatable equation errors, ``(S, T + 1)`` (the same in every batch), or one
        :class:`SignalSpec` per stage (its offset, sinusoids and one-row values; the
        noise and per-batch tables are not repeatable and are left out). Zero by default.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts (:data:`FILTER_PLACEMENTS`); ``"record"`` is what
        the controllers do.
    batches : int, optional
        ``K``: the transient ``max_k ||Φ^k||`` and the predicted SAE cover ``k = 1..K``.
    transient : bool, optional
        Compute the norms (the most expensive part, ``O(K T³)``); without them only the
        eigenvalues, the predicted SAE and the limit.

    Returns
    -------
    Analysis
        The figures and the verdict.
    """
    law, plant, ref = _prepare(design, plant, reference, observed)
    return _analyze(
        law, plant, ref, disturbances, filter_on, _count("batches", batches, 1), bool(transient)
    )


def verdict(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 100,
) -> Verdict:
    """Decide whether the learning converges, diverges in time or across batches.

    Decided in that order (docs/analysis.md): a within-batch pole outside the unit
    circle makes it diverge in time; one on it, or a spectral radius within rounding of
    1, is marginal; otherwise the spectral radius of ``Φ`` on its learning part decides.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The true plant.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors (see :func:`analyze`).
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts.
    batches : int, optional
        ``K`` of the transient growth.

    Returns
    -------
    Verdict
        With the figures behind it.
    """
    return analyze(
        design,
        plant,
        reference,
        disturbances,
        observed=observed,
        filter_on=filter_on,
        batches=batches,
    ).verdict


@one_blas_thread
def analyze_scenario(
    scenario: Any, solution: str, *, batches: int = 100, transient: bool = True
) -> Analysis:
    """Analyse one solution of a :class:`~cascade_ilc.scenarios.Scenario`.

    Its design (with the scenario's learning filter for Solution 2), true plant,
    reference and the repeatable part of its disturbances.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    solution : str
        A key of :data:`cascade_ilc.scenarios.SOLUTIONS`.
    batches : int, optional
        ``K`` of the transient growth and the predicted SAE.
    transient : bool, optional
        Compute the norms.

    Returns
    -------
    Analysis
        The analysis.
    """
    from .scenarios import make_design

    design = make_design(scenario, solution)
    observed = (0, scenario.stages - 1) if solution == "solution2-two-stage" else None
    return analyze(
        design,
        scenario.plant,
        scenario.reference,
        scenario.disturbances,
        observed=observed,
        batches=batches,
        transient=transient,
    )


# --- robustness -------------------------------------------------------------------------


def _free_coefficients(plant: Cascade) -> list[tuple[int, str, int]]:
    """(stage, "A" or "B", lag) of every coefficient that may be perturbed."""
    out = []
    for i, st in enumerate(plant.stages):
        out += [(i, "A", j) for j in range(1, st.A.size) if st.A[j] != 0.0]
        out += [(i, "B", j) for j in range(st.B.size) if st.B[j] != 0.0]
    return out


def _perturb(plant: Cascade, coefs: list, delta: np.ndarray) -> Cascade:
    A = [st.A.copy() for st in plant.stages]
    B = [st.B.copy() for st in plant.stages]
    for (i, which, j), x in zip(coefs, delta, strict=True):
        (A if which == "A" else B)[i][j] *= 1.0 + x
    return Cascade(
        tuple(SubProcess(a, b, st.name) for a, b, st in zip(A, B, plant.stages, strict=True))
    )


@one_blas_thread
def uncertainty_set(
    plant: Cascade, p: float, *, samples: int | None = None, seed: int = 0
) -> tuple[Cascade, ...]:
    """True plants around ``plant``: every coefficient times ``1 + p δ``, ``|δ| <= 1``.

    The coefficients perturbed are every ``a_j`` (``j >= 1``) and every non-zero ``b_j``
    of every stage (zeros stay zero, so delays and strict properness are kept).

    Given an :class:`~cascade_ilc.identification.Identification` instead,
    ``uncertainty_set(identification, count, seed=seed)`` draws ``count`` stable plants
    from its estimated covariance
    (:func:`~cascade_ilc.identification.plausible_plants`).

    Parameters
    ----------
    plant : Cascade or Identification
        The centre (usually the design model), or an identification.
    p : float
        Largest relative perturbation, ``>= 0`` (for an identification: the number of
        plants to draw).
    samples : int, optional
        Number of seeded Monte-Carlo draws (``δ`` uniform); when omitted, every vertex
        ``δ = ±1`` of the box (``2^m`` plants; ``m <= 12``).
    seed : int, optional
        Seed of the draws. The same seed gives the same directions ``δ`` for every
        ``p``, so that the sets are nested as ``p`` grows.

    Returns
    -------
    tuple of Cascade
        The nominal plant first, then the perturbed ones.
    """
    from .identification import Identification, plausible_plants

    if isinstance(plant, Identification):
        return plausible_plants(plant, p, seed=seed)
    plant = _check_plant(plant)
    pv = to_float_array("p", p, DesignError, "a number")
    if pv.ndim != 0 or not (np.isfinite(pv) and pv >= 0):
        raise DesignError(f"p must be a relative perturbation >= 0, got {p!r}")
    coefs = _free_coefficients(plant)
    m = len(coefs)
    if samples is None:
        if m > 12:
            raise DesignError(
                f"the plant has {m} coefficients: 2^{m} vertices are too many, give samples="
            )
        deltas = np.array(list(itertools.product((-1.0, 1.0), repeat=m)))
    else:
        count = _count("samples", samples, 1)
        deltas = np.random.default_rng(_count("seed", seed, 0)).uniform(-1.0, 1.0, (count, m))
    return (plant, *(_perturb(plant, coefs, float(pv) * dl) for dl in deltas))


@dataclass(frozen=True, eq=False)
class Robustness:
    """Worst case of every figure over a set of true plants.

    Attributes
    ----------
    verdicts : tuple of Verdict
        One per plant, in the order given; ``kind == "failed"`` where the analysis failed
        numerically (after the fallbacks), with the error as the reason.
    worst : dict
        Figure name to its worst value: ``time_radius``, ``spectral_radius``, ``norm``,
        ``transient_growth``, ``learning_gain_peak`` (largest), ``sae_limit`` (largest
        over the converging plants, ``inf`` if one does not converge).
    worst_plant : dict
        Figure name to the index of the plant where it is reached.
    converges : bool
        Every plant converges.
    """

    verdicts: tuple[Verdict, ...]
    worst: dict[str, float]
    worst_plant: dict[str, int]
    converges: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Returns
        -------
        dict of str to Any
            Worst figures, where they are reached, and the count of each verdict.
        """
        counts = {k: sum(v.kind == k for v in self.verdicts) for k in (*VERDICTS, "failed")}
        return {
            "plants": len(self.verdicts),
            "failed": [i for i, v in enumerate(self.verdicts) if v.kind == "failed"],
            "converges": self.converges,
            "verdict_counts": counts,
            "worst": {k: _json(v) for k, v in self.worst.items()},
            "worst_plant": dict(self.worst_plant),
        }


_FIGURES = ("time_radius", "spectral_radius", "norm", "transient_growth", "learning_gain_peak")


def _robust(
    law: _LawTerms,
    plants: Sequence[Cascade],
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
    executor: Any = None,
) -> Robustness:
    verdicts = map_chunked(
        executor, _plant_verdict, plants, law, ref, d, filter_on, batches, transient
    )
    worst, where = {}, {}
    for name in _FIGURES:
        vals = np.array([getattr(v, name) for v in verdicts], dtype=float)
        vals = np.where(np.isnan(vals), -np.inf, vals)
        i = int(np.argmax(vals))
        worst[name], where[name] = float(vals[i]), i
    saes = np.array([v.sae_limit if v.sae_limit is not None else np.inf for v in verdicts])
    i = int(np.argmax(saes))
    worst["sae_limit"], where["sae_limit"] = float(saes[i]), i
    ok = all(v.kind == "converges" for v in verdicts)
    return Robustness(verdicts=tuple(verdicts), worst=worst, worst_plant=where, converges=ok)


def _plant_verdict(
    plant: Cascade,
    law: _LawTerms,
    ref: np.ndarray,
    d: Any,
    filter_on: str,
    batches: int,
    transient: bool,
) -> Verdict:
    """The verdict on one plant (a plain function: what an executor's worker runs).

    Each plant on its own: a numerical failure marks it, the others go on.
    """
    plant = _check_plant(plant)
    try:
        return _analyze(law, plant, ref, d, filter_on, batches, transient, 257).verdict
    except _NUMERICAL as exc:
        return _failed(exc)


@one_blas_thread
def robustness(
    design: CascadeDesign | BaselineDesign,
    plants: Sequence[Cascade],
    reference: Any,
    disturbances: Any = None,
    *,
    observed: Sequence[int] | None = None,
    filter_on: str = "record",
    batches: int = 50,
    transient: bool = True,
    executor: Any = None,
) -> Robustness:
    """Analyse one design over a set of true plants and keep the worst of each figure.

    The law's parts (horizon matrix, feedback polynomials, filter matrix) are built
    once; each plant adds only its Markov parameters, its within-batch loop and the
    eigenvalues.

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plants : sequence of Cascade
        The true plants, e.g. from :func:`uncertainty_set`, or a list of one's own.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    filter_on : str, optional
        Where the learning filter acts.
    batches : int, optional
        ``K`` of the transient growth.
    transient : bool, optional
        Compute the norms (off: eigenvalues, limits and poles only, much faster).
    executor : concurrent.futures.Executor, optional
        Analyse the plants on it, in chunks (e.g. a ``ProcessPoolExecutor`` or a Dask
        ``Client.get_executor()``); the same numbers as without.

    Returns
    -------
    Robustness
        The worst case of every figure.
    """
    plants = list(plants) if isinstance(plants, Sequence) else []
    if not plants:
        raise DesignError("plants must be a non-empty sequence of Cascade")
    S = len(_check_plant(plants[0]).stages)
    law = _law_terms(design, observed, S)
    ref = as_reference(reference)
    return _robust(
        law, plants, ref, disturbances, filter_on, _count("batches", batches, 1), bool(transient),
        check_executor(executor),
    )  # fmt: skip


@one_blas_thread
def largest_perturbation(
    design: CascadeDesign | BaselineDesign,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    samples: int | None = 16,
    seed: int = 0,
    p_max: float = 1.0,
    tol: float = 1e-3,
    observed: Sequence[int] | None = None,
) -> float:
    """The largest ``p`` for which every plant of :func:`uncertainty_set` converges.

    Bisection on ``p`` over the nested sets ``uncertainty_set(plant, p, samples=...,
    seed=...)`` (eigenvalues only: no norms).

    Parameters
    ----------
    design : CascadeDesign or BaselineDesign
        The design.
    plant : Cascade
        The centre of the set (usually the design model).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    samples : int or None, optional
        Monte-Carlo draws per ``p`` (``None``: every vertex).
    seed : int, optional
        Seed of the draws.
    p_max : float, optional
        Upper end of the search.
    tol : float, optional
        Width of the final bracket.
    observed : sequence of int, optional
        Plant stage each design stage reads.

    Returns
    -------
    float
        ``p`` (``0.0`` if even the centre does not converge, ``p_max`` if all of
        ``[0, p_max]`` does).
    """
    law, plant, ref = _prepare(design, plant, reference, observed)
    hi = to_float_array("p_max", p_max, DesignError, "a number")
    tl = to_float_array("tol", tol, DesignError, "a number")
    if hi.ndim or tl.ndim or not (hi > 0 and tl > 0):
        raise DesignError(f"p_max and tol must be positive numbers, got {p_max!r}, {tol!r}")

    def ok(p: float) -> bool:
        plants = uncertainty_set(plant, p, samples=samples, seed=seed)
        try:
            return _robust(law, plants, ref, disturbances, "record", 1, False).converges
        except CascadeILCError:
            return False  # e.g. a perturbed plant's delay beyond T

    lo, hi = 0.0, float(hi)
    if not ok(0.0):
        return 0.0
    if ok(hi):
        return hi
    while hi - lo > float(tl):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


# --- choosing the learning filter ---------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FilterChoice:
    """The learning filter chosen over an uncertainty set.

    Attributes
    ----------
    learning_filter : LearningFilter or None
        The chosen filter (``None`` when no cut-off makes every plant converge).
    cutoffs : numpy.ndarray
        The cut-offs tried, increasing.
    spectral_radius : numpy.ndarray
        Worst spectral radius over the plants at each cut-off.
    sae_limit : numpy.ndarray
        Worst converged SAE over the plants at each cut-off (``inf`` where one does not
        converge, or not within the margin).
    design : CascadeDesign or None
        The design with the chosen filter.
    """

    learning_filter: LearningFilter | None
    cutoffs: np.ndarray
    spectral_radius: np.ndarray
    sae_limit: np.ndarray
    design: CascadeDesign | None


@one_blas_thread
def choose_filter(
    design: CascadeDesign,
    plants: Sequence[Cascade],
    reference: Any,
    disturbances: Any = None,
    *,
    cutoffs: Any = None,
    order: int = 2,
    margin: float = 0.02,
    observed: Sequence[int] | None = None,
    executor: Any = None,
) -> FilterChoice:
    """Choose the cut-off so that every plant converges with the smallest worst SAE limit.

    Every cut-off of the grid is analysed over all plants (eigenvalues and limits);
    among those where every plant converges with a spectral radius at most
    ``1 - margin`` (so that it settles in a reasonable number of batches: about
    ``14 / margin`` for a factor ``1e-6``), the one with the smallest worst-case SAE
    limit is kept. A lower cut-off filters more of what is learned: it makes the
    learning robust but leaves more error at the limit, so the best cut-off is usually
    just inside the converging region; the edge of that region next to the best grid
    point is then located by bisection and kept if better.

    Parameters
    ----------
    design : CascadeDesign
        Solution 2 (its own filter, if any, is replaced).
    plants : sequence of Cascade
        The uncertainty set (include the nominal plant).
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    cutoffs : array_like, optional
        Cut-offs to try, in ``(0, π)``; by default 20 log-spaced from ``0.02π`` to
        ``0.95π``.
    order : int, optional
        Order of the filters.
    margin : float, optional
        Required distance of the worst spectral radius from 1, in ``[0, 1)``.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    executor : concurrent.futures.Executor, optional
        Analyse the cut-offs of the grid on it (and the plants of each bisection step);
        the same numbers as without.

    Returns
    -------
    FilterChoice
        The filter and the figures of every cut-off tried.
    """
    if not isinstance(design, CascadeDesign):
        raise DesignError(
            f"the learning filter is an option of Solution 2: design must be a CascadeDesign, "
            f"got {type(design).__name__}"
        )
    plants = list(plants) if isinstance(plants, Sequence) else []
    if not plants:
        raise DesignError("plants must be a non-empty sequence of Cascade")
    ref = as_reference(reference)
    grid = (
        np.geomspace(0.02 * np.pi, 0.95 * np.pi, 20)
        if cutoffs is None
        else np.sort(to_float_array("cutoffs", cutoffs, DesignError, "frequencies").ravel())
    )
    if grid.size == 0:
        raise DesignError("cutoffs must hold at least one frequency")

    mg = to_float_array("margin", margin, DesignError, "a number")
    if mg.ndim or not 0.0 <= float(mg) < 1.0:
        raise DesignError(f"margin must be a number in [0, 1), got {margin!r}")

    executor = check_executor(executor)
    fixed = (design, order, observed, plants, ref, disturbances, float(mg))

    def evaluate(c: float) -> tuple[float, float]:
        return _filter_figures(c, *fixed, executor)

    rho, limit = np.array(map_chunked(executor, _filter_figures, grid, *fixed)).T.copy()
    best_c, best_sae = None, np.inf
    if np.any(np.isfinite(limit)):
        j = int(np.argmin(limit))
        best_c, best_sae = float(grid[j]), float(limit[j])
        if j + 1 < grid.size and not np.isfinite(limit[j + 1]):
            lo, hi = float(grid[j]), float(grid[j + 1])
            for _ in range(8):  # the converging edge above the best grid point
                mid = math.sqrt(lo * hi)
                s = evaluate(mid)[1]
                if np.isfinite(s):
                    lo = mid
                    if s < best_sae:
                        best_c, best_sae = mid, s
                else:
                    hi = mid
    chosen = LearningFilter(best_c, order) if best_c is not None else None
    return FilterChoice(
        learning_filter=chosen,
        cutoffs=frozen(grid),
        spectral_radius=frozen(rho),
        sae_limit=frozen(limit),
        design=replace(design, filter=chosen) if chosen is not None else None,
    )


def _filter_figures(
    c: float,
    design: CascadeDesign,
    order: int,
    observed: Sequence[int] | None,
    plants: Sequence[Cascade],
    ref: np.ndarray,
    disturbances: Any,
    margin: float,
    executor: Any = None,
) -> tuple[float, float]:
    """Worst spectral radius and SAE limit at one cut-off (``inf`` outside the margin)."""
    d = replace(design, filter=LearningFilter(float(c), order))
    law = _law_terms(d, observed, len(_check_plant(plants[0]).stages))
    rob = _robust(law, plants, ref, disturbances, "record", 1, False, executor)
    rho = rob.worst["spectral_radius"]
    ok = rob.converges and rho <= 1.0 - margin
    return rho, rob.worst["sae_limit"] if ok else np.inf


# --- tuning maps --------------------------------------------------------------------------

#: Parameters a tuning map may vary.
_TUNABLE = ("alpha", "beta", "gamma", "N", "M", "cutoff")


@dataclass(frozen=True, eq=False)
class TuningMap:
    """Verdict and figures over a grid of two design parameters.

    Attributes
    ----------
    x, y : str
        The parameters (``"alpha"``, ``"beta"``, ``"gamma"``, ``"N"``, ``"M"``,
        ``"cutoff"``); ``x`` varies along columns, ``y`` along rows.
    x_values, y_values : numpy.ndarray
        Their values.
    verdict : numpy.ndarray
        ``(len(y), len(x))`` of str: a :data:`VERDICTS` entry, ``"invalid"`` where no
        design exists (e.g. ``M > N``), or ``"failed"`` where the analysis failed
        numerically (after the fallbacks of the SVD).
    spectral_radius, transient_growth, sae_limit, time_radius : numpy.ndarray
        ``(len(y), len(x))`` floats (NaN where invalid; ``sae_limit`` NaN where it does
        not converge).
    failures : tuple of (float, float, str)
        ``(y value, x value, error)`` of every point that failed numerically.
    """

    x: str
    y: str
    x_values: np.ndarray
    y_values: np.ndarray
    verdict: np.ndarray
    spectral_radius: np.ndarray
    transient_growth: np.ndarray
    sae_limit: np.ndarray
    time_radius: np.ndarray
    failures: tuple[tuple[float, float, str], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready grids.

        Returns
        -------
        dict of str to Any
            Names, values and every grid as nested lists.
        """

        def grid(a: np.ndarray) -> list:
            return [[_json(float(v)) for v in row] for row in a]

        return {
            "x": self.x,
            "y": self.y,
            "x_values": [float(v) for v in self.x_values],
            "y_values": [float(v) for v in self.y_values],
            "verdict": self.verdict.tolist(),
            "spectral_radius": grid(self.spectral_radius),
            "transient_growth": grid(self.transient_growth),
            "sae_limit": grid(self.sae_limit),
            "time_radius": grid(self.time_radius),
            "failures": [list(f) for f in self.failures],
        }


def _tuning_point(
    point: tuple[tuple[str, float], tuple[str, float]],
    model: Cascade,
    plant: Cascade,
    ref: np.ndarray,
    disturbances: Any,
    weights: Weights,
    solution: str,
    learning_filter: LearningFilter | None,
    K: int,
    observed: Sequence[int] | None,
) -> tuple[str, float, float, float, float, str]:
    """Verdict, figures and failure message at one grid point.

    ``"invalid"`` and NaN where no design exists; ``"failed"``, NaN and the message where
    the analysis failed numerically (the other points go on).
    """
    params = {
        "N": weights.N,
        "M": weights.M,
        "alpha": weights.alpha,
        "beta": weights.beta,
        "gamma": weights.gamma,
    }
    cutoff = learning_filter.cutoff if learning_filter is not None else None
    for name, val in point:
        if name == "cutoff":
            cutoff = float(val)
        elif name in ("N", "M"):
            params[name] = round(val)
        else:
            params[name] = float(val)
    for name in ("alpha", "gamma", "beta"):  # a vector weight does not fit a new horizon
        size = params["M"] if name == "gamma" else params["N"]
        v = np.asarray(params[name])
        if v.ndim == 1 and v.size != size:
            params[name] = float(v[0]) if np.all(v == v[0]) else v
    try:
        if solution == "solution1":
            des = design_baseline(model, params["N"], params["M"], params["alpha"], params["gamma"])
        else:
            des = design_cascade(
                model, params["N"], params["M"], params["alpha"], params["beta"], params["gamma"]
            )
            if cutoff is not None:
                order = learning_filter.order if learning_filter is not None else 2
                des = replace(des, filter=LearningFilter(cutoff, order))
        law = _law_terms(des, observed, len(plant.stages))
    except CascadeILCError:
        return ("invalid", np.nan, np.nan, np.nan, np.nan, "")
    try:
        v = _analyze(law, plant, ref, disturbances, "record", K, True, 257).verdict
    except _NUMERICAL as exc:
        return ("failed", np.nan, np.nan, np.nan, np.nan, f"{type(exc).__name__}: {exc}")
    limit = v.sae_limit if v.sae_limit is not None else np.nan
    return (v.kind, v.spectral_radius, v.transient_growth, limit, v.time_radius, "")


@one_blas_thread
def tuning_map(
    model: Cascade,
    plant: Cascade,
    reference: Any,
    disturbances: Any = None,
    *,
    weights: Weights,
    x: tuple[str, Any],
    y: tuple[str, Any],
    solution: str = "solution2",
    learning_filter: LearningFilter | None = None,
    batches: int = 30,
    observed: Sequence[int] | None = None,
    executor: Any = None,
) -> TuningMap:
    """Verdict, spectral radius, transient growth and SAE limit over two parameters.

    Parameters
    ----------
    model : Cascade
        The design model.
    plant : Cascade
        The true plant.
    reference : array_like
        ``y_r(0..T)``.
    disturbances : array_like or sequence of SignalSpec, optional
        Repeatable equation errors.
    weights : Weights
        The design's settings; the two parameters are replaced at each grid point.
    x, y : tuple of (str, array_like)
        Parameter name and values along the columns and the rows. ``"N"`` and ``"M"``
        take integers; ``"cutoff"`` (Solution 2 only) is the learning filter's cut-off.
    solution : str, optional
        ``"solution2"`` (the cascade design) or ``"solution1"`` (the baseline).
    learning_filter : LearningFilter, optional
        Solution 2's filter at every grid point (its cut-off varies when ``"cutoff"`` is
        a parameter; order 2 when it is and no filter is given).
    batches : int, optional
        ``K`` of the transient growth.
    observed : sequence of int, optional
        Plant stage each design stage reads.
    executor : concurrent.futures.Executor, optional
        Analyse the grid points on it, in chunks; the same numbers as without.

    Returns
    -------
    TuningMap
        The grids.
    """
    if not isinstance(weights, Weights):
        raise DesignError(f"weights must be a Weights, got {type(weights).__name__}")
    if solution not in ("solution1", "solution2"):
        raise DesignError(f"solution must be 'solution1' or 'solution2', got {solution!r}")
    axes = []
    for what, arg in (("x", x), ("y", y)):
        if not (isinstance(arg, tuple) and len(arg) == 2 and arg[0] in _TUNABLE):
            raise DesignError(
                f"{what} must be (name, values) with name in {', '.join(_TUNABLE)}, got {arg!r}"
            )
        vals = to_float_array(f"{what} values", arg[1], DesignError, "numbers").ravel()
        if vals.size == 0:
            raise DesignError(f"{what} must give at least one value")
        if arg[0] == "cutoff" and solution != "solution2":
            raise DesignError("the learning filter (cutoff) is an option of Solution 2 only")
        axes.append((arg[0], vals))
    (xn, xv), (yn, yv) = axes
    if xn == yn:
        raise DesignError(f"x and y must be different parameters, got {xn!r} twice")
    shape = (yv.size, xv.size)
    ref = as_reference(reference)
    plant = _check_plant(plant)
    K = _count("batches", batches, 1)
    grid = [((xn, xval), (yn, yval)) for yval in yv for xval in xv]
    fixed = (model, plant, ref, disturbances, weights, solution, learning_filter, K, observed)
    figures = map_chunked(executor, _tuning_point, grid, *fixed)
    kinds = np.array([f[0] for f in figures], dtype=object).reshape(shape)
    values = np.array([f[1:5] for f in figures], dtype=float).T.reshape(4, *shape)
    out = dict(zip(("rho", "growth", "sae", "time"), values, strict=True))
    failures = [  # each point on its own: a numerical failure marks it, the map goes on
        (float(p[1][1]), float(p[0][1]), f[5]) for p, f in zip(grid, figures, strict=True) if f[5]
    ]
    return TuningMap(
        x=xn,
        y=yn,
        x_values=frozen(xv),
        y_values=frozen(yv),
        verdict=kinds,
        spectral_radius=frozen(out["rho"]),
        transient_growth=frozen(out["growth"]),
        sae_limit=frozen(out["sae"]),
        time_radius=frozen(out["time"]),
        failures=tuple(failures),
    )
