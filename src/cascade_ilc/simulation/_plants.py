"""True processes: the step interface :class:`BatchPlant` and the plants that implement it."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._arrays import finite_number, integer, to_float_array
from ..exceptions import SimulationError
from ..models import Cascade

#: Magnitude beyond which a run is declared divergent and stopped (before overflow).
DIVERGENCE_LIMIT = 1e100


@runtime_checkable
class BatchPlant(Protocol):
    """Step interface of a true process of ``S`` stages, in the causal order of docs/conventions.md.

    Per batch the simulator calls ``start_batch()`` once, then for ``t = 0..T``:
    ``y = measure(d)`` (the outputs ``y_0..y_{S-2}``, which depend on their inputs up
    to ``t - 1`` only), then ``y_inner = apply(u, d)`` (the innermost output after
    ``u(t)`` is applied). ``d`` holds the disturbances of that sample, one per stage; a
    plant may use them as equation errors or ignore them. Any nonlinear plant with
    ``stages`` and these three methods can be simulated.

    A plant whose actuator may change the input (limits, a rate limit) also has an
    attribute ``applied_input``: the ``u`` it really applied at the last
    :meth:`apply`. :func:`simulate` reports it to the controller
    (:meth:`~cascade_ilc.controllers.BatchController.report_applied`).
    """

    stages: int

    def start_batch(self) -> None:
        """Return to rest: every signal is 0 for ``t < 0``."""

    def measure(self, d: np.ndarray) -> Any:
        """Advance the outer stages to the new sample and return their outputs.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances ``d_0..d_{S-1}`` of this sample (equation errors for a CARMA
            plant); a plant may ignore them.

        Returns
        -------
        float or sequence of float
            ``y0(t, k)`` for two stages; ``y_0(t)..y_{S-2}(t)`` for ``S`` stages.
        """

    def apply(self, u: float, d: np.ndarray) -> float:
        """Apply ``u(t)`` to the innermost stage and return its output.

        Parameters
        ----------
        u : float
            Input ``u(t, k)`` computed by the controller.
        d : numpy.ndarray
            Disturbances of this sample, as given to :meth:`measure`.

        Returns
        -------
        float
            ``y_{S-1}(t, k)`` (``y1`` of a two-stage cascade) once ``u(t, k)`` is
            applied.
        """


class CascadePlant:
    """A CARMA cascade as a true process, (1)-(2): ``A_i y_i = B_i y_{i+1} + d_i``.

    The innermost stage is driven by ``u``. Any number of stages and any orders (they
    may differ from the design model).

    Parameters
    ----------
    cascade : Cascade
        The true process.
    """

    def __init__(self, cascade: Cascade):
        if not isinstance(cascade, Cascade):
            raise SimulationError(f"cascade must be a Cascade, got {type(cascade).__name__}")
        self.cascade = cascade
        self.stages = len(cascade.stages)
        # per stage: y_i(t-1), ..., y_i(t-n_i) and its input x_i(t), ..., x_i(t-m_i)
        self._y = [np.zeros(st.n) for st in cascade.stages]
        self._x = [np.zeros(st.m + 1) for st in cascade.stages]
        self._checked: tuple[Any, list[float]] = (None, [])

    @staticmethod
    def _push(buf: np.ndarray, value: float) -> None:
        if buf.size:
            buf[1:] = buf[:-1]
            buf[0] = value

    def start_batch(self) -> None:
        """Return to rest."""
        for buf in (*self._y, *self._x):
            buf[:] = 0.0

    def _advance(self, i: int, x: float, d: float) -> float:
        self._push(self._x[i], x)
        y = self.cascade.stages[i]._output(self._y[i], self._x[i], d)  # may overflow to inf
        self._push(self._y[i], y)
        return y

    def _disturbance(self, d: Any, *, again: bool = False) -> list[float]:
        """``d`` as ``S`` finite numbers; ``again``: apply() given what measure() checked."""
        if again and d is self._checked[0]:
            return self._checked[1]
        arr = to_float_array("d", d, SimulationError, "a sequence of numbers, one per stage")
        if arr.shape != (self.stages,):
            raise SimulationError(
                f"d must hold one disturbance per stage ({self.stages}), got {d!r}"
            )
        values = arr.tolist()
        if not all(map(math.isfinite, values)):
            raise SimulationError(f"d must be finite, got {values}")
        self._checked = (d, values)
        return values

    def measure(self, d: np.ndarray) -> float | list[float]:
        """Outputs of the strictly proper stages at ``t``, from (1).

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances ``d_i(t, k)`` of this sample, one per stage (equation errors).

        Returns
        -------
        float or list of float
            ``y_i(t) = -sum_j a_{i,j} y_i(t-j) + sum_{j>=1} b_{i,j} y_{i+1}(t-j) + d_i(t)``
            for ``i = 0..S-2``, innermost first computed (a float for two stages).
        """
        S = self.stages
        d = self._disturbance(d)
        ys = [0.0] * (S - 1)
        for i in range(S - 2, -1, -1):
            # slot for y_{i+1}(t): b_{i,0} = 0, so it is filled (for the record) later
            x_now = ys[i + 1] if i + 1 < S - 1 else 0.0
            ys[i] = self._advance(i, x_now, d[i])
        return ys[0] if S == 2 else ys

    def apply(self, u: float, d: np.ndarray) -> float:
        """Innermost output ``y_{S-1}(t)`` from (2) once ``u(t)`` is applied.

        Parameters
        ----------
        u : float
            Input ``u(t, k)``.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors); the innermost's is used.

        Returns
        -------
        float
            ``y(t) = -sum_j a_j y(t-j) + sum_j b_j u(t-j) + d(t)``, (2).
        """
        S = self.stages
        u = finite_number("u", u, SimulationError)
        y = self._advance(S - 1, u, self._disturbance(d, again=True)[S - 1])
        self._x[S - 2][0] = y
        return y


def _limit(name: str, value: Any) -> float:
    x = to_float_array(name, value, SimulationError, "a number")
    if x.ndim != 0 or np.isnan(x):
        raise SimulationError(f"{name} must be a number (±inf for none), got {value!r}")
    return float(x)


class SaturatingPlant:
    """An actuator with limits the controller may not know, in front of a plant.

    ``apply(u)`` applies ``clip(u(t), u(t-1) - rate, u(t-1) + rate)`` clipped to
    ``[lower, upper]`` (``u(-1) = 0``: a batch starts from rest), and keeps it in
    :attr:`applied_input`, which :func:`simulate` reports to the controller.

    Parameters
    ----------
    plant : BatchPlant
        The process behind the actuator.
    lower, upper : float, optional
        Limits of the applied input (``-inf`` / ``inf``: none).
    rate : float, optional
        Largest ``|u(t) - u(t-1)|`` the actuator can follow, ``> 0`` (``inf``: none).
    """

    def __init__(
        self, plant: BatchPlant, lower: float = -np.inf, upper: float = np.inf, rate=np.inf
    ):
        if not isinstance(plant, BatchPlant):
            raise SimulationError(f"plant must be a BatchPlant, got {type(plant).__name__}")
        self.plant = plant
        self.lower, self.upper = _limit("lower", lower), _limit("upper", upper)
        self.rate = _limit("rate", rate)
        if not self.lower < self.upper or not self.rate > 0:
            raise SimulationError(
                f"need lower < upper and rate > 0, got lower = {lower}, upper = {upper}, "
                f"rate = {rate}"
            )
        self.applied_input: float | None = None
        self._last = 0.0

    @property
    def stages(self) -> int:
        """Number of stages of the plant."""
        return self.plant.stages

    def start_batch(self) -> None:
        """Return to rest (the actuator too)."""
        self.plant.start_batch()
        self._last = 0.0
        self.applied_input = None

    def measure(self, d: np.ndarray) -> Any:
        """The plant's outer outputs, unchanged.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float or sequence of float
            As the plant's :meth:`BatchPlant.measure`.
        """
        return self.plant.measure(d)

    def apply(self, u: float, d: np.ndarray) -> float:
        """Clip ``u`` as the actuator does, apply it, return the innermost output.

        Parameters
        ----------
        u : float
            Input asked for by the controller.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float
            The plant's innermost output for the applied input.
        """
        ua = min(max(u, self._last - self.rate), self._last + self.rate)
        ua = min(max(ua, self.lower), self.upper)
        self._last = self.applied_input = float(ua)
        return self.plant.apply(self.applied_input, d)


class FaultyPlant:
    """A plant whose sensors fail at given samples: to test fault policies.

    Parameters
    ----------
    plant : BatchPlant
        The process; its state is not touched by a glitch.
    glitches : mapping of (int, int, int) to float
        ``{(cycle, t, i): value}``: in the ``cycle``-th batch run on this plant
        (counted from 0 by :meth:`start_batch`), the measured ``y_i(t)`` reads
        ``value`` (NaN, an infinity, an outlier) instead of the plant's output.
    """

    def __init__(self, plant: BatchPlant, glitches: Mapping[tuple[int, int, int], float]):
        if not isinstance(plant, BatchPlant):
            raise SimulationError(f"plant must be a BatchPlant, got {type(plant).__name__}")
        if not isinstance(glitches, Mapping):
            raise SimulationError(
                f"glitches must map (cycle, t, stage) to a value, got {type(glitches).__name__}"
            )
        S = _plant_stages(plant)
        table = {}
        for key, value in glitches.items():
            ok = isinstance(key, tuple) and len(key) == 3
            ok = ok and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in key)
            if not ok or key[2] >= S:
                raise SimulationError(
                    f"glitches keys must be (cycle, t, stage) with integers >= 0 and stage < "
                    f"{S}, got {key!r}"
                )
            table[key] = float(to_float_array(f"glitches[{key}]", value, SimulationError))
        self.plant = plant
        self.glitches = table
        self._cycle = -1
        self._t = -1

    @property
    def stages(self) -> int:
        """Number of stages of the plant."""
        return self.plant.stages

    @property
    def applied_input(self) -> float | None:
        """The wrapped plant's applied input, if it reports one."""
        return getattr(self.plant, "applied_input", None)

    def start_batch(self) -> None:
        """Return to rest; the next batch is the next cycle."""
        self.plant.start_batch()
        self._cycle += 1
        self._t = -1

    def measure(self, d: np.ndarray) -> Any:
        """The plant's outer outputs, with this sample's glitches.

        Parameters
        ----------
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float or list of float
            As the plant's, some replaced.
        """
        self._t += 1
        ys = self.plant.measure(d)
        out = [float(v) for v in np.atleast_1d(np.asarray(ys, dtype=float))]
        for i in range(len(out)):
            out[i] = self.glitches.get((self._cycle, self._t, i), out[i])
        return out[0] if self.stages == 2 else out

    def apply(self, u: float, d: np.ndarray) -> float:
        """Apply ``u``; the innermost output, with this sample's glitch.

        Parameters
        ----------
        u : float
            Input.
        d : numpy.ndarray
            Disturbances of this sample, one per stage (equation errors).

        Returns
        -------
        float
            As the plant's, or the glitch.
        """
        y = self.plant.apply(u, d)
        return self.glitches.get((self._cycle, self._t, self.stages - 1), y)


def _plant_stages(plant: BatchPlant) -> int:
    return integer("plant.stages", getattr(plant, "stages", None), SimulationError, minimum=2)
