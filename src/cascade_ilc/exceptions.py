"""The library's own exceptions.

Every error the library raises on bad input is one of these. They subclass the
built-in exceptions, so ``except ValueError`` keeps working, and their messages name
the argument, the value, and what was expected.
"""

from __future__ import annotations

__all__ = [
    "ArgumentTypeError",
    "CallOrderError",
    "CascadeILCError",
    "DesignError",
    "IdentificationError",
    "ModelError",
    "PlottingError",
    "ScenarioError",
    "SimulationError",
    "StoreError",
    "SweepError",
]


class CascadeILCError(Exception):
    """Base class of every exception raised by :mod:`cascade_ilc`."""


class ModelError(CascadeILCError, ValueError):
    """A polynomial model breaks an assumption of the paper (section 2.1)."""


class DesignError(CascadeILCError, ValueError):
    """Design parameters (horizons, weights) break an assumption of section 3."""


class CallOrderError(CascadeILCError, RuntimeError):
    """A step-by-step controller was called out of the causal order of a sample."""


class SimulationError(CascadeILCError, ValueError):
    """Simulation inputs (reference, disturbances, plant) are inconsistent."""


class ScenarioError(CascadeILCError, ValueError):
    """A scenario file or dictionary is malformed; the message names the key."""


class ArgumentTypeError(CascadeILCError, TypeError):
    """An argument is not of the kind expected (e.g. not a figure or a result)."""


class PlottingError(CascadeILCError, ValueError):
    """A plotting argument (batch numbers, axes, file name) is out of range."""


class StoreError(CascadeILCError, ValueError):
    """A learning store (:mod:`cascade_ilc.store`) is unusable or belongs to another design."""


class SweepError(CascadeILCError, ValueError):
    """A sweep description or its results file is not valid (:mod:`cascade_ilc.sweep`)."""


class NumericalError(CascadeILCError, ArithmeticError):
    """A numerical method failed on well-formed input (e.g. an SVD that does not converge)."""


class IdentificationError(CascadeILCError, ValueError):
    """Recorded batches or identification settings are unusable; the message names them."""
