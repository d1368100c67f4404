"""The lifted map: one batch of the closed loop as an affine map ``X_k = Φ X_{k-1} + c_k``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from .._arrays import frozen, one_blas_thread, to_float_array
from ..controllers import as_reference
from ..design import BaselineDesign, CascadeDesign
from ..exceptions import SimulationError
from ..models import Cascade
from ._terms import (
    _causal,
    _check_plant,
    _disturbance_response,
    _law_terms,
    _LawTerms,
    _lfilter,
    _lower_toeplitz,
    _markov,
    _padd,
    _placement,
    _plant_terms,
    _PlantTerms,
    _window,
)

__all__ = ["LiftedMap", "lifted_map"]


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
    Q = law.learning_filter.matrix(T) if law.learning_filter is not None else None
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
        Solution 2 (its ``learning_filter`` included) or Solution 1.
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
