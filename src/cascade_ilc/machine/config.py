"""The ``[machine]`` table of a scenario file: where the signals are, and the timing.

One table configures both sides: the controller (``cascade-ilc control``) reads the
node ids, the deadline, the input bounds, the heartbeat and the security settings; the
simulated machine (``cascade-ilc machine-sim``) reads the period, the deadline, the
fallback, the safe input and the heartbeat timeout. Every key is optional::

    [machine]
    endpoint = "opc.tcp://127.0.0.1:4840"   # the command line's --endpoint overrides it
    solution = "solution2"        # the scenario's solution to run (default: its first)
    period = 0.02                 # s between samples
    deadline = 0.015              # s after a sample is published by which u(t) must be in
    fallback = "hold"             # at a missed deadline: "hold" the last input or "safe"
    safe_u = 0.0                  # the safe input (and the machine's input before any)
    u = { lower = -3, upper = 13 }          # bounds the controller clamps u to
    heartbeat = { period = 0.1, timeout = 1.0 }   # s
    transport = "subscription"    # or "polling"
    publishing_interval = 0.002   # s, of the subscription (also the polling interval)
    queue_size = 16               # of every monitored item
    connect_timeout = 5.0         # s per connection attempt
    backoff = { first = 0.2, max = 5.0, attempts = 20 }   # reconnection
    learn_incomplete = false      # learn the complete samples of an aborted cycle
    [machine.nodes]               # node ids (default "ns=2;s=<name>", the simulator's)
    y0 = "ns=3;s=CavityPressure"
    [machine.security]
    policy = "Basic256Sha256"     # or "None" (default)
    mode = "SignAndEncrypt"       # or "Sign"
    certificate = "client.der"    # the controller's (files relative to the scenario file)
    private_key = "client.pem"
    server_certificate = "server.der"        # optional: taken from the endpoint otherwise
    server_private_key = "server.pem"        # the simulator's own (machine-sim only)
    user = "operator"             # optional user name
    password_env = "CASCADE_ILC_PASSWORD"    # the environment variable holding the password
"""

from __future__ import annotations

import ipaddress
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from .._arrays import integer
from ..exceptions import CascadeILCError

__all__ = [
    "SIGNAL_NODES",
    "MachineConfig",
    "MachineError",
    "Security",
    "is_loopback",
    "load_machine_config",
    "machine_config",
]


class MachineError(CascadeILCError, ValueError):
    """A bad ``[machine]`` setting, or a machine that does not answer as configured."""


#: Every node of the layout other than the outputs ``y0 .. y{S-1}``, with its OPC UA
#: data type and who writes it (``"machine"`` or ``"controller"``).
SIGNAL_NODES = {
    "cycle": ("Int64", "machine"),
    "state": ("String", "machine"),
    "t": ("Int64", "machine"),
    "t_applied": ("Int64", "machine"),
    "u": ("Double", "machine"),
    "flag": ("Int32", "machine"),
    "late": ("Int64", "machine"),
    "missing": ("Int64", "machine"),
    "u_in": ("Double", "controller"),
    "u_index": ("Int64", "controller"),
    "heartbeat": ("Int64", "controller"),
}

_POLICIES = ("None", "Basic256Sha256")
_SECONDS = (
    "period",
    "deadline",
    "heartbeat_period",
    "heartbeat_timeout",
    "publishing_interval",
    "connect_timeout",
    "backoff_first",
    "backoff_max",
)
_MODES = ("Sign", "SignAndEncrypt")


@dataclass(frozen=True)
class Security:
    """How a connection is secured (``[machine.security]``).

    Attributes
    ----------
    policy : {"None", "Basic256Sha256"}
        Security policy.
    mode : {"Sign", "SignAndEncrypt"}
        Message security mode (with ``Basic256Sha256``).
    certificate, private_key : pathlib.Path or None
        The controller's certificate (DER or PEM) and private key (PEM).
    server_certificate : pathlib.Path or None
        The server's certificate; taken from the endpoint when omitted.
    server_private_key : pathlib.Path or None
        The simulated machine's key (``machine-sim`` only).
    user : str or None
        User name; the password is read from the environment variable ``password_env``.
    password_env : str
        Environment variable holding the password.
    """

    policy: str = "None"
    mode: str = "SignAndEncrypt"
    certificate: Path | None = None
    private_key: Path | None = None
    server_certificate: Path | None = None
    server_private_key: Path | None = None
    user: str | None = None
    password_env: str = "CASCADE_ILC_PASSWORD"

    def __post_init__(self) -> None:
        if self.policy not in _POLICIES:
            raise MachineError(
                f"machine.security.policy must be one of {_POLICIES}, got {self.policy!r}"
            )
        if self.mode not in _MODES:
            raise MachineError(f"machine.security.mode must be one of {_MODES}, got {self.mode!r}")

    @property
    def encrypted(self) -> bool:
        """Whether messages are signed (and maybe encrypted)."""
        return self.policy != "None"


def _default_nodes(stages: int) -> dict[str, str]:
    names = [f"y{i}" for i in range(stages)] + list(SIGNAL_NODES)
    return {name: f"ns=2;s={name}" for name in names}


@dataclass(frozen=True)
class MachineConfig:
    """Settings of a live run against a machine (the ``[machine]`` table).

    Attributes
    ----------
    stages : int
        Number of stages ``S`` of the scenario (outputs ``y0 .. y{S-1}``).
    endpoint : str
        ``opc.tcp://host:port`` of the machine.
    solution : str or None
        The scenario's solution to run; ``None`` for its first.
    period : float
        Seconds between samples of the machine.
    deadline : float
        Seconds after a sample's measurements are published by which its input must be
        written; at most ``period``.
    fallback : {"hold", "safe"}
        What the machine applies at a missed deadline.
    safe_u : float
        The safe input.
    u_lower, u_upper : float
        Bounds the controller clamps its input to.
    heartbeat_period, heartbeat_timeout : float
        Seconds between the controller's heartbeats; seconds of silence after which the
        machine applies the safe input and faults the cycle.
    transport : {"subscription", "polling"}
        How the controller receives the measurements.
    publishing_interval : float
        Seconds: the subscription's publishing interval (or the polling interval).
    queue_size : int
        Queue size of every monitored item.
    connect_timeout : float
        Seconds per connection attempt.
    backoff_first, backoff_max : float
        First and longest wait between reconnection attempts (doubling in between).
    backoff_attempts : int
        Attempts before the controller gives up.
    learn_incomplete : bool
        Learn the complete samples of an aborted cycle (default: not at all).
    nodes : dict of str to str
        Node id of every signal.
    security : Security
        Connection security.
    """

    stages: int
    endpoint: str = "opc.tcp://127.0.0.1:4840"
    solution: str | None = None
    period: float = 0.02
    deadline: float = 0.015
    fallback: str = "hold"
    safe_u: float = 0.0
    u_lower: float = -math.inf
    u_upper: float = math.inf
    heartbeat_period: float = 0.1
    heartbeat_timeout: float = 1.0
    transport: str = "subscription"
    publishing_interval: float = 0.002
    queue_size: int = 16
    connect_timeout: float = 5.0
    backoff_first: float = 0.2
    backoff_max: float = 5.0
    backoff_attempts: int = 20
    learn_incomplete: bool = False
    nodes: dict[str, str] = field(default_factory=dict)
    security: Security = field(default_factory=Security)

    def __post_init__(self) -> None:
        integer("stages", self.stages, MachineError, minimum=2)
        check_endpoint(self.endpoint)
        for name in _SECONDS:
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not (0 < value < math.inf)
            ):
                raise MachineError(f"machine.{name} must be a number of seconds > 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.deadline > self.period:
            raise MachineError(
                f"machine.deadline ({self.deadline} s) must not exceed machine.period "
                f"({self.period} s): an input is due before the next sample"
            )
        if self.heartbeat_timeout <= self.heartbeat_period:
            raise MachineError(
                f"machine.heartbeat.timeout ({self.heartbeat_timeout} s) must exceed its period "
                f"({self.heartbeat_period} s)"
            )
        if self.fallback not in ("hold", "safe"):
            raise MachineError(f"machine.fallback must be 'hold' or 'safe', got {self.fallback!r}")
        if self.transport not in ("subscription", "polling"):
            raise MachineError(
                f"machine.transport must be 'subscription' or 'polling', got {self.transport!r}"
            )
        for name in ("safe_u", "u_lower", "u_upper"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
                raise MachineError(f"machine.{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not self.u_lower <= self.safe_u <= self.u_upper:
            raise MachineError(
                f"machine.safe_u = {self.safe_u} must lie within the input bounds "
                f"[{self.u_lower}, {self.u_upper}]"
            )
        for name, low in (("queue_size", 1), ("backoff_attempts", 1)):
            integer(f"machine.{name}", getattr(self, name), MachineError, minimum=low)
        if not isinstance(self.learn_incomplete, bool):
            raise MachineError(
                f"machine.learn_incomplete must be true or false, got {self.learn_incomplete!r}"
            )
        if not isinstance(self.security, Security):
            raise MachineError(f"security must be a Security, got {type(self.security).__name__}")
        nodes = _default_nodes(self.stages)
        given = dict(self.nodes)
        unknown = sorted(set(given) - set(nodes))
        if unknown:
            raise MachineError(
                f"unknown node machine.nodes.{unknown[0]}; expected one of: {', '.join(nodes)}"
            )
        for name, value in given.items():
            if not isinstance(value, str) or not value.strip():
                raise MachineError(f"machine.nodes.{name} must be a node id string, got {value!r}")
        nodes.update(given)
        object.__setattr__(self, "nodes", nodes)

    @property
    def outputs(self) -> tuple[str, ...]:
        """Names of the measured outputs, ``y0 .. y{S-1}``."""
        return tuple(f"y{i}" for i in range(self.stages))

    def with_endpoint(self, endpoint: str | None) -> MachineConfig:
        """The same settings with another endpoint (``None``: unchanged).

        Parameters
        ----------
        endpoint : str or None
            ``opc.tcp://host:port``.

        Returns
        -------
        MachineConfig
            The new settings.
        """
        return self if endpoint is None else replace(self, endpoint=endpoint)


def check_endpoint(endpoint: Any) -> str:
    """Refuse anything but ``opc.tcp://host:port``; return the host.

    Parameters
    ----------
    endpoint : Any
        The endpoint, as read from a file or the command line.

    Returns
    -------
    str
        The host name of the endpoint.

    Raises
    ------
    MachineError
        If ``endpoint`` is not a string of the form ``opc.tcp://host:port``.
    """
    if not isinstance(endpoint, str):
        raise MachineError(f"endpoint must be a string opc.tcp://host:port, got {endpoint!r}")
    url = urlparse(endpoint)
    try:
        port = url.port
    except ValueError:
        port = None
    if url.scheme != "opc.tcp" or not url.hostname or port is None:
        raise MachineError(f"endpoint must look like opc.tcp://host:port, got {endpoint!r}")
    return url.hostname


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint's host is this computer's loopback interface.

    Parameters
    ----------
    endpoint : str
        ``opc.tcp://host:port``.

    Returns
    -------
    bool
        ``True`` for ``localhost`` and addresses in 127.0.0.0/8 or ``::1``.
    """
    host = check_endpoint(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _number(table: Mapping[str, Any], key: str, path: str) -> Any:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MachineError(f"{path}.{key} must be a number, got {value!r}")
    return value


def _sub(table: Mapping[str, Any], key: str, allowed: set[str], path: str) -> dict[str, Any]:
    value = table.get(key, {})
    if not isinstance(value, Mapping):
        raise MachineError(f"{path}.{key} must be a table, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise MachineError(
            f"unknown key {path}.{key}.{unknown[0]}; expected one of: {', '.join(sorted(allowed))}"
        )
    return dict(value)


_PLAIN = {
    "endpoint": str, "solution": str, "period": float, "deadline": float, "fallback": str,
    "safe_u": float, "transport": str, "publishing_interval": float, "queue_size": int,
    "connect_timeout": float, "learn_incomplete": bool,
}  # fmt: skip
_TABLES = {
    "u": ({"lower", "upper"}, {"lower": "u_lower", "upper": "u_upper"}),
    "heartbeat": ({"period", "timeout"},
                  {"period": "heartbeat_period", "timeout": "heartbeat_timeout"}),
    "backoff": ({"first", "max", "attempts"},
                {"first": "backoff_first", "max": "backoff_max", "attempts": "backoff_attempts"}),
}  # fmt: skip
_SECURITY = {"policy", "mode", "certificate", "private_key", "server_certificate",
             "server_private_key", "user", "password_env"}  # fmt: skip


def machine_config(
    data: Mapping[str, Any] | None, stages: int, base_dir: str | Path | None = None
) -> MachineConfig:
    """Validate a ``[machine]`` table (the layout in the module docstring).

    Parameters
    ----------
    data : mapping or None
        The table as read from TOML; ``None`` for every default.
    stages : int
        Number of stages of the scenario.
    base_dir : str or pathlib.Path, optional
        Where relative certificate and key files are looked up.

    Returns
    -------
    MachineConfig
        The settings.

    Raises
    ------
    MachineError
        Naming the key that is unknown or bad.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise MachineError(f"machine must be a table, got {type(data).__name__}")
    allowed = set(_PLAIN) | set(_TABLES) | {"nodes", "security"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise MachineError(
            f"unknown key machine.{unknown[0]}; expected one of: {', '.join(sorted(allowed))}"
        )
    kw: dict[str, Any] = {}
    for key, kind in _PLAIN.items():
        if key not in data:
            continue
        value = _number(data, key, "machine") if kind is float else data[key]
        if kind is not float and (
            isinstance(value, bool) != (kind is bool) or not isinstance(value, kind)
        ):
            raise MachineError(f"machine.{key} must be a {kind.__name__}, got {value!r}")
        kw[key] = value
    for key, (keys, names) in _TABLES.items():
        sub = _sub(data, key, keys, "machine")
        for k, v in sub.items():
            kw[names[k]] = v if k == "attempts" else _number(sub, k, f"machine.{key}")
    kw["nodes"] = _sub(data, "nodes", set(_default_nodes(stages)), "machine")
    sec = _sub(data, "security", _SECURITY, "machine")
    base = Path(base_dir or ".")
    for key in ("certificate", "private_key", "server_certificate", "server_private_key"):
        if key in sec:
            if not isinstance(sec[key], str):
                raise MachineError(f"machine.security.{key} must be a file name, got {sec[key]!r}")
            sec[key] = base / sec[key]
    for key in ("policy", "mode", "user", "password_env"):
        if key in sec and not isinstance(sec[key], str):
            raise MachineError(f"machine.security.{key} must be a string, got {sec[key]!r}")
    kw["security"] = Security(**sec)
    return MachineConfig(stages=stages, **kw)


def load_machine_config(path: str | Path, stages: int) -> MachineConfig:
    """Read the ``[machine]`` table of a scenario file (defaults when it has none).

    Parameters
    ----------
    path : str or pathlib.Path
        The scenario file (already validated by :func:`cascade_ilc.scenarios.load_scenario`).
    stages : int
        Number of stages of its scenario.

    Returns
    -------
    MachineConfig
        The settings.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise MachineError(f"{path}: cannot read the scenario file: {exc}") from None
    try:
        return machine_config(data.get("machine"), stages, base_dir=path.parent)
    except MachineError as exc:
        raise MachineError(f"{path}: {exc}") from None
