"""The simulated machine: a scenario's true process behind an OPC UA server.

One cycle after another (with a pause between), sample by sample: publish the outer
outputs ``y_0..y_{S-2}(t)`` and then ``t``; take the input written for ``t``
(``u_in``, then ``u_index = t``, in one write request) by the deadline, otherwise apply
the fallback and flag the sample; apply it, publish ``u``, ``y_{S-1}(t)``, the flag and
the counts, then ``t_applied = t``. With ``lockstep`` the machine waits for every input
(a deterministic run); the heartbeat still counts. If the controller's heartbeat is
silent for longer than its timeout, the machine applies the safe input and ends the
cycle as ``faulted``; it starts a cycle only while the heartbeat is alive.

The noise of cycle ``c`` is that of batch ``c`` of a campaign with the same seed
(:func:`cascade_ilc.campaign.batch_disturbances`), whatever happened to the cycles
before: a cycle that faulted does not shift the noise of the next ones.
"""

from __future__ import annotations

import asyncio
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..campaign import batch_disturbances
from ..scenarios import Scenario
from ..simulation import BatchPlant, CascadePlant, FaultyPlant
from ._opcua import Server, ua
from .config import SIGNAL_NODES, MachineConfig, MachineError

__all__ = ["FLAG_HELD", "FLAG_OK", "FLAG_SAFE", "SimulatedMachine", "serve_machine"]

#: ``flag`` of a sample: its input arrived in time.
FLAG_OK = 0
#: ``flag``: the input was late or missing and the last one was held.
FLAG_HELD = 1
#: ``flag``: the safe input was applied (a missed deadline, or the heartbeat stopped).
FLAG_SAFE = 2

_TYPES = {"Int64": ua.VariantType.Int64, "Int32": ua.VariantType.Int32,
          "Double": ua.VariantType.Double, "String": ua.VariantType.String}  # fmt: skip


def _node_id(text: str) -> ua.NodeId:
    return ua.NodeId.from_string(text)


class SimulatedMachine:
    """A scenario's true process (or a user's plant) as an OPC UA server.

    Parameters
    ----------
    scenario : Scenario
        Supplies ``T``, the true process and the disturbances.
    config : MachineConfig
        Endpoint, node ids, period, deadline, fallback, safe input, heartbeat timeout and
        security (the simulator uses ``server_certificate`` and ``server_private_key``;
        with ``Basic256Sha256`` it offers the Sign and the SignAndEncrypt endpoints, and
        with ``user`` set it admits only that user).
    lockstep : bool, optional
        Wait for every input instead of keeping the period (deterministic).
    seed : int, optional
        Seed of the noise; the scenario's by default.
    plant : BatchPlant, optional
        The true process; ``CascadePlant(scenario.plant)`` by default.
    cycles : int, optional
        Stop after this many cycles (default: run until stopped).
    pause : float, optional
        Seconds between cycles.
    glitches : mapping, optional
        ``{(cycle, t, stage): value}``: the sensor of ``stage`` reads ``value`` at
        sample ``t`` of ``cycle`` (1-based), e.g. NaN, to exercise the fault policy.
    log : callable, optional
        Called with a line of text per cycle (default: print to stdout).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: MachineConfig,
        *,
        lockstep: bool = False,
        seed: int | None = None,
        plant: BatchPlant | None = None,
        cycles: int | None = None,
        pause: float = 0.2,
        glitches: Mapping[tuple[int, int, int], float] | None = None,
        log: Callable[[str], None] | None = None,
    ):
        if not isinstance(scenario, Scenario):
            raise MachineError(f"scenario must be a Scenario, got {type(scenario).__name__}")
        if not isinstance(config, MachineConfig) or config.stages != scenario.stages:
            raise MachineError(
                f"config must be a MachineConfig for {scenario.stages} stages, got {config!r}"
            )
        self.scenario, self.config, self.lockstep = scenario, config, bool(lockstep)
        self.seed = scenario.seed if seed is None else int(seed)
        base = CascadePlant(scenario.plant) if plant is None else plant
        if getattr(base, "stages", None) != scenario.stages:
            raise MachineError(
                f"plant must be a BatchPlant of {scenario.stages} stages, got {plant!r}"
            )
        if glitches:
            base = FaultyPlant(base, {(c - 1, t, i): v for (c, t, i), v in glitches.items()})
        self.plant = base
        if cycles is not None and (isinstance(cycles, bool) or int(cycles) < 1):
            raise MachineError(f"cycles must be an integer >= 1 or None, got {cycles!r}")
        self.cycles = cycles
        if not (isinstance(pause, int | float) and 0 <= pause < math.inf):
            raise MachineError(f"pause must be a number of seconds >= 0, got {pause!r}")
        self.pause = float(pause)
        self.log = log or (lambda line: print(line, flush=True))
        self._ids = {name: _node_id(text) for name, text in config.nodes.items()}
        self._heartbeat = -math.inf  # loop time of the last heartbeat
        self._u_in = config.safe_u
        self._pending: int | None = None  # the sample whose input is awaited
        self._input: float | None = None
        self._arrived = asyncio.Event()
        self._late = 0

    # -- the address space -------------------------------------------------------------

    async def _build(self) -> Server:
        cfg = self.config
        server = Server()
        users = _users(cfg)
        if users is not None:
            server.iserver.user_manager = users
        await server.init()
        server.set_endpoint(cfg.endpoint)
        server.set_server_name("cascade-ilc simulated machine")
        sec = cfg.security
        if sec.encrypted:
            if sec.server_certificate is None or sec.server_private_key is None:
                raise MachineError(
                    "machine.security: an encrypted simulator needs server_certificate and "
                    "server_private_key"
                )
            # both modes of the policy: the controller chooses (never an unsecured endpoint)
            server.set_security_policy(
                [
                    ua.SecurityPolicyType.Basic256Sha256_Sign,
                    ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
                ]
            )
            await server.load_certificate(str(sec.server_certificate))
            await server.load_private_key(str(sec.server_private_key))
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace("urn:cascade-ilc:machine")
        machine = await server.nodes.objects.add_object(idx, "Machine")
        kinds = {name: "Double" for name in cfg.outputs}
        kinds.update({name: kind for name, (kind, _) in SIGNAL_NODES.items()})
        for name, kind in kinds.items():
            start = {"String": "idle", "Double": 0.0}.get(kind, -1 if name.startswith("t") else 0)
            node = await machine.add_variable(
                self._ids[name], name, ua.Variant(start, _TYPES[kind])
            )
            if SIGNAL_NODES.get(name, ("", ""))[1] == "controller":
                await node.set_writable()
        aspace = server.iserver.aspace
        for name, callback in (("u_in", self._on_u), ("u_index", self._on_index),
                               ("heartbeat", self._on_heartbeat)):  # fmt: skip
            aspace.add_datachange_callback(self._ids[name], ua.AttributeIds.Value, callback)
        self._server = server
        return server

    async def _write(self, **values: Any) -> None:
        """Write values in the order given (the controller relies on the order)."""
        for name, value in values.items():
            kind = "Double" if name.startswith("y") else SIGNAL_NODES[name][0]
            dv = ua.DataValue(ua.Variant(value, _TYPES[kind]))
            await self._server.write_attribute_value(self._ids[name], dv)

    async def _on_u(self, handle: int, value: ua.DataValue) -> None:
        self._u_in = float(value.Value.Value)

    async def _on_index(self, handle: int, value: ua.DataValue) -> None:
        index = int(value.Value.Value)
        if self._pending is not None and index == self._pending and self._input is None:
            self._input = self._u_in
            self._arrived.set()
        else:
            self._late += 1  # an input for a sample that is closed (or not yet open)

    async def _on_heartbeat(self, handle: int, value: ua.DataValue) -> None:
        self._heartbeat = asyncio.get_running_loop().time()

    def _alive(self) -> bool:
        return asyncio.get_running_loop().time() - self._heartbeat <= self.config.heartbeat_timeout

    # -- running -------------------------------------------------------------------------

    async def run(self, ready: Callable[[], None] | None = None) -> int:
        """Serve cycles until ``cycles`` are done (or forever).

        Parameters
        ----------
        ready : callable, optional
            Called once the server listens.

        Returns
        -------
        int
            Number of cycles run.
        """
        server = await self._build()
        async with server:
            self.log(f"machine listening on {self.config.endpoint}")
            if ready is not None:
                ready()
            c = 0
            while self.cycles is None or c < self.cycles:
                await self._write(state="idle")
                while not self._alive():  # a cycle starts only with a controller alive
                    await asyncio.sleep(0.01)
                c += 1
                self.log(f"cycle {c}: running")
                state, missing = await self._cycle(c)
                self.log(f"cycle {c}: {state}, {missing} missing, {self._late} late")
                await asyncio.sleep(self.pause)
        return c

    async def _cycle(self, c: int) -> tuple[str, int]:
        cfg, plant = self.config, self.plant
        S, T = self.scenario.stages, self.scenario.T
        d = batch_disturbances(self.scenario.disturbances, T, self.seed, c)
        plant.start_batch()
        self._late, missing, last = 0, 0, cfg.safe_u
        await self._write(t=-1, t_applied=-1, late=0, missing=0, flag=FLAG_OK, cycle=c)
        await self._write(state="running")
        loop = asyncio.get_running_loop()
        start = loop.time()
        for t in range(T + 1):
            if not self.lockstep:
                await asyncio.sleep(max(0.0, start + t * cfg.period - loop.time()))
            dt = d[:, t]
            outer = np.atleast_1d(np.asarray(plant.measure(dt), dtype=float))
            self._input, self._pending = None, t
            self._arrived.clear()
            await self._write(**{f"y{i}": float(outer[i]) for i in range(S - 1)}, t=t)
            kind, got = await self._wait(loop.time() + cfg.deadline)
            self._pending = None
            if kind == "lost":  # the heartbeat stopped: safe input, cycle faulted
                await self._write(u=cfg.safe_u, flag=FLAG_SAFE, t=-1, state="faulted")
                return "faulted", missing
            u, flag = got, FLAG_OK
            if kind == "missed":
                missing += 1
                u, flag = (last, FLAG_HELD) if cfg.fallback == "hold" else (cfg.safe_u, FLAG_SAFE)
            elif not math.isfinite(u):  # the controller wrote NaN: treated as no input
                u, flag = cfg.safe_u, FLAG_SAFE
            inner = float(plant.apply(u, dt))
            applied = getattr(plant, "applied_input", None)
            last = float(u if applied is None else applied)
            await self._write(
                u=last, **{f"y{S - 1}": inner}, flag=flag, missing=missing, late=self._late,
                t_applied=t,
            )  # fmt: skip
        await self._write(t=-1, state="done")
        return "done", missing

    async def _wait(self, deadline: float) -> tuple[str, float]:
        """Wait for the pending sample's input.

        ``("ok", u)``; ``("missed", nan)`` past the deadline; ``("lost", nan)`` when the
        heartbeat stopped.
        """
        loop = asyncio.get_running_loop()
        step = self.config.heartbeat_period
        while True:
            left = step if self.lockstep else min(step, deadline - loop.time())
            if left > 0:
                try:
                    await asyncio.wait_for(self._arrived.wait(), left)
                except TimeoutError:
                    pass
            if self._input is not None:
                return "ok", self._input
            if not self._alive():
                return "lost", math.nan
            if not self.lockstep and loop.time() >= deadline:
                return "missed", math.nan


def _users(config: MachineConfig) -> Any:
    """A user manager that admits only the configured user (``None``: anyone)."""
    sec = config.security
    if sec.user is None:
        return None
    from asyncua.crypto.permission_rules import User, UserRole

    secret = os.environ.get(sec.password_env)
    if secret is None:
        raise MachineError(
            f"machine.security.user is set but the environment variable {sec.password_env} "
            "holding the password is not"
        )

    class _OneUser:
        def get_user(self, iserver, username=None, password=None, certificate=None):
            if username == sec.user and password == secret:
                return User(role=UserRole.User)
            return None

    return _OneUser()


def serve_machine(machine: SimulatedMachine) -> int:
    """Run a simulated machine in this process until its cycles are done.

    Parameters
    ----------
    machine : SimulatedMachine
        The machine.

    Returns
    -------
    int
        Number of cycles run.
    """
    return asyncio.run(machine.run())
