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
so a constrained sample solves ``min ½ (v - v*)' H (v - v*)`` subject to
``lo <= P v <= hi`` (one row per bounded quantity): a dense QP of ``M`` variables,
solved by an exact active-set solver (DAQP by default, called directly: through its C
API on a buffer that holds ``H`` and ``P``, or its own workspace, ``_Workspace``; any
other through :mod:`qpsolvers`).
When ``v*`` is feasible the solver is not called and the closed-form move is applied
unchanged. Everything that depends only on the design and horizon is built once
(:class:`ConstrainedMove`), so that checking the bounds costs a sample a few float sums
and a solve writes only the linear term ``-H v*`` and the bounds.

When the bounds cannot all be met (an intermediate variable that no admissible input
can keep in range, a rate limit that cannot bring ``u`` back inside its bounds),
they are given up in a fixed order, and the sample's :class:`ConstraintStatus` says
which: first the output bounds, then the rate bounds; if even the input bounds over
the horizon are infeasible, the closed-form ``u(t)`` is clipped to its bounds at
``t``. A batch never stops for an infeasible sample.
"""

from __future__ import annotations

import enum
import functools
import math
import operator
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._arrays import frozen, integer, to_float_array
from .exceptions import DesignError
from .law import StepLaw, WindowForm, _as_difference, _term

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


_CLIPPED = ConstraintStatus.CLIPPED  # read per active sample: a global, not the enum's lookup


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

    Every bounded quantity (``u(t+j)``, ``Δt u(t+j)``, ``y_i`` over the horizon) is,
    ``P v`` plus its value at ``v = 0``: a fixed linear form in the current batch's
    increments plus a part fixed by the previous batch. The forms are built here from
    the design; the fixed part for every sample when a batch closes (:meth:`load`).
    A sample then costs a few float sums on the closed-form moves (:attr:`step`);
    only when a bound is broken is the QP set up and solved (:meth:`project`), by DAQP
    in a workspace set up once (``_Workspace``).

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
    u_row : int, optional
        The signal row of ``u`` in the controller's memory (``S``; one past the last
        observed stage by default).

    Attributes
    ----------
    step : callable
        ``step(t, u_free, mem, S)``: a controller's ``u(t, k)`` from its closed form
        ``u_free`` and its :class:`~cascade_ilc.memory.SignalMemory` (``u_free`` itself
        when every bound is met, else the QP's move by (34)); sets :attr:`status`
        (generated: :meth:`_compiled`).
    sample : callable
        ``sample(t, mem)``: :attr:`step` of the controller's own closed form
        (``BatchController._law``, computed here term by term: the same floats, with the
        ``first`` moves of :meth:`load`). One call per sample instead of two.
    status : numpy.ndarray
        ``(T + 1,)`` ``int8``: the :class:`ConstraintStatus` of every sample run by
        :attr:`step` (a sample whose bounds are met is left as it was).
    """

    def __init__(
        self,
        constraints: Constraints,
        design: Any,
        T: int,
        observed: Any = None,
        u_row: int | None = None,
    ):
        law = design.law
        M, N = law.M, law.N
        h = M if constraints.horizon is None else constraints.horizon
        if h > N:
            raise DesignError(f"horizon must be <= N = {N} (prediction horizon), got {h}")
        self.constraints, self.horizon, self.T = constraints, h, T
        self.hessian = np.array(law.hessian)  # the solver needs a writable buffer
        preds = design.predictors
        rows = tuple(range(max(len(preds), 2))) if observed is None else tuple(observed)
        self._u_row = rows[-1] + 1 if u_row is None else u_row
        self.groups = self._groups(constraints, design, rows, T)
        self._tables(T)
        self._forms(design, rows)
        self._step_law = StepLaw.of(law, rows, self._u_row)
        forms = (self._form, self._step_law.form)
        reach = [-offset for f in forms for terms in f.rows for _, offset, _ in terms]
        self._reach = max([0, *reach]) + 1  # zero columns before t = 0 in acting()
        self._dense = tuple(_dense(f) for f in forms)  # the same, for acting()
        self._gathers: dict = {}  # columns read by _fixed_part, per padding
        self._margins: dict = {}  # bounds narrowed by a margin, for acting()
        self.status = np.zeros(T + 1, dtype=np.int8)  # of every sample run by step()
        self._workspace: _Workspace | None = None  # DAQP's, set up with the generated code
        self._compiled(self._step_law)
        self._set_fixed(np.zeros((T + 1, self._Pq.shape[0])))

    def __getstate__(self) -> dict:
        """Pickled without the generated functions and the solver's workspace."""
        state = dict(self.__dict__)
        generated = ("step", "sample", "_solve", "_rhs", "_times_P", "_minus_Hv")
        generated += ("check_source",)
        for name in (*generated, "_space", "_gathers", "_margins", "_workspace"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict) -> None:
        """Restore a pickled instance and generate its functions again."""
        self.__dict__.update(state)
        self._gathers, self._margins = {}, {}  # caches (absent from older pickles)
        self._workspace = None
        self.__dict__.setdefault("status", np.zeros(self.T + 1, dtype=np.int8))
        self.__dict__.setdefault("_H_rows", [tuple(r) for r in self.hessian.tolist()])
        self._compiled(self._step_law)
        fixed = np.array(self._fixed).reshape(self.T + 1, -1)
        self._set_fixed(fixed, self.__dict__.get("_moves"), self.__dict__.get("_first"))

    def _groups(self, constraints: Constraints, design: Any, rows: tuple, T: int) -> tuple:
        """One :class:`_Group` per bounded signal: its rows ``P v`` over the horizon."""
        h, M = self.horizon, design.law.M
        groups = []
        if constraints.u is not None:
            L = np.tril(np.ones((h, M)))  # u(t+j) = base_j + v_0 + ... + v_min(j, M-1)
            groups.append(_Group("u", 2, 0, L, *constraints.u.over(T, "u")))
        if constraints.rate is not None:
            Ir = np.eye(min(h, M), M)  # Δt u(t+j) = Δt u(t+j, k-1) + v_j, j < M
            groups.append(_Group("rate", 1, 0, Ir, *constraints.rate.over(T, "rate")))
        if constraints.outputs and not hasattr(design, "Pi"):
            raise DesignError(
                "output bounds need the cascade's model of the intermediate variables: "
                "Solution 1 (non-cascade) has none; give it u and rate bounds only"
            )
        for i, b in constraints.outputs:
            if i not in rows:
                raise DesignError(
                    f"outputs names stage {i}, but the design models process stages "
                    f"{list(rows)} (intermediate variables {list(rows[1:])})"
                )
            j = rows.index(i)  # the design stage that models process stage i
            P = (design.Pi[j] @ design.G1M)[:h]  # (25)-(27): Δk ŷ_j = Π_j G_{S-1,M} v + f_j
            shift = design.predictors[j].shift
            groups.append(_Group(f"y{i}", 0, shift, P, *b.over(T, f"y{i}")))
        return tuple(groups)

    def _tables(self, T: int) -> None:
        """The rows ``P`` of every bounded quantity and its bounds at every sample."""
        groups, M = self.groups, self.hessian.shape[0]
        self._Pq = np.vstack([g.P for g in groups] or [np.zeros((0, M))])
        self._P_rows = [tuple(row) for row in self._Pq.tolist()]
        self._H_rows = [tuple(row) for row in self.hessian.tolist()]
        self._level = np.concatenate([np.full(g.P.shape[0], g.level) for g in groups] or [[]])
        # Quantity q of group g is the signal at t + offset + l; lo/hi[t, q] its bounds
        # at sample t (infinite where there is none or the time is beyond T).
        lo, hi = [], []
        for g in groups:
            times = np.arange(T + 1)[:, None] + g.offset + np.arange(g.P.shape[0])[None, :]
            inside = times <= T
            for side, out, fill in ((g.lower, lo, -np.inf), (g.upper, hi, np.inf)):
                col = np.full(times.shape, fill)
                col[inside] = side[times[inside]]
                out.append(col)
        self._lo = np.hstack(lo) if lo else np.zeros((T + 1, 0))
        self._hi = np.hstack(hi) if hi else np.zeros((T + 1, 0))
        self._lo_list, self._hi_list = self._lo.tolist(), self._hi.tolist()

    def _forms(self, design: Any, rows: tuple) -> None:
        """Every bounded quantity at ``v = 0``: a form over ``Δk`` plus a fixed part."""
        count, blocks, first = self._Pq.shape[0], [], 0
        for g in self.groups:
            n, parts = g.P.shape[0], []
            if g.name == "u":
                parts.append((self._u_row, -1, np.ones((n, 1))))  # Δk u(t-1)
            elif g.level == 0:
                j = rows.index(int(g.name[1:]))
                parts += [(r, last, C[:n]) for r, last, C in _free_blocks(design, rows, j, self)]
            for r, last, C in parts:
                full = np.zeros((count, C.shape[1]))
                full[first : first + n] = C
                blocks.append((r, last, full))
            first += n
        self._form = WindowForm.of(count, blocks)

    def load(
        self, prev: np.ndarray, pad: int, previous: list | None = None, first: Any = None
    ) -> None:
        """The part of every quantity fixed by the previous batch, for ``t = 0..T``.

        Parameters
        ----------
        prev : numpy.ndarray
            The previous batch's signal rows, padded with ``pad`` zero columns.
        pad : int
            Zero columns before ``t = 0``.
        previous : list, optional
            Per ``t``, the ``M`` moves of ``E e(t+1..t+N, k-1)``
            (:meth:`~cascade_ilc.law.StepLaw.previous_batch` with ``every=True``): what
            :attr:`step` adds to the current batch's terms (zero when omitted).
        first : list, optional
            Per ``t``, the controller's own first move of ``E e(t+1..t+N, k-1)``
            (:meth:`~cascade_ilc.law.StepLaw.previous_batch`): what :attr:`sample` adds
            to the law's terms (zero when omitted).
        """
        self._set_fixed(self._fixed_part(prev, pad), previous, first)

    def _set_fixed(self, fixed: np.ndarray, previous: Any = None, first: Any = None) -> None:
        """Keep the fixed part ``(T + 1, count)``, and the table the generated functions read.

        Row ``t`` of the table: ``first[t]``, the moves ``1..M-1`` of ``E e(t+1..t+N,
        k-1)``, then every side of a bound that :meth:`_compiled` compares, less the fixed
        part (so that a sample adds only the current batch's terms).
        """
        self._fixed = fixed.tolist()
        M, T = self.hessian.shape[0], self.T
        self._moves, self._first = previous, first
        moves = np.zeros((T + 1, M - 1)) if previous is None else np.array(previous)[:, 1:]
        own = np.zeros((T + 1, 1)) if first is None else np.array(first)[:, None]
        with np.errstate(over="ignore", invalid="ignore"):  # not finite: step() fails it
            lo, hi = self._lo - fixed, self._hi - fixed
        table = np.hstack([own, moves, lo[:, self._sides[0]], hi[:, self._sides[1]]])
        self._space["room"] = table.tolist()

    def _fixed_part(self, prev: np.ndarray, pad: int) -> np.ndarray:
        """The part of every quantity fixed by ``prev`` (padded), ``(T + 1, count)``."""
        key = (pad, prev.shape[1])
        if key not in self._gathers:  # the columns each group reads, held beyond T
            cols = pad + np.arange(self.T + 1)[:, None]
            self._gathers[key] = [
                np.minimum(cols + g.offset + np.arange(g.P.shape[0])[None, :], key[1] - 1)
                for g in self.groups
            ]
        parts, u = [], prev[self._u_row]
        for g, idx in zip(self.groups, self._gathers[key], strict=True):
            if g.name == "u":
                parts.append(u[idx])  # u(t+j, k-1)
            elif g.name == "rate":
                parts.append(u[idx] - u[idx - 1])  # Δt u(t+j, k-1)
            else:
                parts.append(prev[int(g.name[1:]), idx])  # y_i(., k-1)
        return np.hstack(parts) if parts else np.zeros((self.T + 1, 0))

    def acting(
        self, cur: np.ndarray, prev: np.ndarray, reference: np.ndarray, margin: float = 0.0
    ) -> np.ndarray:
        """Where :attr:`step` would leave the closed form, for a whole batch at once.

        ``cur`` is a batch run with the closed-form law from the memory ``prev``; at
        every ``t`` the moves ``v*`` and every bounded quantity are evaluated from the
        stored signals, as :attr:`step` evaluates them sample by sample (the same
        forms, as matrix products over all ``t``: equal to rounding). Up to the first
        sample marked, a step-by-step run from ``prev`` is this batch.

        Parameters
        ----------
        cur, prev : numpy.ndarray
            Signal rows ``y_0..y_{S-1}, u`` of the batch and of the memory it learned
            from, ``(S + 1, T + 1)`` each.
        reference : numpy.ndarray
            ``y_r(0..T)``.
        margin : float, optional
            A sample also counts as acting when a quantity lies within ``margin (1 +
            |bound|)`` of a finite bound (``0``: exactly the test of :attr:`step`).

        Returns
        -------
        numpy.ndarray
            ``(T + 1,)`` bool: the samples at which a bound is broken (or a quantity is
            not finite).
        """
        T, pad = self.T, self._reach
        law = self._step_law
        memory = np.zeros((2, cur.shape[0], pad + T + 1))
        memory[0, :, pad:], memory[1, :, pad:] = cur, prev
        with np.errstate(over="ignore", invalid="ignore"):  # not finite: acting
            dk = memory[0] - memory[1]
            held = np.full(T + 1 + law.law.N, reference[-1] - prev[0, -1])
            held[: T + 1] = reference - prev[0]  # e = y_r - y0(., k-1), held beyond T
            M = law.law.M
            v = _over_batch(((0, 1, law.law.error),), M, held[None], 0, T)  # E e(t+1..t+N)
            v[:, 1:] += _over_batch(self._dense[1], M, dk, pad, T)[:, 1:]
            du = dk[self._u_row]
            v[:, 0] = du[pad : pad + T + 1] - du[pad - 1 : pad + T]  # ΔkΔt u(t, k)
            x = self._fixed_part(memory[1], pad)
            x += _over_batch(self._dense[0], x.shape[1], dk, pad, T)
            x += v @ self._Pq.T
            lo, hi = self._narrowed(margin)
            inside = (lo <= x) & (x <= hi)
        return ~inside.all(axis=1)

    def _narrowed(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """The bounds, every finite one moved inwards by ``margin (1 + |bound|)``."""
        if margin not in self._margins:
            lo, hi = self._lo, self._hi
            with np.errstate(invalid="ignore"):
                lo = np.where(np.isfinite(lo), lo + margin * (1.0 + np.abs(lo)), lo)
                hi = np.where(np.isfinite(hi), hi - margin * (1.0 + np.abs(hi)), hi)
            self._margins[margin] = (lo, hi)
        return self._margins[margin]

    def _compiled(self, step_law: StepLaw) -> None:
        """The bound checks of a sample and the QP's data as generated functions of floats.

        ``step(t, u_free, mem, S)`` tests a controller's sample: ``v*_0 = u_free`` less
        (34) without the move, the other moves from :meth:`load`'s ``previous``; it
        returns ``u_free`` when every bound is met, else the move of :meth:`_broken`;
        ``sample(t, mem)`` the same with ``u_free`` computed inside, as
        ``BatchController._law`` computes it (the first row of the law's form, its
        literals in the order of :attr:`~cascade_ilc.law.StepLaw.first`, then (34)).
        Written out term by term with the coefficients as literals, every stored
        increment read once, each bound less the part the previous batch fixes
        (:meth:`_set_fixed`) and only the sides of a bound that are finite somewhere
        compared, they cost a fraction of loops over the forms (which they equal up to
        the order of the additions; tested). A quantity that is not finite still breaks
        its bound (``not x <= hi`` holds for a NaN). Beside them: ``rhs(t, v, dk, p)``, the
        QP's bounds on ``P v``, ``P v*``, ``P v`` and ``-H v`` (:meth:`_qp_source`); with
        DAQP's C API, ``solve(t, v, dk, p)``, :meth:`project` written out
        (:meth:`_solve_source`), else :meth:`project` itself, as ``_solve``.
        """
        # the quantities with a finite lower (upper) bound at some sample: the sides compared
        self._sides = tuple(
            [q for q in range(side.shape[1]) if np.isfinite(side[:, q]).any()]
            for side in (self._lo, self._hi)
        )
        source = [*self._sample_source(step_law), *self._qp_source()]
        space = {"move": self, "broken": self._broken, "room": []}
        space |= {"lo_list": self._lo_list, "hi_list": self._hi_list}
        if self.constraints.solver == "daqp":
            self._workspace = _Workspace(self.hessian, self._Pq)
            if self._workspace.path == "c":  # the QP of project() written out (solve)
                source += self._solve_source(self._workspace)
                space |= self._workspace.c_names()
                space |= {s.name: s for s in ConstraintStatus}
        self.check_source = "\n".join(source)
        exec(compile(self.check_source, "<ConstrainedMove.step>", "exec"), space)
        self.step, self.sample, self._space = space["step"], space["sample"], space
        self._rhs, self._times_P, self._minus_Hv = space["rhs"], space["times_P"], space["minus_Hv"]
        self._solve = space.get("solve", self.project)

    def _quantities_head(self, name: str, moves: str) -> list[str]:
        """``def name(t, v, dk, p):`` up to the bounded quantities ``x_q`` at ``v = 0``."""
        rows = self._form.rows
        src = [f"def {name}(t, v, dk, p):", f"    {moves}, = v", *_reads(rows)]
        src.append("    fixed, lo, hi = move._fixed[t], lo_list[t], hi_list[t]")
        src += [
            f"    x{q} = " + " + ".join([f"fixed[{q}]", *_read_terms(terms)])
            for q, terms in enumerate(rows)
        ]
        return src

    def _solve_source(self, ws: _Workspace) -> list[str]:
        """Source of ``solve(t, v, dk, p)``: :meth:`project` on DAQP's C API, written out.

        The same steps on locals, without a list or a call but DAQP's: the bounds on
        ``P v`` (as ``rhs``), the test of the closed form ``v`` against them (as
        :func:`_meets`, the sides that are infinite at every sample left out), ``-H v`` and
        the bounds packed into the workspace's buffer, ``daqp_quadprog``, the test of its
        moves. Rows never have ``lo > hi`` here (both bounds less the same ``x``, rounded
        monotonically; ``x`` finite), so the check of :meth:`_Workspace.solve` is left out.
        A quantity or move that is not finite goes to :meth:`project`, an infeasible QP to
        :meth:`_dropping`, as in :meth:`project`.
        """
        M, count = self.hessian.shape[0], self._Pq.shape[0]
        moves = ", ".join(f"v{m}" for m in range(M))
        src = self._quantities_head("solve", moves)
        total = " + ".join([*(f"x{q}" for q in range(count)), moves.replace(",", " +")])
        src += [f"    if not ({total}) * 0.0 == 0.0:", "        return move.project(t, v, dk, p)"]
        src += [f"    l{q} = lo[{q}] - x{q}" for q in range(count)]
        src += [f"    h{q} = hi[{q}] - x{q}" for q in range(count)]
        meets = self._meets_source()
        src += [f"    a{q} = {_row_source(row)}" for q, row in enumerate(self._P_rows)]
        src += [f"    if {meets}:", "        return None, FREE  # broken by rounding only"]
        f = [f"-({_row_source(row)})" for row in self._H_rows]
        his, los = [f"h{q}" for q in range(count)], [f"l{q}" for q in range(count)]
        packed = ", ".join([*f, *his, *los, *["0"] * count])  # sense 0: an empty active set
        src += [f"    pack(buffer, {ws._at}, {packed})", "    quadprog(*arguments)"]
        src.append("    if result.exitflag > 0:")
        src.append(f"        {moves}, = unpack(buffer, {ws._x_at})")
        src += [f"        a{q} = {_row_source(row)}" for q, row in enumerate(self._P_rows)]
        src += [f"        if {meets}:", f"            return [{moves}], SOLVED"]
        src.append(f"    return move._dropping(v, [{', '.join(los)}], [{', '.join(his)}])")
        return src

    def _meets_source(self) -> str:
        """:func:`_meets` of ``a_q`` against ``l_q``, ``h_q`` as one expression (source).

        Per side ``x <= hi or x - hi <= tol (1 + |hi|)``: with ``lo <= x`` implying the
        tolerance test, the same as :func:`_meets`; sides infinite at every sample always
        hold and are left out.
        """
        tol, (lower, upper), tests = repr(10 * TOLERANCE), self._sides, []
        for q in range(self._Pq.shape[0]):
            if q in lower:
                tests.append(f"(l{q} <= a{q} or l{q} - a{q} <= {tol} * (1.0 + abs(l{q})))")
            if q in upper:
                tests.append(f"(a{q} <= h{q} or a{q} - h{q} <= {tol} * (1.0 + abs(h{q})))")
        return " and ".join(tests) or "True"

    def _sample_source(self, step_law: StepLaw) -> list[str]:
        """Source of ``step`` and ``sample`` (:meth:`_compiled`)."""
        M, U = self.hessian.shape[0], self._u_row
        rows = step_law.form.rows  # v_0 is the law's own first move, v_1.. are checked
        moves = ", ".join(f"v{m}" for m in range(M))
        room = ", ".join(f"b{i}" for i in range(M + sum(map(len, self._sides))))
        head = [f"    {room}, = room[t]"]  # b0: the law's own E e (sample), b1..: the others
        mem = ["    p = mem.pad + t", "    dk = mem.dk"]
        integrate = [f"    cu, pu = mem.cl[{U}], mem.pl[{U}]", "    u0 = cu[p-1] + pu[p] - pu[p-1]"]
        step = ["def step(t, u_free, mem, S):", *mem, *_reads((*rows[1:], *self._form.rows))]
        step += [*head, *integrate, "    v0 = u_free - u0  # (34): the controller's own first move"]
        # sample: BatchController._law and step in one: v0 as StepLaw.first and _law add
        # it up (the same floats), so that checking its bounds needs no second call
        sample = ["def sample(t, mem):", *mem, *_reads((*rows, *self._form.rows))]
        first = " + ".join(["0.0", *_read_terms(rows[0])])
        sample += [*head, *integrate, f"    v0 = b0 + ({first})", "    u_free = u0 + v0  # (34)"]
        tail = [
            f"    v{m} = " + " + ".join([f"b{m}", *_read_terms(terms)])
            for m, terms in enumerate(rows[1:], start=1)
        ]
        for test in self._tests():
            tail += [
                f"    if not {test}:",
                f"        return broken(t, u_free, u0, [{moves}], dk, p)",
            ]
        tail.append("    return u_free")
        return [*step, *tail, *sample, *tail]

    def _tests(self) -> list[str]:
        """Per bounded quantity, the source of ``lo <= x <= hi`` over the locals of ``step``."""
        M, (lower, upper), out = self.hessian.shape[0], self._sides, []
        for q, (row, terms) in enumerate(zip(self._P_rows, self._form.rows, strict=True)):
            x = " + ".join([*_read_terms(terms), *_moves_terms(row)]) or "0.0"
            sides = [x]
            if q in lower:
                sides.insert(0, f"b{M + lower.index(q)}")
            if q in upper:
                sides.append(f"b{M + len(lower) + upper.index(q)}")
            out.append(" <= ".join(sides) if len(sides) > 1 else f"{x} == {x}")  # no bound: NaN
        return out

    def _qp_source(self) -> list[str]:
        """Source of ``rhs``, ``times_P`` and ``minus_Hv`` (:meth:`_compiled`).

        ``rhs(t, v, dk, p)`` gives ``lo - x`` and ``hi - x``, ``x`` every quantity when
        ``v = 0``, then ``P v`` and whether every ``x`` and ``v`` is finite.
        """
        rows, M = self._form.rows, self.hessian.shape[0]
        moves = ", ".join(f"v{m}" for m in range(M))
        src = self._quantities_head("rhs", moves)
        total = " + ".join([*(f"x{q}" for q in range(len(rows))), moves.replace(",", " +")])
        src.append(f"    finite = ({total}) * 0.0 == 0.0  # False if one is inf or NaN")
        for side in ("lo", "hi"):
            src.append(
                f"    {side} = [" + ", ".join(f"{side}[{q}] - x{q}" for q in range(len(rows))) + "]"
            )
        src.append("    return lo, hi, [" + ", ".join(map(_row_source, self._P_rows)) + "], finite")
        for name, matrix, sign in (("times_P", self._P_rows, ""), ("minus_Hv", self._H_rows, "-")):
            src += [f"def {name}(v):", f"    {moves}, = v", "    return ["]
            src += [f"        {sign}({_row_source(row)})," for row in matrix]
            src.append("    ]")
        return src

    def project(
        self, t: int, v_star: list[float], dk: list[list[float]], p: int
    ) -> tuple[list[float] | None, ConstraintStatus]:
        """The constrained moves at ``t`` once :attr:`step` found a bound broken.

        Parameters
        ----------
        t : int
            Sample index.
        v_star : list of float
            The unconstrained optimum (closed-form moves), length ``M``.
        dk : list of list of float
            ``Δk`` of the stored signals by column.
        p : int
            Column of ``t``.

        Returns
        -------
        tuple
            ``(v, status)``: ``v`` is ``None`` when the closed form is kept (feasible
            once bounds were dropped) or must be clipped (``CLIPPED``); otherwise the
            QP's moves.
        """
        lo, hi, at, finite = self._rhs(t, v_star, dk, p)  # lo <= P v <= hi, at = P v*
        if not finite:
            if not all(map(math.isfinite, v_star)):
                return None, ConstraintStatus.CLIPPED  # no QP on an overflowed optimum
            lo = [b if math.isfinite(b) else -math.inf for b in lo]  # a quantity that
            hi = [b if math.isfinite(b) else math.inf for b in hi]  # overflowed: unbounded
        if _meets(at, lo, hi):
            return None, ConstraintStatus.FREE  # step() saw a bound broken by rounding only
        v = self._qp(v_star, lo, hi)  # a bound broken: one QP
        if v is not None:
            return v, ConstraintStatus.SOLVED  # the common case: one QP
        return self._dropping(v_star, lo, hi)

    def _broken(self, t: int, u_free: float, u0: float, v_star: list, dk: list, p: int) -> float:
        """``u(t, k)`` of :attr:`step` once a bound is broken (``u0``: (34) without the move).

        A closed form that is not finite (:attr:`sample` computes it, and it breaks the
        bounds it enters) is returned as it is: the controller refuses it.
        """
        if not math.isfinite(u_free):
            return u_free
        v, status = self._solve(t, v_star, dk, p)  # project(), written out where it can be
        self.status[t] = status
        if status == _CLIPPED:
            return self.clip(t, u_free)
        return u_free if v is None else u0 + v[0]

    def _dropping(
        self, v_star: list[float], lo: list[float], hi: list[float]
    ) -> tuple[list[float] | None, ConstraintStatus]:
        """Infeasible with every bound: drop outputs, then rates (module docstring)."""
        at, lo, hi = np.array(self._times_P(v_star)), np.array(lo), np.array(hi)
        drops = ((1, ConstraintStatus.OUTPUTS_DROPPED), (2, ConstraintStatus.RATE_DROPPED))
        for level, status in drops:
            dropped = self._level == level - 1
            if not (np.isfinite(lo[dropped]).any() or np.isfinite(hi[dropped]).any()):
                continue  # nothing dropped at this level: the same, infeasible problem
            lo, hi = np.where(dropped, -np.inf, lo), np.where(dropped, np.inf, hi)
            if np.all((lo <= at) & (at <= hi)):
                return None, status  # the closed form meets what is left
            v = self._qp(v_star, lo.tolist(), hi.tolist())
            if v is not None:
                return v, status
        return None, ConstraintStatus.CLIPPED

    def _qp(self, v_star: list[float], lo: list[float], hi: list[float]) -> list[float] | None:
        """``min ½ v'Hv - v'H v*`` s.t. ``lo <= P v <= hi``; ``None`` if infeasible."""
        f = self._minus_Hv(v_star)
        if self.constraints.solver == "daqp":
            v = self._workspace.solve(f, hi, lo)
        else:
            v = _qpsolvers(self.constraints.solver, self.hessian, f, self._Pq, hi, lo)
        if v is None:
            return None
        return v if _meets(self._times_P(v), lo, hi) else None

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


class _Workspace:
    """DAQP for one controller's QP: ``H`` and the rows ``A`` held, cold solves.

    Every solve starts from an empty active set (``sense`` all zeros), as a fresh
    :func:`daqp.solve` does: a move depends on its own sample only, never on the samples
    solved before it. How DAQP is reached depends on its version:

    - DAQP 0.11.0 (whose C structs :func:`_daqp_c` mirrors): its C function
      ``daqp_quadprog`` (what :func:`daqp.solve` calls) through :mod:`ctypes`, on one
      buffer that holds ``H``, ``A``, the linear term, the bounds, ``sense`` and the
      solution; a solve packs the linear term and the bounds into it (one
      :func:`struct.pack_into`), calls the solver and unpacks the solution. No array is
      made per solve and no wrapper converts arguments.
    - another DAQP with :class:`daqp.Model` (its documented workspace): ``H`` factored
      and ``A`` formed once; a solve writes the linear term and the bounds into the
      arrays the model holds, updates it and solves.
    - an older DAQP: a fresh :func:`daqp.solve` per solve.

    Parameters
    ----------
    H, A : numpy.ndarray
        The Hessian ``(n, n)`` and the rows ``(m, n)``.
    path : str, optional
        ``"c"``, ``"model"`` or ``"solve"``: which of the three (the first the installed
        DAQP allows when omitted; the tests choose the others).

    Attributes
    ----------
    path : str
        Which of the three.
    """

    def __init__(self, H: np.ndarray, A: np.ndarray, path: str | None = None):
        import daqp

        n, m = A.shape[1], A.shape[0]
        self.H, self.A = H, A
        if path is None:
            path = "c" if _daqp_c() is not None else "model" if hasattr(daqp, "Model") else "solve"
        self.path = path
        if path == "c":
            self._setup_c(n, m)
            return
        self.f, self.upper, self.lower = np.zeros(n), np.full(m, np.inf), np.full(m, -np.inf)
        self.sense = np.zeros(m, dtype=np.intc)
        self._pack = (struct.Struct(f"{n}d").pack_into, struct.Struct(f"{m}d").pack_into)
        self.model = daqp.Model() if path == "model" else None
        if self.model is not None:
            try:
                flag, _ = self.model.setup(H, self.f, A, self.upper, self.lower, self.sense)
            except (ValueError, ArithmeticError, TypeError):
                flag = -1  # as a failed solve: every QP goes through a fresh daqp.solve
            if flag < 0:
                self.model = None  # H not positive definite to DAQP: every solve says so
            else:
                self.model.settings = {"primal_tol": TOLERANCE}

    def _setup_c(self, n: int, m: int) -> None:
        """The buffer, problem, settings and result of ``daqp_quadprog`` (:func:`_daqp_c`).

        The buffer: ``H`` (``n²`` doubles, row major), ``A`` (``m n``), ``x`` (``n``), ``f``
        (``n``), ``bupper`` and ``blower`` (``m`` each), then ``sense`` (``m`` ints): what a
        solve writes (``f`` to ``sense``) is contiguous.
        """
        import ctypes

        quadprog, defaults, problem, result = _daqp_c()
        at = {"H": 0, "A": n * n, "x": n * n + m * n}
        at |= {"f": at["x"] + n, "bupper": at["x"] + 2 * n, "blower": at["x"] + 2 * n + m}
        at["sense"] = doubles = at["blower"] + m
        buffer = ctypes.create_string_buffer(8 * doubles + 4 * m)  # zeroed
        address = ctypes.addressof(buffer)
        data = np.ndarray((at["x"],), np.float64, buffer=buffer)
        data[: at["A"]] = np.ravel(self.H)
        data[at["A"] :] = np.ravel(self.A)
        pointer = {k: address + 8 * i for k, i in at.items()}
        settings = (ctypes.c_double * 32)()  # 0.11.0's take 17 doubles (136 bytes)
        defaults(ctypes.addressof(settings))
        settings[0] = TOLERANCE  # primal_tol, the first field
        fields = ("H", "f", "A", "bupper", "blower", "sense")
        self._problem = problem(n, m, 0, *[pointer[k] for k in fields], None, 0, 0)
        self._result = result(pointer["x"], None)  # no multipliers
        self._buffer, self._settings = buffer, settings
        self._quadprog = quadprog
        self._args = tuple(map(ctypes.addressof, (self._result, self._problem, settings)))
        self._pack_c = struct.Struct(f"{n + 2 * m}d{m}i").pack_into
        self._at, self._zeros = 8 * at["f"], (0,) * m  # where f starts; an empty active set
        self._x_at, self._unpack = 8 * at["x"], struct.Struct(f"{n}d").unpack_from

    def c_names(self) -> dict:
        """What :meth:`ConstrainedMove._solve_source` reads of the ``"c"`` path, by name."""
        names = {"workspace": self, "buffer": self._buffer, "pack": self._pack_c}  # kept alive
        names["unpack"] = self._unpack
        return names | {"quadprog": self._quadprog, "arguments": self._args, "result": self._result}

    def solve(self, f: list[float], upper: list[float], lower: list[float]) -> list | None:
        """``min ½ v'Hv + f'v`` s.t. ``lower <= A v <= upper`` (``None`` if none is found)."""
        if any(map(operator.gt, lower, upper)):
            return None  # empty rows: DAQP would answer with a point (even a NaN)
        if self.path == "c":
            self._pack_c(self._buffer, self._at, *f, *upper, *lower, *self._zeros)
            self._quadprog(*self._args)
            if self._result.exitflag <= 0:
                return None  # infeasible (or H not positive definite to DAQP)
            return list(self._unpack(self._buffer, self._x_at))
        pack_n, pack_m = self._pack  # in place, into the arrays the model reads
        pack_n(self.f, 0, *f)
        pack_m(self.upper, 0, *upper)
        pack_m(self.lower, 0, *lower)
        try:
            if self.model is None:
                import daqp

                x, _, exitflag, _ = daqp.solve(
                    self.H, self.f, self.A, self.upper, self.lower, self.sense.copy(),
                    primal_tol=TOLERANCE,
                )  # fmt: skip
            else:
                model = self.model
                model.update(f=self.f, bupper=self.upper, blower=self.lower, sense=self.sense)
                x, _, exitflag, _ = model.solve()
        except (ValueError, ArithmeticError, TypeError):
            return None  # a solver's failure is an infeasible sample, never a crash
        return x.tolist() if exitflag > 0 else None


#: DAQP versions whose C structs :func:`_daqp_c` mirrors (checked against the headers and
#: the compiled extension of each: a struct that grew would be written past its end).
DAQP_C_VERSIONS = ("0.11.0",)


@functools.cache
def _daqp_c() -> tuple | None:
    """``daqp_quadprog``, ``daqp_default_settings`` and the structs of the installed DAQP.

    ``None`` unless the installed DAQP's version is in :data:`DAQP_C_VERSIONS`: the
    structs below are ``DAQPProblem`` of its ``include/types.h`` and ``DAQPResult`` of
    its ``include/api.h``, and the offsets agree with the compiled extension (which
    exports the C API): ``daqp_quadprog`` writes the exit flag at byte 32 of the
    result and the setup time at 56, ``daqp_avi`` sets ``problem_type`` at byte 76 of
    the problem, ``allocate_daqp_settings`` allocates 136 bytes of settings, whose
    first field is ``primal_tol``. ``daqp_quadprog(result, problem, settings)`` sets a
    workspace up from ``problem``, solves and frees it: what :func:`daqp.solve` calls.
    """
    import ctypes
    from importlib import metadata

    import daqp

    try:
        version = metadata.version("daqp")
    except metadata.PackageNotFoundError:
        return None
    if version not in DAQP_C_VERSIONS:
        return None
    try:
        lib = ctypes.PyDLL(daqp.__file__)  # the GIL held: a call of a microsecond
        quadprog, defaults = lib.daqp_quadprog, lib.daqp_default_settings
    except (OSError, AttributeError):
        return None
    pointer, integer_ = ctypes.c_void_p, ctypes.c_int

    class Problem(ctypes.Structure):  # DAQPProblem
        _fields_ = [
            ("n", integer_), ("m", integer_), ("ms", integer_),
            ("H", pointer), ("f", pointer), ("A", pointer),
            ("bupper", pointer), ("blower", pointer), ("sense", pointer),
            ("break_points", pointer), ("nh", integer_), ("problem_type", integer_),
        ]  # fmt: skip

    class Result(ctypes.Structure):  # DAQPResult
        _fields_ = [
            ("x", pointer), ("lam", pointer), ("fval", ctypes.c_double),
            ("soft_slack", ctypes.c_double), ("exitflag", integer_), ("iter", integer_),
            ("nodes", integer_), ("solve_time", ctypes.c_double),
            ("setup_time", ctypes.c_double),
        ]  # fmt: skip

    quadprog.argtypes, quadprog.restype = (pointer,) * 3, None
    defaults.argtypes, defaults.restype = (pointer,), None
    return quadprog, defaults, Problem, Result


def _qpsolvers(
    solver: str, H: np.ndarray, f: list, P: np.ndarray, hi: list, lo: list
) -> list | None:
    """The QP of :meth:`ConstrainedMove._qp` through :mod:`qpsolvers` (one-sided rows)."""
    import qpsolvers

    A, b = np.vstack([P, -P]), np.concatenate([hi, np.negative(lo)])
    keep = np.isfinite(b)
    try:
        v = qpsolvers.solve_qp(H, np.array(f), A[keep], b[keep], solver=solver)
    except (qpsolvers.QPError, ValueError, ArithmeticError):
        return None  # a solver's failure is an infeasible sample, never a crash
    return None if v is None else v.tolist()


def _reads(forms: tuple) -> list[str]:
    """Source reading every stored increment the terms of ``forms`` use, once (:func:`_read`)."""
    reads = sorted(
        {(r, o + i) for terms in forms for r, o, cs in terms for i, c in enumerate(cs) if c}
    )
    rows = [r for r, _ in reads]
    src = [f"    d{r} = dk[{r}]" for r in sorted(set(rows)) if rows.count(r) > 1]
    for r, o in reads:  # a row read once is not named
        column = f"p{o:+d}" if o else "p"
        src.append(f"    {_read(r, o)} = {f'd{r}' if rows.count(r) > 1 else f'dk[{r}]'}[{column}]")
    return src


def _moves_terms(row: tuple) -> list[str]:
    """Source of ``a_0 v0 + a_1 v1 + ...`` (zero coefficients left out)."""
    return [_term(a, f"v{m}") for m, a in enumerate(row) if a]


def _row_source(row: tuple) -> str:
    """Source of one row of a matrix times the moves, ``0.0`` for a zero row."""
    return " + ".join(_moves_terms(row)) or "0.0"


def _read(row: int, offset: int) -> str:
    """The name of the local holding ``Δk f_row`` at column ``p + offset`` (generated code)."""
    return f"z{row}_{'m' if offset < 0 else ''}{abs(offset)}"


def _read_terms(terms: tuple) -> list[str]:
    """:func:`~cascade_ilc.law._source` of one form row, over the locals of :func:`_read`."""
    return [
        _term(c, _read(row, offset + i))
        for row, offset, coefs in terms
        for i, c in enumerate(coefs)
        if c
    ]


def _meets(at: list[float], lo: list[float], hi: list[float]) -> bool:
    """``lo <= at <= hi`` to the solver's tolerance (relative to ``1 + |bound|``)."""
    tol = 10 * TOLERANCE
    for x, lo_q, hi_q in zip(at, lo, hi, strict=True):
        if lo_q <= x <= hi_q:
            continue  # inside without the tolerance: the common case
        if not (x - hi_q <= tol * (1.0 + abs(hi_q)) and lo_q - x <= tol * (1.0 + abs(lo_q))):
            return False  # also for a NaN
    return True


def _dense(form: WindowForm) -> tuple:
    """``form`` as blocks ``(signal row, offset, C)``, ``C`` one row per form.

    A form's terms on one signal row share their offset and width (:meth:`WindowForm.of`).
    """
    blocks: dict[tuple[int, int], np.ndarray] = {}
    for m, terms in enumerate(form.rows):
        for row, offset, coefs in terms:
            C = blocks.setdefault((row, offset), np.zeros((len(form.rows), len(coefs))))
            C[m] = coefs
    return tuple((row, offset, C) for (row, offset), C in blocks.items())


def _over_batch(blocks: tuple, count: int, dk: np.ndarray, pad: int, T: int) -> np.ndarray:
    """``count`` forms (blocks of :func:`_dense`) at every ``t = 0..T`` of padded ``dk``."""
    out = np.zeros((T + 1, count))
    for row, offset, C in blocks:
        start = pad + offset
        for j in range(C.shape[1]):  # a few columns: cheaper than a product of windows
            out += np.outer(dk[row, start + j : start + j + T + 1], C[:, j])
    return out


def _free_blocks(design: Any, rows: tuple, j: int, move: ConstrainedMove) -> list:
    """The free response ``f_j`` of design stage ``j`` as blocks over ``Δk`` windows.

    ``f_{S-1} = F_{S-1}``, ``f_j = G_j f_{j+1} + F_j`` with ``F_l = Fw_l w_l + Fx_l x_l``
    (21), (24): ``w_l = Δk y_l`` and ``x_l = Δk y_{l+1}`` (``ΔkΔt u`` for the last).
    """
    preds, out = design.predictors, []
    top = len(preds) - 1
    for level in range(top, j - 1, -1):
        pred = preds[level]
        if level == top:
            x = (move._u_row, pred.x_shift - 1, _as_difference(pred.Fx))
        else:
            x = (rows[level + 1], pred.x_shift - 1, pred.Fx)
        own = [(rows[level], pred.shift - 1, pred.Fw), x]
        out = own + [(r, last, pred.G @ C) for r, last, C in out]
    return out
