"""The result (:class:`StageFit`, :class:`Identification`), its diagnostics and its files.

Fit % (NRMSE), Ljung-Box, the residual correlations, ``identification.json`` (written
and read back), ``model.toml`` and the complete scenario of :func:`scenario_toml`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import frozen
from .._files import _read_text
from ..exceptions import CascadeILCError, IdentificationError
from ..models import Cascade, SubProcess

__all__ = ["Identification", "StageFit", "scenario_toml"]

#: Largest ``identification.json`` read (bytes).
MAX_REPORT_BYTES = 64 * 2**20


@dataclass(frozen=True, eq=False)
class StageFit:
    """The identified model of one stage and its diagnostics.

    Attributes
    ----------
    name : str
        ``"y0"``, ...: the stage's output.
    input : str
        The stage's input signal.
    orders : tuple of int
        ``(na, nb, delay)``.
    A, B : numpy.ndarray
        The identified polynomials by lag, (3)-(6).
    theta : numpy.ndarray
        ``[a_1..a_na, b_delay..b_{delay+nb-1}]``.
    stderr : numpy.ndarray
        Standard errors of ``theta``.
    covariance : numpy.ndarray
        Covariance of ``theta``.
    noise_variance : float
        Variance of the non-repeatable equation error.
    profile : numpy.ndarray
        Estimated repeatable equation error ``d(t)`` (zeros for ``"none"``).
    fit : dict
        Fit % (NRMSE, ``100 (1 - ||y - ŷ|| / ||y - mean y||)``) keyed
        ``"simulation"``/``"prediction"`` then ``"training"``/``"held-out"``.
    ljung_box : dict
        ``statistic``, ``dof``, ``p_value`` of the residual whiteness test (NaN, with
        ``exact_fit: True``, when the fit is exact to rounding: nothing to test).
    autocorrelation : numpy.ndarray
        Residual autocorrelation at lags ``0..h``.
    cross_correlation : numpy.ndarray
        Residual/input cross-correlation at lags ``0..h`` (input leading).
    band : float
        Half-width of the confidence band of both correlations.
    criterion : tuple of dict
        The criterion table: ``na``, ``nb``, ``delay``, ``bic``, ``aic``, ``lobo``.
    """

    name: str
    input: str
    orders: tuple[int, int, int]
    A: np.ndarray
    B: np.ndarray
    theta: np.ndarray
    stderr: np.ndarray
    covariance: np.ndarray
    noise_variance: float
    profile: np.ndarray
    fit: dict[str, dict[str, float]]
    ljung_box: dict[str, float]
    autocorrelation: np.ndarray
    cross_correlation: np.ndarray
    band: float
    criterion: tuple[dict[str, float], ...] = ()

    @property
    def model(self) -> SubProcess:
        """The identified sub-process."""
        return SubProcess(self.A, self.B, f"{self.name} (identified)")

    @property
    def poles(self) -> np.ndarray:
        """Roots of ``A`` in ``z``."""
        return np.roots(self.A) if self.A.size > 1 else np.zeros(0)

    @property
    def zeros(self) -> np.ndarray:
        """Roots of ``B`` in ``z`` (the delay's zeros at the origin left out)."""
        b = np.trim_zeros(self.B)
        return np.roots(b) if b.size > 1 else np.zeros(0)

    @property
    def gain(self) -> float:
        """Steady-state gain ``B(1) / A(1)``."""
        return self.model.steady_state_gain()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report.

        Returns
        -------
        dict of str to Any
            Every attribute as plain lists, with the poles, zeros and gain.
        """
        na, nb, d = self.orders
        names = [f"a{j}" for j in range(1, na + 1)] + [f"b{j}" for j in range(d, d + nb)]
        cx = lambda z: [[float(v.real), float(v.imag)] for v in z]  # noqa: E731
        return {
            "output": self.name,
            "input": self.input,
            "orders": {"na": na, "nb": nb, "delay": d},
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "parameters": names,
            "theta": self.theta.tolist(),
            "stderr": self.stderr.tolist(),
            "covariance": self.covariance.tolist(),
            "noise_variance": self.noise_variance,
            "profile": self.profile.tolist(),
            "fit_percent": self.fit,
            "ljung_box": self.ljung_box,
            "autocorrelation": self.autocorrelation.tolist(),
            "cross_correlation": self.cross_correlation.tolist(),
            "band": self.band,
            "criterion": list(self.criterion),
            "poles": cx(self.poles),
            "zeros": cx(self.zeros),
            "gain": _finite(self.gain),
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class Identification:
    """Every stage identified from the same batches.

    Attributes
    ----------
    stages : tuple of StageFit
        Outermost first.
    disturbance : str
        The handling of repeatable disturbances (:data:`HANDLINGS`).
    criterion : str
        The order-selection criterion (:data:`CRITERIA`), or ``"given"``.
    validate : str
        ``"k-fold"`` or ``"last"``.
    batches : int
        Batches read.
    held_out : tuple of int
        Batches (0-based) held out from the final fit (``"last"``); empty for k-fold,
        where every batch is held out once.
    source : str
        Where the data came from.
    """

    stages: tuple[StageFit, ...]
    disturbance: str
    criterion: str
    validate: str
    batches: int
    held_out: tuple[int, ...] = ()
    source: str = ""

    @property
    def model(self) -> Cascade | SubProcess:
        """The identified cascade (a single :class:`SubProcess` for one stage)."""
        if len(self.stages) == 1:
            return self.stages[0].model
        return Cascade(tuple(s.model for s in self.stages))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report (``identification.json``).

        Returns
        -------
        dict of str to Any
            The settings and every stage's :meth:`StageFit.to_dict`.
        """
        return {
            "format": "cascade-ilc identification 1",
            "source": self.source,
            "disturbance": self.disturbance,
            "criterion": self.criterion,
            "validate": self.validate,
            "batches": self.batches,
            "held_out": list(self.held_out),
            "stages": [s.to_dict() for s in self.stages],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Identification:
        """Rebuild from :meth:`to_dict` (e.g. a read ``identification.json``).

        Parameters
        ----------
        data : mapping
            The report.

        Returns
        -------
        Identification
            The same identification.
        """
        try:
            if data.get("format") != "cascade-ilc identification 1":
                raise KeyError("format")
            stages = []
            for s in data["stages"]:
                o = s["orders"]
                stages.append(
                    StageFit(
                        name=s["output"],
                        input=s["input"],
                        orders=(int(o["na"]), int(o["nb"]), int(o["delay"])),
                        A=frozen(np.array(s["A"], float)),
                        B=frozen(np.array(s["B"], float)),
                        theta=frozen(np.array(s["theta"], float)),
                        stderr=frozen(np.array(s["stderr"], float)),
                        covariance=frozen(np.array(s["covariance"], float).reshape(
                            len(s["theta"]), len(s["theta"])
                        )),
                        noise_variance=float(s["noise_variance"]),
                        profile=frozen(np.array(s["profile"], float)),
                        fit=dict(s["fit_percent"]),
                        ljung_box=dict(s["ljung_box"]),
                        autocorrelation=frozen(np.array(s["autocorrelation"], float)),
                        cross_correlation=frozen(np.array(s["cross_correlation"], float)),
                        band=float(s["band"]),
                        criterion=tuple(s.get("criterion", ())),
                    )
                )  # fmt: skip
            return cls(
                stages=tuple(stages),
                disturbance=str(data["disturbance"]),
                criterion=str(data["criterion"]),
                validate=str(data["validate"]),
                batches=int(data["batches"]),
                held_out=tuple(int(k) for k in data["held_out"]),
                source=str(data.get("source", "")),
            )
        except KeyError as exc:  # a key of the format (or "format" itself)
            raise IdentificationError(
                f"not a cascade-ilc identification report: bad or missing {exc}"
            ) from None
        except (TypeError, ValueError, AttributeError):  # their messages may quote values
            raise IdentificationError(
                "not a cascade-ilc identification report: a value of the wrong type or shape"
            ) from None

    @classmethod
    def load(cls, path: str | Path) -> Identification:
        """Read an ``identification.json``.

        Parameters
        ----------
        path : str or pathlib.Path
            The file written by ``cascade-ilc identify``.

        Returns
        -------
        Identification
            The identification it holds.

        Raises
        ------
        IdentificationError
            If the file is not a regular file of at most 64 MiB, not JSON, or not a
            report; the message names the file, never what it holds.
        """
        p = Path(path)
        text = _read_text(p, "the identification report", MAX_REPORT_BYTES, IdentificationError)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:  # its message gives the line and column only
            raise IdentificationError(
                f"{p}: the identification report is not JSON: {exc}"
            ) from None
        except (RecursionError, ValueError):  # nesting, or an integer of too many digits
            raise IdentificationError(f"{p}: the identification report is not JSON") from None
        if not isinstance(data, dict):
            raise IdentificationError(f"{p}: not a cascade-ilc identification report")
        return cls.from_dict(data)

    def model_toml(self) -> str:
        """The identified stages as ``[[model.stages]]`` tables of a scenario file.

        Returns
        -------
        str
            TOML text to paste into a scenario.
        """
        lines = [
            f"# Identified by cascade-ilc from {self.source or 'recorded batches'} "
            f"({self.batches} batches, disturbance handling {self.disturbance!r}).",
        ]
        for s in self.stages:
            lines += [
                "",
                "[[model.stages]]",
                f'name = "{s.name} (identified, orders na={s.orders[0]}, nb={s.orders[1]}, '
                f'delay={s.orders[2]})"',
                f"A = {_toml_value(s.A.tolist())}",
                f"B = {_toml_value(s.B.tolist())}",
            ]
        return "\n".join(lines) + "\n"


# --- diagnostics ----------------------------------------------------------------------


def _nrmse_fit(y: list[np.ndarray], yhat: list[np.ndarray]) -> float:
    if not y:
        return float("nan")
    a, b = np.concatenate(y), np.concatenate(yhat)
    den = np.linalg.norm(a - a.mean())
    return float(100.0 * (1.0 - np.linalg.norm(a - b) / den)) if den > 0 else float("nan")


def _correlations(
    eps: list[np.ndarray], x: list[np.ndarray], h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pooled within-batch auto- and cross-correlation at lags 0..h (no pair spans a gap)."""
    mean_x = np.concatenate(x).mean()
    ee, ex = np.zeros(h + 1), np.zeros(h + 1)
    for e, u in zip(eps, x, strict=True):
        u = u - mean_x
        for tau in range(min(h, e.size - 1) + 1):
            ee[tau] += e[tau:] @ e[: e.size - tau]
            ex[tau] += e[tau:] @ u[: e.size - tau]  # e(t) against x(t - tau)
    e2 = ee[0]
    x2 = sum(float((u - mean_x) @ (u - mean_x)) for u in x)
    auto = ee / e2 if e2 > 0 else np.zeros(h + 1)
    cross = ex / math.sqrt(e2 * x2) if e2 > 0 and x2 > 0 else np.zeros(h + 1)
    return auto, cross


def _chdtrc(dof: int, q: float) -> float:
    """The chi-square survival function; scipy.special is imported only here."""
    import scipy.special

    return float(scipy.special.chdtrc(dof, q))


def _ljung_box(auto: np.ndarray, eps: list[np.ndarray]) -> dict[str, float]:
    """Ljung-Box ``Q = n (n + 2) Σ r_τ² / (n - τ)``, pooled: ``n - τ`` is the pairs at ``τ``.

    Compared with χ² of ``h`` degrees of freedom (the lags tested).
    """
    n = sum(e.size for e in eps)
    taus = np.arange(1, auto.size)
    pairs = np.array([sum(max(e.size - t, 0) for e in eps) for t in taus], dtype=float)
    q = float(n * (n + 2) * np.sum(auto[1:] ** 2 / np.maximum(pairs, 1.0)))
    h = int(taus.size)
    return {"statistic": q, "dof": h, "p_value": _chdtrc(h, q) if h else 1.0}


# --- TOML -----------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isfinite(v):
            return repr(v)
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, Sequence):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise IdentificationError(f"cannot write {v!r} to TOML")


def _toml_table(data: Mapping[str, Any], prefix: str) -> list[str]:
    def is_tables(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)

    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in data.items()
        if not (isinstance(v, Mapping) or is_tables(v))
    ]
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping):
            lines += ["", f"[{name}]", *_toml_table(v, name)]
        elif is_tables(v):
            for x in v:
                lines += ["", f"[[{name}]]", *_toml_table(x, name)]
    return lines


def scenario_toml(scenario: Any, model: Cascade, *, note: str = "") -> str:
    """A complete scenario file: ``scenario`` with its design model replaced by ``model``.

    Parameters
    ----------
    scenario : Scenario
        Gives the plant, horizons, weights, reference and disturbances.
    model : Cascade
        The identified model (as many stages as the scenario's plant).
    note : str, optional
        Appended to the scenario's notes.

    Returns
    -------
    str
        TOML text that :func:`~cascade_ilc.scenarios.load_scenario` reads back.
    """
    from dataclasses import replace

    from ..scenarios import Scenario

    if not isinstance(scenario, Scenario):
        raise IdentificationError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    notes = (*scenario.notes, note) if note else scenario.notes
    try:
        new = replace(scenario, model=model, notes=notes)
    except CascadeILCError as exc:
        raise IdentificationError(
            f"the identified model does not fit the scenario: {exc}"
        ) from None
    return "\n".join(_toml_table(new.to_dict(), "")).lstrip() + "\n"
