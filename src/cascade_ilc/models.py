"""CARMA sub-processes and their cascade, section 2.1 of the paper.

A sub-process is ``A(q^-1) y(t) = B(q^-1) x(t) + d(t)`` with coefficients indexed by
lag: ``A = [1, a_1, ..., a_n]`` (monic, (3), (5)) and ``B = [b_0, b_1, ..., b_m]``
((4), (6)). A cascade chains sub-processes in series, outermost first: the input of
stage ``i`` is the output of stage ``i + 1`` and the innermost stage is driven by the
manipulated input ``u``. Every stage but the innermost is strictly proper
(``b_0 = 0``, (4)), so its output at ``t`` depends on its input up to ``t - 1`` only.
"""

from __future__ import annotations

import itertools
import reprlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._arrays import finite_number, frozen, to_float_array
from .exceptions import ModelError

__all__ = ["Cascade", "SubProcess", "as_coefficients", "fmt_number"]


def fmt_number(x: float) -> str:
    """Shortest exact decimal form of ``x`` for messages: ``2``, ``0.3``, ``1.000000001``.

    Parameters
    ----------
    x : float
        The number to write (an int, a float or a numpy real).

    Returns
    -------
    str
        Positional notation with no trailing zeros or point, as short as possible while
        still reading back as ``float(x)`` exactly.
    """
    if isinstance(x, bool | np.bool_) or not isinstance(x, int | float | np.integer | np.floating):
        raise ModelError(f"x must be a real number, got {reprlib.repr(x)}")
    try:
        value = float(x)
    except OverflowError:
        return str(x)  # an integer beyond the float range, exactly
    return np.format_float_positional(value, trim="-")


def as_coefficients(name: str, value: Any, *, error: type[Exception] = ModelError) -> np.ndarray:
    """Return ``value`` as a read-only, finite, non-empty 1-D float array.

    Parameters
    ----------
    name : str
        Name of the argument, used in error messages.
    value : array_like
        Coefficients indexed by lag.
    error : type of Exception, optional
        Exception class raised on bad input.

    Returns
    -------
    numpy.ndarray
        A copy of ``value`` that cannot be written.
    """
    arr = to_float_array(name, value, error, "a sequence of numbers")
    if arr.ndim != 1:
        raise error(f"{name} must be one-dimensional (coefficients by lag), got shape {arr.shape}")
    if arr.size == 0:
        raise error(f"{name} must have at least one coefficient, got none")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} must have finite coefficients, got {arr.tolist()}")
    return frozen(arr)


@dataclass(frozen=True, eq=False)
class SubProcess:
    """One CARMA sub-process ``A(q^-1) y(t) = B(q^-1) x(t) + d(t)``, (1)-(6).

    Parameters
    ----------
    A : array_like
        Output polynomial by lag, ``[1, a_1, ..., a_n]``; must be monic.
    B : array_like
        Input polynomial by lag, ``[b_0, b_1, ..., b_m]``; not all zero.
    name : str, optional
        Label used in messages and figures.

    Raises
    ------
    ModelError
        If ``A`` is not monic, a coefficient is not finite, or ``B`` is all zero.
    """

    A: np.ndarray
    B: np.ndarray
    name: str = "sub-process"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ModelError(f"name must be a string, got {type(self.name).__name__}")
        a = as_coefficients(f"{self.name}: A", self.A)
        b = as_coefficients(f"{self.name}: B", self.B)
        if a[0] != 1.0:
            raise ModelError(
                f"{self.name}: A must be monic: its lag-0 coefficient is "
                f"{fmt_number(a[0])}, expected 1"
            )
        if not np.any(b != 0.0):
            raise ModelError(
                f"{self.name}: B must have a non-zero coefficient, got {b.tolist()}: "
                "the output would not depend on the input"
            )
        object.__setattr__(self, "A", a)
        object.__setattr__(self, "B", b)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SubProcess):
            return NotImplemented
        return (self.A.tolist(), self.B.tolist(), self.name) == (
            other.A.tolist(),
            other.B.tolist(),
            other.name,
        )

    def __hash__(self) -> int:
        return hash((tuple(self.A.tolist()), tuple(self.B.tolist()), self.name))

    @property
    def n(self) -> int:
        """Order of ``A`` (number of lags)."""
        return self.A.size - 1

    @property
    def m(self) -> int:
        """Order of ``B`` (largest lag)."""
        return self.B.size - 1

    @property
    def strictly_proper(self) -> bool:
        """Whether ``b_0 = 0``, so that ``y(t)`` depends on ``x`` up to ``t - 1`` only."""
        return self.B[0] == 0.0

    def output(self, y_past: np.ndarray, x_recent: np.ndarray, d: float = 0.0) -> float:
        """One sample of the difference equation, solved for ``y(t)``.

        Parameters
        ----------
        y_past : numpy.ndarray
            ``[y(t-1), y(t-2), ..., y(t-n)]``, newest first (length ``n``).
        x_recent : numpy.ndarray
            ``[x(t), x(t-1), ..., x(t-m)]``, newest first (length ``m + 1``). For a
            strictly proper sub-process ``x(t)`` is multiplied by 0 and may be anything
            finite.
        d : float, optional
            Disturbance ``d(t)`` (an equation error).

        Returns
        -------
        float
            ``y(t) = -sum_j a_j y(t-j) + sum_j b_j x(t-j) + d(t)``.

        Raises
        ------
        ModelError
            On windows of the wrong length or non-finite values, or if ``y(t)``
            overflows.
        """
        windows = [
            to_float_array(f"{self.name}: {name}", value, ModelError, "a sequence of numbers")
            for name, value in (("y_past", y_past), ("x_recent", x_recent))
        ]
        if windows[0].shape != (self.n,) or windows[1].shape != (self.m + 1,):
            raise ModelError(
                f"{self.name}: output() needs {self.n} past outputs and {self.m + 1} recent "
                f"inputs, got shapes {windows[0].shape} and {windows[1].shape}"
            )
        if not all(np.all(np.isfinite(w)) for w in windows):
            raise ModelError(
                f"{self.name}: output() needs finite values, got y_past = "
                f"{reprlib.repr(windows[0].tolist())}, "
                f"x_recent = {reprlib.repr(windows[1].tolist())}"
            )
        y = self._output(*windows, finite_number(f"{self.name}: d", d, ModelError))
        if not np.isfinite(y):
            raise ModelError(f"{self.name}: output() overflows: y(t) = {y}")
        return y

    def _output(self, y_past: np.ndarray, x_recent: np.ndarray, d: float) -> float:
        """:meth:`output` without the checks (the plant's hot path); may overflow to inf."""
        with np.errstate(over="ignore", invalid="ignore"):
            return float(-self.A[1:] @ y_past + self.B @ x_recent + d)

    def steady_state_gain(self) -> float:
        """Return ``B(1) / A(1)``, signed ``inf`` when ``A`` has a root at 1.

        Returns
        -------
        float
            ``sum_j b_j / sum_j a_j``: the ratio ``y / x`` at a steady state of the
            difference equation with ``d = 0``; ``+inf`` or ``-inf`` (the sign of
            ``B(1)``) when ``sum_j a_j = 0`` (an integrator).

        Raises
        ------
        ModelError
            When ``A`` and ``B`` both have a root at 1 (the ratio is 0 / 0).
        """
        a1, b1 = float(self.A.sum()), float(self.B.sum())
        if a1 != 0.0:
            return b1 / a1
        if b1 == 0.0:
            raise ModelError(f"{self.name}: A(1) = B(1) = 0, the steady-state gain is 0 / 0")
        return float(np.copysign(np.inf, b1))

    def to_transfer_function(self, dt: float | bool = True) -> Any:
        """Convert to a discrete ``control.TransferFunction`` (needs python-control).

        Parameters
        ----------
        dt : float or True, optional
            Sampling time handed to python-control (``True``: unspecified).

        Returns
        -------
        control.TransferFunction
            ``B(z^-1) / A(z^-1)`` written in positive powers of ``z``.
        """
        if dt is not True:
            dt = finite_number("dt", dt, ModelError)
            if dt <= 0:
                raise ModelError(
                    f"dt must be True (unspecified) or a positive sampling time, got {dt!r}: "
                    "the model is discrete"
                )
        control = _import_control()
        length = max(self.A.size, self.B.size)
        num = np.zeros(length)
        den = np.zeros(length)
        num[: self.B.size] = self.B
        den[: self.A.size] = self.A
        return control.tf(num, den, dt)

    @classmethod
    def from_transfer_function(cls, tf: Any, name: str = "sub-process") -> SubProcess:
        """Build a sub-process from a discrete SISO ``control.TransferFunction``.

        Parameters
        ----------
        tf : control.TransferFunction
            Discrete, single-input single-output, proper.
        name : str, optional
            Label of the new sub-process.

        Returns
        -------
        SubProcess
            The same model with coefficients by lag, ``A`` normalized to be monic.

        Raises
        ------
        ModelError
            If ``tf`` is continuous, not SISO, or improper.
        """
        control = _import_control()
        if not isinstance(tf, control.TransferFunction):
            raise ModelError(
                f"{name}: tf must be a control.TransferFunction, got {type(tf).__name__}"
            )
        if getattr(tf, "ninputs", 1) != 1 or getattr(tf, "noutputs", 1) != 1:
            raise ModelError(
                f"{name}: transfer function must be SISO, got {tf.noutputs}x{tf.ninputs}"
            )
        if not tf.isdtime(strict=True):
            raise ModelError(f"{name}: transfer function must be discrete-time, got dt={tf.dt!r}")
        num = np.trim_zeros(np.atleast_1d(np.asarray(tf.num[0][0], dtype=float)), "f")
        den = np.trim_zeros(np.atleast_1d(np.asarray(tf.den[0][0], dtype=float)), "f")
        if num.size > den.size:
            raise ModelError(
                f"{name}: transfer function must be proper: numerator degree {num.size - 1} "
                f"exceeds denominator degree {den.size - 1}"
            )
        # Dividing by z^deg(den) turns descending powers of z into ascending lags; zero
        # coefficients at the highest lags carry no dynamics and are dropped.
        b = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
        a = np.trim_zeros(den / den[0], "b")
        return cls(A=a, B=np.trim_zeros(b, "b") if np.any(b) else np.zeros(1), name=name)


def _import_control() -> Any:
    try:
        import control
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "python-control is needed for transfer-function conversion: "
            "pip install 'cascade-ilc[control]'"
        ) from exc
    return control


@dataclass(frozen=True)
class Cascade:
    """Sub-processes in series, outermost first, (1)-(2).

    ``stages[0]`` is the outer sub-process (output ``y0``, e.g. cavity pressure),
    ``stages[-1]`` the inner one, driven by the input ``u`` (e.g. valve opening).

    Parameters
    ----------
    stages : sequence of SubProcess
        At least two; every stage but the innermost must be strictly proper (4).

    Raises
    ------
    ModelError
        If there are fewer than two stages or an outer stage is not strictly proper.
    """

    stages: tuple[SubProcess, ...]

    def __post_init__(self) -> None:
        stages = tuple(self.stages) if isinstance(self.stages, Sequence) else self.stages
        if not isinstance(stages, tuple) or not all(isinstance(s, SubProcess) for s in stages):
            raise ModelError(f"stages must be a sequence of SubProcess, got {self.stages!r}")
        if len(stages) < 2:
            raise ModelError(f"a cascade needs at least 2 stages, got {len(stages)}")
        for i, stage in enumerate(stages[:-1]):
            if not stage.strictly_proper:
                raise ModelError(
                    f"B{i} ({stage.name}) must be strictly proper: its lag-0 coefficient is "
                    f"{fmt_number(stage.B[0])}, expected 0 (an outer sub-process responds to "
                    "its input one sample late, (4))"
                )
        object.__setattr__(self, "stages", stages)

    def __getstate__(self) -> dict:
        """Pickled without the engine's arrays kept on it (``engine._flat``, made on demand)."""
        return {k: v for k, v in self.__dict__.items() if k != "_flat"}

    @classmethod
    def of(cls, outer: SubProcess, inner: SubProcess) -> Cascade:
        """Two-stage cascade, the paper's case: outer (1) driven by inner (2).

        Parameters
        ----------
        outer : SubProcess
            Outer sub-process (1), output ``y0`` driven by ``y1``; must be strictly
            proper (4).
        inner : SubProcess
            Inner sub-process (2), output ``y1`` driven by the input ``u``.

        Returns
        -------
        Cascade
            ``Cascade((outer, inner))``.

        Raises
        ------
        ModelError
            If ``outer`` is not strictly proper or a stage is not a :class:`SubProcess`.
        """
        return cls((outer, inner))

    @property
    def outer(self) -> SubProcess:
        """The outermost sub-process (output ``y0``)."""
        return self.stages[0]

    @property
    def inner(self) -> SubProcess:
        """The innermost sub-process (input ``u``)."""
        return self.stages[-1]

    def series(self) -> SubProcess:
        """The input-output model of the whole chain, (48): ``A = prod A_i``, ``B = prod B_i``.

        Returns
        -------
        SubProcess
            The model from ``u`` to ``y0`` named ``"series model"``, with ``A`` and ``B``
            the products of the stages' polynomials (disturbances left out); for the
            design models (46)-(47) it is (48).
        """
        return _product(self.stages, "series model")

    def observed(self, keep: Sequence[int]) -> Cascade:
        """The chain as seen when only the outputs of the stages ``keep`` are measured.

        Unmeasured stages merge with the measured stage above them, by the series
        product of (48): for ``keep = (0, S-1)`` of a three-stage chain, the outer
        stage of the result is stage 0 times stage 1, its inner stage is stage 2.

        Parameters
        ----------
        keep : sequence of int
            Increasing stage indices, starting with 0 and ending with ``S - 1``, at least
            two of them.

        Returns
        -------
        Cascade
            ``len(keep)`` stages; ``self`` when every stage is kept.

        Raises
        ------
        ModelError
            If ``keep`` is not such a sequence.
        """
        S = len(self.stages)
        try:
            idx = [int(i) for i in keep] if not isinstance(keep, str | bytes) else []
        except (TypeError, ValueError):
            idx = []
        ok = len(idx) >= 2 and idx[0] == 0 and idx[-1] == S - 1
        if not ok or any(b <= a for a, b in itertools.pairwise(idx)):
            raise ModelError(
                f"keep must list increasing stage indices from 0 to {S - 1} (at least two), "
                f"got {keep!r}"
            )
        if len(idx) == S:
            return self
        bounds = [*idx[:-1], S - 1, S]
        groups = [self.stages[bounds[i] : bounds[i + 1]] for i in range(len(idx))]
        return Cascade(
            tuple(
                g[0] if len(g) == 1 else _product(g, " * ".join(s.name for s in g)) for g in groups
            )
        )


def _product(stages: Sequence[SubProcess], name: str) -> SubProcess:
    """Series product of stages, (48): ``A = prod A_i``, ``B = prod B_i``."""
    a = np.ones(1)
    b = np.ones(1)
    for stage in stages:
        a = np.convolve(a, stage.A)
        b = np.convolve(b, stage.B)
    return SubProcess(A=a, B=b, name=name)
