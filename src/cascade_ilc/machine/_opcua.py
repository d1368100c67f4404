"""The optional OPC UA stack, imported only when a machine is run (extra ``opcua``)."""

from __future__ import annotations

try:
    import asyncua
    from asyncua import Client, Server, ua
except ImportError as exc:  # pragma: no cover - the test extra installs it
    raise ImportError(
        "cascade_ilc.machine needs asyncua and cryptography: pip install 'cascade-ilc[opcua]'"
    ) from exc

__all__ = ["Client", "Server", "asyncua", "ua"]
