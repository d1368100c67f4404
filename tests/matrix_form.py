"""The matrix-form evaluation of the laws: the reference the fast controllers are tested against.

The library's controllers evaluate the collapsed law (:class:`cascade_ilc.law.StepLaw`):
``E e(t+1..t+N, k-1)`` once per batch, then a few float terms per sample. The classes
here are the same controllers with ``_law`` replaced by the paper's matrix form,
evaluated from the predictors' matrices at every sample (the code the controllers ran
before the collapsed law replaced it):

- Solution 2, (33): ``ΔkΔt u(t,k) = K1 [G0'Q (y_r - F0 - H0) - (G0'QG0 + R) F1]``, for
  ``S`` stages ``Γ (y_r - y0(., k-1)) - sum_j C_j F_j`` (docs/multistage.md);
- Solution 1: ``K1 (y_r - y0(., k-1) - F)``, ``F`` the free response of
  ``Δt A Δk y0 = B ΔkΔt u`` (docs/conventions.md, "The non-cascade baseline");

each integrated by (34). Memory, call order, fault screening and constraint
projection are the library's own (what is compared is the law).
"""

import numpy as np

from cascade_ilc.controllers import BaselineController, IntegratedController


def integrate(ctrl, t, v):
    """``u(t,k) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + ΔkΔt u(t,k)``, (34), ``v`` the move."""
    mem, S = ctrl._mem, ctrl.stages
    p = mem.pad + t
    prev = mem.pl[S]
    return mem.cl[S][p - 1] + prev[p] - prev[p - 1] + v


class MatrixIntegrated(IntegratedController):
    """:class:`IntegratedController` evaluating (33) in matrix form at every sample."""

    eager_arrays = True  # it reads the memory as arrays at every sample

    def _law(self, t: int) -> float:
        d, w = self.design, self._windows
        with np.errstate(over="ignore", invalid="ignore"):
            v = d.Gamma @ w.error(t)  # (33): Γ (y_r - y0(., k-1)) ...
            for j, row in enumerate(d.C):
                v -= row @ w.free(j, t, None)  # ... - sum_j C_j F_j
            return integrate(self, t, float(v))


class MatrixBaseline(BaselineController):
    """:class:`BaselineController` evaluating Solution 1 in matrix form at every sample."""

    eager_arrays = True

    def _law(self, t: int) -> float:
        d, w = self.design, self._windows
        pred = d.predictor
        (wl, wc), (xl, xc) = w.past(pred, t)
        with np.errstate(over="ignore", invalid="ignore"):
            free = pred._free_response(w.dk(0, wl, wc), w.dkdt_u(xl, xc))
            return integrate(self, t, float(d.K1 @ (w.error(t) - free)))


# -- the collapsed law's forms by plain loops (the reference of the generated sums) ----


def form_row(terms, dk, p):
    """One row of a :class:`~cascade_ilc.law.WindowForm` at column ``p``, in plain floats.

    ``sum c * Δk f(p + offset + i)`` over the row's terms ``(signal row, offset, c)``.
    """
    v = 0.0
    for row, offset, coefs in terms:
        w, s = dk[row], p + offset
        for c in coefs:
            v += c * w[s]
            s += 1
    return v


def all_moves(step, first, previous, dk, p):
    """Every move ``v*`` of (32) at column ``p``, given the first: ``E e`` plus the form.

    ``previous``: ``E e(t+1..t+N, k-1)`` of every move
    (:meth:`~cascade_ilc.law.StepLaw.previous_batch` with ``every=True``).
    """
    rows = step.form.rows
    return [first] + [previous[m] + form_row(rows[m], dk, p) for m in range(1, len(rows))]
