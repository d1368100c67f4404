"""The compiled closed-loop engine behind :func:`~cascade_ilc.simulation.simulate`.

Once a design is made, the control law (33) (or Solution 1's) is the fixed linear
combination :class:`~cascade_ilc.law.CollapsedLaw` of a few regressors, and a CARMA
plant (1)-(2) is a short recursion per stage: one closed-loop sample is a few dozen
multiply-adds. :func:`~cascade_ilc.simulation.simulate` and
:func:`~cascade_ilc.simulation.simulate_ensemble` run exactly that arithmetic in a loop
compiled by numba (``@njit(cache=True)``: the machine code is kept on disk, so a second
process start does not compile again) whenever the controller is exactly an
:class:`~cascade_ilc.controllers.IntegratedController` or a
:class:`~cascade_ilc.controllers.BaselineController` and the plant a CARMA cascade:
any number of stages ``S >= 2``, any orders of the true process, with or without the
design's learning filter (applied to the memory inside the loop); with constraints or a
fault policy one batch at a time, a batch in which the controller acts (a bound the
closed-form move breaks, a screened measurement) being run again step by step. The
results equal the step-by-step controllers' to rounding, with the same divergence rule
(a run stops at the first sample beyond
:data:`~cascade_ilc.simulation.DIVERGENCE_LIMIT`; later samples are NaN and the SAE of
unfinished batches is ``inf``). Without numba the step-by-step controllers run instead
(with a warning).

Modules, one concept each:

- :mod:`._flat`: the collapsed law and the plants as flat arrays (cached per design
  and plant);
- :mod:`._compiled`: the numba kernel, its runner and the structure-specialized
  kernels of :mod:`cascade_ilc._kernels`;
- :mod:`._disturbances`: :class:`DisturbanceDraw` and the blocks of disturbances handed
  to the kernel;
- :mod:`._driver`: a controller's request checked and run, its state handed back;
- :mod:`._ensemble`: ensembles (at once, member by member, or on an executor) and
  :func:`perturbed_plants`;
- :mod:`._summary`: :func:`sae_summary`.

Memory. ``keep="all"`` keeps every batch; ``keep=n`` every ``n``-th batch and the
last; ``keep="sae"`` the SAE and RMSE of every batch and the signals of the last one.
With :class:`DisturbanceDraw` the disturbances are drawn batch by batch (the same
numbers as :meth:`Disturbances.draw <cascade_ilc.simulation.Disturbances.draw>`), so
memory does not grow with the number of batches unless signals are kept: blocks of
whole batches (a few MB) are drawn on the calling thread just before the kernel runs
them, and a stage without noise is not drawn at all.
"""

from __future__ import annotations

from ._compiled import compiled_available
from ._disturbances import DisturbanceDraw
from ._ensemble import perturbed_plants
from ._summary import SaeSummary, sae_summary

__all__ = [
    "DisturbanceDraw",
    "SaeSummary",
    "compiled_available",
    "perturbed_plants",
    "sae_summary",
]
