"""Constraints on the input, its rate and the intermediate variables: one small QP per sample.

The decision variable of the 2D law is the vector of the ``M`` moves
``v = ΔkΔt u(t .. t+M-1, k)`` (moves beyond ``M`` are zero, (27)). Every bound of
the control horizon is linear in ``v``:

- the input, from (34) applied ``j + 1`` times:
  ``u(t+j, k) = u(t+j, k-1) + Δk u(t-1, k) + v_0 + ... + v_min(j, M-1)``;
- its rate: ``Δt u(t+j, k) = Δt u(t+j, k-1) + v_j`` (``j < M``; beyond ``M`` the
  rate is the previous batch's and no move can change it);
- the output of stage ``i >= 1`` over its prediction window (25)-(27):
  ``y_i(., k) = y_i(., k-1) + Π_i G_{S-1,M} v + f_i`` with the free responses
  ``f_{S-1} = F_{S-1}``, ``f_i = G_i f_{i+1} + F_i``.

The cost (28) in ``v`` is ``½ v'Hv - v'H v*`` plus a constant, ``H`` the law's
Hessian and ``v*`` its unconstrained minimizer (:class:`~cascade_ilc.law.CollapsedLaw`),
so a constrained sample solves ``min ½ (v - v*)' H (v - v*)`` subject to ``A v <= b``:
a dense QP of ``M`` variables, solved by an exact active-set solver (DAQP by default)
through :mod:`qpsolvers`. When ``v*`` is feasible the solver is not called and the
closed-form move is applied unchanged.

When the bounds cannot all be met (an intermediate variable that no admissible input
can keep in range, a rate limit that cannot bring ``u`` back inside its bounds),
they are given up in a fixed order, and the sample's :class:`ConstraintStatus` says
which: first the output bounds, then the rate bounds; if even the input bounds over
the horizon are infeasible, the closed-form ``u(t)`` is clipped to its bounds at
``t``. A batch never stops for an infeasible sample.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._arrays import frozen, integer, to_float_array
from .exceptions import DesignError

__all__ = ["Bounds", "ConstrainedMove", "ConstraintStatus", "Constraints"]

#: Primal feasibility tolerance handed to the solver, and accepted on its answer.
TOLERANCE = 1e-10


class ConstraintStatus(enum.IntEnum):
    """How the move of one sample was obtained (stored per sample as an ``int8``).

    Attributes
    ----------
    FREE : int
        0: the closed-form move meets every bound (or there are none); no QP solved.
    SOLVED : int
        1: the QP with every bound was solved.
    OUTPUTS_DROPPED : int
        2: infeasible with the output bounds; solved (or closed form) without them.
    RATE_DROPPED : int
        3: infeasible with the rate bounds too; only the input bounds were kept.
    CLIPPED : int
        4: even the input bounds over the horizon were infeasible; the closed-form
        ``u(t)`` was clipped to its bounds at ``t``.
    """

    FREE = 0
    SOLVED = 1
    OUTPUTS_DROPPED = 2
    RATE_DROPPED = 3
    CLIPPED = 4


def _bound(name: str, value: Any, default: float) -> np.ndarray:
    what = "a number or a sequence of T + 1 numbers (one per sample)"
    arr = to_float_array(name, default if value is None else value, DesignError, what)
    if arr.ndim > 1 or arr.size == 0:
        raise DesignError(f"{name} must be {what}, got shape {arr.shape}")
    if np.any(np.isnan(arr)):
        raise DesignError(f"{name} must not be NaN (use ±inf for no bound), got {arr.tolist()}")
    return frozen(arr)


@dataclass(frozen=True, eq=False)
class Bounds:
    """Lower and upper bounds of one signal, constant or one value per sample.

    Parameters
    ----------
    lower, upper : float or array_like, optional
        A number, or ``T + 1`` numbers for ``t = 0..T`` (checked against the
        reference when a controller is built). ``-inf`` / ``inf`` (the defaults)
        mean no bound; ``lower <= upper`` everywhere.
    """

    lower: Any = -np.inf
    upper: Any = np.inf

    def __post_init__(self) -> None:
        lo, hi = _bound("lower", self.lower, -np.inf), _bound("upper", self.upper, np.inf)
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise DesignError(
                f"bounds must allow some value: lower = {lo.tolist()}, upper = {hi.tolist()}"
            )
        try:
            ok = np.all(np.broadcast_arrays(lo, hi)[0] <= hi)
        except ValueError:
            raise DesignError(
                f"lower and upper must have the same length, got {lo.size} and {hi.size}"
            ) from None
        if not ok:
            bad = int(np.argmax(np.broadcast_to(lo, np.broadcast(lo, hi).shape) > hi))
            raise DesignError(
                f"lower must be <= upper at every sample, got lower > upper at index {bad}"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    def over(self, T: int, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The bounds as two arrays over ``t = 0..T``.

        Parameters
        ----------
        T : int
            Last sample index.
        name : str
            The signal, for the message.

        Returns
        -------
        tuple of numpy.ndarray
            ``(lower, upper)``, each of length ``T + 1``.
        """
        out = []
        for side in (self.lower, self.upper):
            if side.ndim == 1 and side.size != T + 1:
                raise DesignError(
                    f"bounds of {name} have {side.size} values, expected one number or "
                    f"T + 1 = {T + 1} (one per sample)"
                )
            out.append(np.broadcast_to(side, (T + 1,)))
        return out[0], out[1]


@dataclass(frozen=True, eq=False)
class Constraints:
    """Bounds on ``u``, on ``Δt u`` and on intermediate variables, over a horizon.

    Parameters
    ----------
    u : Bounds, optional
        Bounds on the input ``u(t)`` (valve opening).
    rate : Bounds, optional
        Bounds on ``Δt u(t) = u(t) - u(t-1)`` (``u(-1) = 0``: a batch starts from rest).
    outputs : mapping of int to Bounds, optional
        Bounds on the output ``y_i`` of stage ``i``, ``1 <= i <= S - 1``: the
        intermediate variables (``{1: Bounds(...)}`` bounds the hydraulic pressure
        ``y1`` of a two-stage cascade). Solution 2 only: Solution 1 has no model of
        them. Stored as a sorted tuple of ``(i, Bounds)`` pairs.
    horizon : int, optional
        Number of future samples bounded, from ``t`` for ``u`` and ``Δt u`` and from
        the first predicted sample for the outputs (``y_i(t+1)``, or ``y_{S-1}(t)``
        for the innermost); the control horizon ``M`` when omitted; at most ``N``.
        Samples beyond ``T`` are never bounded.
    solver : str, optional
        A :mod:`qpsolvers` solver name (default ``"daqp"``, an exact dual
        active-set method).
    """

    u: Bounds | None = None
    rate: Bounds | None = None
    outputs: Any = field(default_factory=dict)
    horizon: int | None = None
    solver: str = "daqp"

    def __post_init__(self) -> None:
        for name in ("u", "rate"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Bounds):
                raise DesignError(f"{name} must be Bounds or None, got {type(value).__name__}")
        raw = self.outputs
        if isinstance(raw, Mapping):
            raw = list(raw.items())
        pairs = []
        for item in raw if isinstance(raw, list | tuple) else [None]:
            if not (isinstance(item, tuple | list) and len(item) == 2):
                raise DesignError(f"outputs must map stage indices to Bounds, got {self.outputs!r}")
            i, b = item
            if isinstance(i, bool) or not isinstance(i, int | np.integer) or i < 1:
                raise DesignError(
                    f"outputs keys must be stage indices >= 1 (the intermediate variables "
                    f"y1..y(S-1); y0 is the tracked output), got {i!r}"
                )
            if not isinstance(b, Bounds):
                raise DesignError(f"outputs[{i}] must be Bounds, got {type(b).__name__}")
            pairs.append((int(i), b))
        if len({i for i, _ in pairs}) != len(pairs):
            raise DesignError(f"outputs names a stage twice: {[i for i, _ in pairs]}")
        object.__setattr__(self, "outputs", tuple(sorted(pairs, key=lambda p: p[0])))
        h = self.horizon
        if h is not None:
            integer("horizon", h, DesignError, minimum=1, what="or None")
        import qpsolvers  # here: importing cascade_ilc does not pay for it

        if self.solver not in qpsolvers.available_solvers:
            raise DesignError(
                f"solver must be one of the installed QP solvers "
                f"{sorted(qpsolvers.available_solvers)}, got {self.solver!r}"
            )

    @property
    def empty(self) -> bool:
        """Whether no bound is given at all."""
        return self.u is None and self.rate is None and not self.outputs

    def keep_outputs(self, stages: Sequence[int] = ()) -> Constraints:
        """The same constraints with output bounds on ``stages`` only.

        ``keep_outputs()`` keeps the input and rate bounds alone: what Solution 1, which
        has no model of the intermediate variables, can use.

        Parameters
        ----------
        stages : sequence of int, optional
            Stages whose output bounds are kept (the others are dropped).

        Returns
        -------
        Constraints
            ``u``, ``rate``, ``horizon`` and ``solver`` of this one, and the kept bounds.
        """
        outputs = {i: b for i, b in self.outputs if i in stages}
        return Constraints(
            u=self.u, rate=self.rate, outputs=outputs, horizon=self.horizon, solver=self.solver
        )


@dataclass(frozen=True, eq=False)
class _Group:
    """Rows ``P v`` of one bounded signal over the horizon, at times ``t + offset + l``."""

    name: str
    level: int  # 0 outputs, 1 rate, 2 input: dropped in this order when infeasible
    offset: int
    P: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


class ConstrainedMove:
    """The per-sample QP of one controller: rows built once, right-hand sides per sample.

    Parameters
    ----------
    constraints : Constraints
        What to bound.
    design : CascadeDesign or BaselineDesign
        The law: its Hessian and, for output bounds, its predictors.
    T : int
        Last sample index of a batch.
    observed : sequence of int, optional
        The process stage each design stage reads (every stage by default); output
        bounds name process stages, which must be observed.
    """

    def __init__(self, constraints: Constraints, design: Any, T: int, observed: Any = None):
        law = design.law
        M, N = law.M, law.N
        h = M if constraints.horizon is None else constraints.horizon
        if h > N:
            raise DesignError(f"horizon must be <= N = {N} (prediction horizon), got {h}")
        self.constraints = constraints
        self.horizon = h
        self.hessian = np.array(law.hessian)  # the solver needs a writable buffer
        groups = []
        if constraints.u is not None:
            L = np.tril(np.ones((h, M)))  # u(t+j) = base_j + v_0 + ... + v_min(j, M-1)
            groups.append(_Group("u", 2, 0, L, *constraints.u.over(T, "u")))
        if constraints.rate is not None:
            Ir = np.eye(min(h, M), M)  # Δt u(t+j) = Δt u(t+j, k-1) + v_j, j < M
            groups.append(_Group("rate", 1, 0, Ir, *constraints.rate.over(T, "rate")))
        preds = design.predictors
        rows = tuple(range(len(preds))) if observed is None else tuple(observed)
        if constraints.outputs and not hasattr(design, "Pi"):
            raise DesignError(
                "output bounds need the cascade's model of the intermediate variables: "
                "Solution 1 (non-cascade) has none; give it u and rate bounds only"
            )
        lowest = None
        for i, b in constraints.outputs:
            if i not in rows:
                raise DesignError(
                    f"outputs names stage {i}, but the design models process stages "
                    f"{list(rows)} (intermediate variables {list(rows[1:])})"
                )
            j = rows.index(i)  # the design stage that models process stage i
            lowest = j if lowest is None else min(lowest, j)
            P = (design.Pi[j] @ design.G1M)[:h]  # (25)-(27): Δk ŷ_j = Π_j G_{S-1,M} v + f_j
            groups.append(_Group(f"y{i}", 0, preds[j].shift, P, *b.over(T, f"y{i}")))
        self.groups = tuple(groups)
        #: The outermost design stage with bounded output (``None`` without output bounds).
        self.lowest_output = lowest
        rows = [np.vstack([g.P, -g.P]) for g in groups]
        self._A = np.vstack(rows) if rows else np.zeros((0, M))
        self._level = np.concatenate([np.full(2 * g.P.shape[0], g.level) for g in groups] or [[]])
        # Row r reads  sign_r * (signal at t + offset_r) <= bound_r(t + offset_r): the
        # upper bound (sign +1) or minus the lower bound (sign -1). table[t, r] is that
        # bound at sample t, +inf where there is none or the time is beyond T.
        signs, columns = [], []
        for g in groups:
            n = g.P.shape[0]
            for sign, side in ((1.0, g.upper), (-1.0, -g.lower)):
                signs.append(np.full(n, sign))
                times = np.arange(T + 1)[:, None] + g.offset + np.arange(n)[None, :]
                col = np.full(times.shape, np.inf)
                inside = times <= T
                col[inside] = side[times[inside]]
                columns.append(col)
        self._sign = np.concatenate(signs) if signs else np.zeros(0)
        self._table = np.hstack(columns) if columns else np.zeros((T + 1, 0))

    def rhs(self, t: int, bases: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Right-hand sides ``b`` of ``A v <= b`` at ``t``, and which rows apply.

        Parameters
        ----------
        t : int
            Sample index.
        bases : mapping of str to numpy.ndarray
            For every group (``"u"``, ``"rate"``, ``"y1"``, ...), the signal over the
            horizon when ``v = 0``, at least one value per row of the group.

        Returns
        -------
        tuple of numpy.ndarray
            ``b`` for every row, and a mask of the rows that apply (finite bound,
            time within the batch).
        """
        parts = []
        for g in self.groups:
            base = bases[g.name][: g.P.shape[0]]
            parts += [base, base]
        if not parts:
            return np.zeros(0), np.zeros(0, dtype=bool)
        with np.errstate(invalid="ignore", over="ignore"):
            b = self._table[t] - self._sign * np.concatenate(parts)
        return b, np.isfinite(b)

    def solve(
        self, t: int, v_star: np.ndarray, bases: Mapping[str, np.ndarray]
    ) -> tuple[np.ndarray | None, ConstraintStatus]:
        """The constrained moves at ``t``.

        Parameters
        ----------
        t : int
            Sample index.
        v_star : numpy.ndarray
            The unconstrained optimum (closed-form moves), length ``M``.
        bases : mapping of str to numpy.ndarray
            See :meth:`rhs`.

        Returns
        -------
        tuple
            ``(v, status)``: ``v`` is ``None`` when the closed form is kept
            (``FREE``, or feasible once bounds were dropped) or must be clipped
            (``CLIPPED``); otherwise the QP's moves.
        """
        if not np.all(np.isfinite(v_star)):
            return None, ConstraintStatus.CLIPPED  # no QP on an overflowed optimum
        b_all, mask = self.rhs(t, bases)
        slack = b_all - self._A @ v_star  # >= 0 on every row the closed form meets
        if np.all((slack >= 0) | ~mask):
            return None, ConstraintStatus.FREE  # the common case: no solver
        previous = mask
        for level, status in (
            (0, ConstraintStatus.SOLVED),
            (1, ConstraintStatus.OUTPUTS_DROPPED),
            (2, ConstraintStatus.RATE_DROPPED),
        ):
            keep = mask & (self._level >= level)
            if level and np.array_equal(keep, previous):
                continue  # nothing dropped at this level: the same, infeasible problem
            previous = keep
            if level and np.all(slack[keep] >= 0):
                return None, status  # the closed form meets what is left
            v = self._qp(v_star, self._A[keep], b_all[keep])
            if v is not None:
                return v, status
        return None, ConstraintStatus.CLIPPED

    def _qp(self, v_star: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """``min ½ v'Hv - v'H v*`` s.t. ``A v <= b``; ``None`` if infeasible."""
        H = self.hessian
        if self.constraints.solver == "daqp":
            v = _daqp(H, -(H @ v_star), A, b)
        else:
            import qpsolvers

            try:
                v = qpsolvers.solve_qp(H, -(H @ v_star), A, b, solver=self.constraints.solver)
            except (qpsolvers.QPError, ValueError, ArithmeticError):
                return None  # a solver's failure is an infeasible sample, never a crash
        if v is None or not np.all(np.isfinite(v)):
            return None
        scale = 1.0 + np.abs(b)
        return v if np.all(A @ v - b <= 10 * TOLERANCE * scale) else None

    def clip(self, t: int, u: float) -> float:
        """``u(t)`` clipped to its bounds at ``t`` (the last resort, ``CLIPPED``).

        Parameters
        ----------
        t : int
            Sample index.
        u : float
            The closed-form input.

        Returns
        -------
        float
            ``u`` within the input bounds at ``t`` (unchanged without input bounds).
        """
        for g in self.groups:
            if g.name == "u":
                return float(min(max(u, g.lower[t]), g.upper[t]))
        return u


def _daqp(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """``min ½ v'Hv + f'v`` s.t. ``A v <= b`` by DAQP directly (``None`` if it finds none).

    The call :mod:`qpsolvers` makes for ``solver="daqp"`` (lower bounds ``-1e30``, every
    row an inequality), without its problem checks and copies, which cost several times
    the solve of these few-variable problems.
    """
    import daqp

    try:
        x, _, exitflag, _ = daqp.solve(
            H, f, A, b, np.full(b.size, -1e30), np.zeros(b.size, dtype=np.intc),
            primal_tol=TOLERANCE,
        )  # fmt: skip
    except (ValueError, ArithmeticError, TypeError):
        return None  # a solver's failure is an infeasible sample, never a crash
    return x if exitflag > 0 else None
