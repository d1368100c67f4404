"""Step-by-step controllers: the integrated law (33), its three-loop form (35)-(41), Solution 1.

Every controller is used as on a machine, one sample at a time, in the causal order of
docs/conventions.md, "Signals and time"::

    ctrl.start_batch()
    for t in range(T + 1):
        u = ctrl.step(y0)        # y0(t, k) measured -> u(t, k)
        ctrl.observe_inner(y1)   # u(t, k) applied  -> y1(t, k) measured
    ctrl.end_batch()

Options for a real machine (docs/real_machine.md): ``constraints=`` bounds ``u``,
``Δt u`` and the intermediate variables (:mod:`~cascade_ilc.constraints`);
:meth:`BatchController.report_applied` (or ``observe_inner(y, applied_u=...)``) stores
the input the actuator really applied, so a saturating actuator winds up neither
integral of the 2D law; ``faults=`` says what to do with a bad measurement
(:mod:`~cascade_ilc.faults`); :meth:`BatchController.abort_batch` ends a batch early.

A controller keeps only what the law needs: the current batch and the previous one
(plus, for the three-loop form, the outer ILC's reference ``y_r0``), ``O(T N)`` numbers
whatever the number of batches.

The package, one concept per module (every public name importable from here):

- ``_records``: :class:`BatchRecord`, :class:`LearningState`, :func:`as_reference`.
- ``_call_order``: the call order of a batch, which raises ``CallOrderError`` when broken.
- ``_measurements``: which stages a controller reads; the checks of every measurement.
- ``_windows``: the regressor windows the matrix forms (the loop form) read.
- ``_bounded``: the constraint projection a controller composes (around
  :class:`~cascade_ilc.constraints.ConstrainedMove`).
- ``_base``: :class:`BatchController`, the common part, composed of the parts above,
  :class:`~cascade_ilc.memory.SignalMemory`, :class:`~cascade_ilc.law.StepLaw` and
  :class:`~cascade_ilc.faults.FaultScreen`.
- ``_integrated``: :class:`IntegratedController`, the integrated law (33).
- ``_loop``: :class:`LoopController`, the loop form (35)-(41).
- ``_baseline``: :class:`BaselineController`, Solution 1.
"""

from __future__ import annotations

from ._base import BatchController
from ._baseline import BaselineController
from ._integrated import IntegratedController
from ._loop import LoopController
from ._records import BatchRecord, LearningState, as_reference

__all__ = [
    "BaselineController",
    "BatchController",
    "BatchRecord",
    "IntegratedController",
    "LearningState",
    "LoopController",
    "as_reference",
]

# Every public object is named after this package (its pickles, its documentation),
# as before the package was split into modules.
for _name in __all__:
    globals()[_name].__module__ = __name__
del _name
