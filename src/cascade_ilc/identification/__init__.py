"""From recorded batches to a model: least-squares identification of each sub-process.

Each stage ``i`` of the cascade is the CARMA model ``A_i(q^-1) y_i = B_i(q^-1) x_i + d_i``
of (1)-(6), with ``x_i = y_{i+1}`` for the outer stages and ``x = u`` for the innermost.
It is fitted on its own, from many batches of its measured input and output, by least
squares on the equation error (QR and ``lstsq``, never the normal equations). Every batch
starts from rest (zeros before ``t = 0``, as in the simulation), so every sample of a
batch is a valid row of the regression with zero past; no regressor reaches across the
gap between two batches, and batches may have different lengths.

``B_i`` is written ``[0, ..., 0, b_d, ..., b_{d+nb-1}]``: ``d`` leading zeros (the input
delay; ``d >= 1`` for the outer stages, which are strictly proper, (4)) then ``nb``
coefficients. The orders ``(na, nb, d)`` are given, or chosen over a grid by BIC, AIC or
the leave-one-batch-out prediction error.

The repeatable disturbance (``d0`` of the paper, (44)) is not white: it biases a plain
fit. The handlings (``disturbance=``):

``"profile"`` (default)
    Estimate a free profile ``d(t)`` jointly (one parameter per sample time): the same as
    fitting on deviations from the mean batch at each ``t``. Anything repeatable is
    absorbed exactly.
``"difference"``
    Fit on batch-to-batch differences ``Δk`` (``y(t, k) - y(t, k-1)`` of consecutive
    batches, over their common length): anything repeatable cancels exactly, the ILC
    setting. The noise becomes MA(1) across batches; the covariance accounts for it.
    On closed-loop ILC data it is biased: the input of batch ``k`` depends, through the
    learning, on the noise of batch ``k - 1``, which is in the differenced residual.
``"offset"``, ``"batch-offset"``
    A constant, or a constant per batch.
``"none"``
    The plain fit.

After the fit, the repeatable profile ``d(t)`` (or offset) is estimated as the mean
equation residual of the training batches; it enters the one-step predictions and the
simulations of the fit figures. docs/identification.md compares the handlings.

The package holds one concept per private module, re-exported here: ``_data`` (the
batches and their readers), ``_fit`` (regression and the disturbance handlings),
``_orders`` (order selection), ``_identify`` (the entry point), ``_report`` (the
result, its diagnostics and files), ``_uncertainty`` (plausible plants) and
``_figures`` (figures, files and the fit table).
"""

from __future__ import annotations

from ..exceptions import IdentificationError
from ._data import BatchData, read_batches
from ._figures import fit_table, plot_identification, write_identification
from ._fit import HANDLINGS
from ._identify import identify
from ._orders import CRITERIA
from ._report import Identification, StageFit, scenario_toml
from ._uncertainty import PlantSet, UncertaintyReport, assess_uncertainty, plausible_plants

__all__ = [
    "CRITERIA",
    "HANDLINGS",
    "BatchData",
    "Identification",
    "IdentificationError",
    "PlantSet",
    "StageFit",
    "UncertaintyReport",
    "assess_uncertainty",
    "fit_table",
    "identify",
    "plausible_plants",
    "plot_identification",
    "read_batches",
    "scenario_toml",
    "write_identification",
]
