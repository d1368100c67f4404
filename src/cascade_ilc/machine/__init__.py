"""Live control of a machine over OPC UA, and a simulated machine to try it on.

``cascade-ilc machine-sim SCENARIO --endpoint opc.tcp://127.0.0.1:PORT`` runs a
scenario's true process as an OPC UA server (:class:`SimulatedMachine`);
``cascade-ilc control SCENARIO --endpoint URL --store learn.db`` runs the scenario's
controller against it, or against a real machine, as an OPC UA client
(:func:`run_control`). Both read the scenario's ``[machine]`` table
(:func:`machine_config`). The node layout, the timing protocol and security are in
docs/real_machine.md. Needs the ``opcua`` extra (``asyncua``, ``cryptography``); the
settings (:mod:`.config`) import without it.
"""

from __future__ import annotations

from typing import Any

from .config import (
    SIGNAL_NODES,
    MachineConfig,
    MachineError,
    Security,
    is_loopback,
    load_machine_config,
    machine_config,
)

__all__ = [
    "SIGNAL_NODES",
    "ControlReport",
    "MachineConfig",
    "MachineError",
    "Security",
    "SimulatedMachine",
    "certificate_uri",
    "is_loopback",
    "live_controller",
    "load_machine_config",
    "machine_config",
    "make_certificate",
    "plot_latency",
    "run_control",
    "serve_machine",
]

_LAZY = {
    "ControlReport": "client",
    "live_controller": "client",
    "run_control": "client",
    "SimulatedMachine": "server",
    "serve_machine": "server",
    "certificate_uri": "certificates",
    "make_certificate": "certificates",
    "plot_latency": "plots",
}


def __getattr__(name: str) -> Any:
    """Import the OPC UA parts only when used (they need the ``opcua`` extra)."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
