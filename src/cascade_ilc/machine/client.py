"""The controller as an OPC UA client: one sample of the law per sample of the machine.

Per sample ``t`` of a cycle (docs/conventions.md, "Signals and time"): wait for the
machine's ``t``, read ``y_0..y_{S-2}(t)``, compute ``u(t)`` with the scenario's
controller, clamp it to ``[u_lower, u_upper]`` (the clamped value is what the
controller stores, :meth:`~cascade_ilc.controllers.BatchController.report_applied`),
write ``u_in`` and ``u_index = t`` in one request, then wait for ``t_applied = t`` and
hand ``y_{S-1}(t)`` to the controller. A cycle whose input was not applied in time (the
machine's flag), that the controller joined in the middle, whose connection was lost,
that the machine faulted, or whose readings the fault policy aborted, is not learned
(unless ``learn_incomplete``); the controller holds the machine's input until the cycle
ends. Complete cycles are learned between cycles through a
:class:`~cascade_ilc.store.LearningStore`, so a restarted controller continues where it
stopped. The client writes only the ``u_in``, ``u_index`` and ``heartbeat`` nodes.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import integer
from ..controllers import BatchController
from ..exceptions import CascadeILCError
from ..faults import BatchAborted
from ..metrics import sae
from ..scenarios import Scenario, make_controller
from ..store import LearningStore
from ._opcua import Client, ua
from .config import SIGNAL_NODES, MachineConfig, MachineError, is_loopback

__all__ = ["ControlReport", "live_controller", "run_control"]

_TYPE_IDS = {"Int64": ua.ObjectIds.Int64, "Int32": ua.ObjectIds.Int32,
             "Double": ua.ObjectIds.Double, "String": ua.ObjectIds.String}  # fmt: skip


class _Lost(Exception):
    """The connection to the machine was lost (reconnect)."""


@dataclass(frozen=True)
class ControlReport:
    """What a run of :func:`run_control` did, cycle by cycle.

    Attributes
    ----------
    store : str
        The store file.
    name : str
        The store entry (the solution key).
    batches : int
        Complete batches the entry holds at the end.
    cycles : tuple of dict
        One entry per machine cycle seen: ``cycle``, ``k``, ``status`` (``"learned"`` or
        ``"aborted"``), ``reason``, ``samples``, ``latency_ms`` (``p50``, ``p99``,
        ``max`` of receive-to-write per sample), ``seconds`` (from the first sample
        received to the end), ``missing`` and ``late`` (the
        machine's counts), ``slow`` (samples whose latency exceeded the deadline) and,
        for a learned cycle, ``sae``: SAE (50) of the outputs as measured (the store's
        history holds that of the memory, which a learning filter smooths).
    reconnects : int
        Connections re-established after a loss.
    latency_ms : tuple of float
        Receive-to-write latency of every sample the controller answered, in ms.
    """

    store: str
    name: str
    batches: int
    cycles: tuple[dict[str, Any], ...]
    reconnects: int
    latency_ms: tuple[float, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form of the report.

        Returns
        -------
        dict
            The fields, with the latency over every sample of every cycle.
        """
        return {
            "store": self.store,
            "name": self.name,
            "batches": self.batches,
            "reconnects": self.reconnects,
            "latency_definition": "ms from receiving y_0..y_{S-2}(t) to writing u(t)",
            "latency_ms": _stats(list(self.latency_ms), 1.0),
            "cycles": list(self.cycles),
        }


def live_controller(scenario: Scenario, solution: str) -> BatchController:
    """The controller ``control`` runs: :func:`~cascade_ilc.scenarios.make_controller`'s.

    Solution 1 and Solution 2 are the :class:`~cascade_ilc.controllers.BaselineController`
    and :class:`~cascade_ilc.controllers.IntegratedController`, which evaluate the
    collapsed law sample by sample; the loop form runs its own controller.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    solution : str
        One of its solutions.

    Returns
    -------
    BatchController
        A fresh controller.
    """
    return make_controller(scenario, solution)


def _stats(latency: list[float], scale: float = 1e3) -> dict[str, float | None]:
    if not latency:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(latency) * scale
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}  # fmt: skip


class _Handler:
    """Keeps the latest value of every subscribed node; wakes the controller."""

    def __init__(self, names: dict[Any, str], session: _Session):
        self.names, self.session = names, session

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        """Record a value and when it arrived (called by asyncua)."""
        name = self.names[node.nodeid]
        self.session.latest[name] = val
        self.session.arrived[name] = time.perf_counter()
        self.session.changed.set()

    def status_change_notification(self, status: Any) -> None:
        """A subscription status change: the connection may be gone."""
        self.session.changed.set()


class _Session:
    """One connection: checked nodes, the subscription (or polling), the heartbeat."""

    def __init__(self, config: MachineConfig, insecure: bool):
        self.cfg, self.insecure = config, insecure
        self.latest: dict[str, Any] = {}
        self.arrived: dict[str, float] = {}  # perf_counter() of each node's last value
        self.changed = asyncio.Event()
        self.lost: BaseException | None = None
        self.lock = asyncio.Lock()
        self.beat = 0
        self.last_write = -math.inf
        self.tasks: list[asyncio.Task] = []

    async def open(self) -> None:
        cfg = self.cfg
        if not cfg.security.encrypted and not is_loopback(cfg.endpoint) and not self.insecure:
            raise MachineError(
                f"refusing an unencrypted connection to {cfg.endpoint}, which is not on this "
                "computer: configure [machine.security] (Basic256Sha256) or pass --insecure"
            )
        client = Client(cfg.endpoint, timeout=cfg.connect_timeout)
        await _secure(client, cfg)
        self.client = client
        await asyncio.wait_for(client.connect(), cfg.connect_timeout)
        self.nodes = {name: client.get_node(text) for name, text in cfg.nodes.items()}
        await self._check_nodes()
        watched = [*cfg.outputs, *(n for n, (_, who) in SIGNAL_NODES.items() if who == "machine")]
        self.watched = watched
        if cfg.transport == "polling":
            values = await client.read_values([self.nodes[n] for n in watched])
            self.latest.update(zip(watched, values, strict=True))
            self.tasks.append(asyncio.create_task(self._poll()))
        else:
            await self._subscribe(watched)
        self.tasks.append(asyncio.create_task(self._heartbeat()))

    async def _check_nodes(self) -> None:
        """Every configured node exists, with the expected data type; ours writable."""
        kinds = {name: "Double" for name in self.cfg.outputs}
        kinds.update({name: kind for name, (kind, _) in SIGNAL_NODES.items()})
        for name, kind in kinds.items():
            node = self.nodes[name]
            try:
                dtype = await node.read_attribute(ua.AttributeIds.DataType)
            except ua.UaStatusCodeError as exc:
                raise MachineError(
                    f"machine node {name} ({self.cfg.nodes[name]}) cannot be used: {exc}"
                ) from None
            got = dtype.Value.Value
            if got != ua.NodeId(_TYPE_IDS[kind]):
                raise MachineError(
                    f"machine node {name} ({self.cfg.nodes[name]}) has data type {got}, "
                    f"expected {kind}"
                )
            if SIGNAL_NODES.get(name, ("", ""))[1] == "controller":
                access = (await node.read_attribute(ua.AttributeIds.UserAccessLevel)).Value.Value
                if not access & ua.AccessLevel.CurrentWrite.mask:
                    raise MachineError(
                        f"machine node {name} ({self.cfg.nodes[name]}) is not writable"
                    )

    async def _subscribe(self, watched: list[str]) -> None:
        from asyncua.common.subscription import Subscription

        cfg, client = self.cfg, self.client
        ms = cfg.publishing_interval * 1e3
        params = ua.CreateSubscriptionParameters()
        params.RequestedPublishingInterval = ms
        params.RequestedLifetimeCount = 10000
        params.RequestedMaxKeepAliveCount = client.get_keepalive_count(ms)
        params.MaxNotificationsPerPublish = 10000
        params.PublishingEnabled = True
        params.Priority = 0
        names = {self.nodes[n].nodeid: n for n in watched}
        sub = Subscription(client.uaclient.session, params, _Handler(names, self))
        result = await sub.init()
        client._subscriptions.append(sub)  # deleted with the session
        limit = max(cfg.period / 2, 0.01) * 1e3
        if result.RevisedPublishingInterval > limit:
            raise MachineError(
                f"the machine revised the publishing interval to "
                f"{result.RevisedPublishingInterval} ms (asked {ms} ms, at most {limit} ms for "
                f"a period of {cfg.period} s): set machine.transport = 'polling'"
            )
        requests = []
        for handle, name in enumerate(watched, start=1):
            request = sub._make_monitored_item_request(
                self.nodes[name], ua.AttributeIds.Value, None, cfg.queue_size,
                ua.MonitoringMode.Reporting, 0.0,
            )  # fmt: skip
            request.RequestedParameters.ClientHandle = handle
            requests.append(request)
        revised: list[Any] = []
        real = sub.server.create_monitored_items

        async def spy(p: Any) -> Any:  # keep the revised values, which asyncua drops
            out = await real(p)
            revised.extend(out)
            return out

        sub.server.create_monitored_items = spy
        try:
            await sub.create_monitored_items(requests)
        finally:
            del sub.server.create_monitored_items
        for name, r in zip(watched, revised, strict=True):
            if not r.StatusCode.is_good():
                raise MachineError(f"machine node {name}: cannot be monitored ({r.StatusCode})")
            if r.RevisedSamplingInterval > limit or r.RevisedQueueSize < min(cfg.queue_size, 2):
                raise MachineError(
                    f"machine node {name}: the server revised its sampling interval to "
                    f"{r.RevisedSamplingInterval} ms and queue to {r.RevisedQueueSize} (asked "
                    f"0 ms and {cfg.queue_size}): set machine.transport = 'polling'"
                )

    async def _poll(self) -> None:
        nodes = [self.nodes[n] for n in self.watched]
        try:
            while True:
                values = await self.client.read_values(nodes)
                now = time.perf_counter()
                for name, value in zip(self.watched, values, strict=True):
                    if self.latest.get(name) != value:
                        self.latest[name], self.arrived[name] = value, now
                self.changed.set()
                await asyncio.sleep(self.cfg.publishing_interval)
        except (asyncio.CancelledError, GeneratorExit):
            raise
        except Exception as exc:
            self.lost = exc
            self.changed.set()

    async def _heartbeat(self) -> None:
        try:
            while True:
                if time.monotonic() - self.last_write >= self.cfg.heartbeat_period / 2:
                    await self.write()
                await asyncio.sleep(self.cfg.heartbeat_period / 2)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.lost = exc
            self.changed.set()

    async def write(self, u: float | None = None, t: int | None = None) -> None:
        """Write the input with its sample index, and the heartbeat, in one request."""
        self.beat += 1
        nodes, values = [self.nodes["heartbeat"]], [ua.Variant(self.beat, ua.VariantType.Int64)]
        if u is not None:
            nodes[:0] = [self.nodes["u_in"], self.nodes["u_index"]]
            values[:0] = [ua.Variant(float(u), ua.VariantType.Double),
                          ua.Variant(int(t), ua.VariantType.Int64)]  # fmt: skip
        async with self.lock:  # one request at a time on this connection
            try:
                await self.client.write_values(nodes, values)
            except (ConnectionError, OSError, TimeoutError, ua.UaError) as exc:
                raise _Lost(f"write failed: {exc}") from None
        self.last_write = time.monotonic()

    async def until(self, ready: Callable[[], bool], timeout: float | None) -> None:
        """Wait until ``ready()``; raise :class:`_Lost` on a lost connection or timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        while not ready():
            if self.lost is not None:
                raise _Lost(f"connection lost: {self.lost!r}")
            self.changed.clear()
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                raise _Lost(f"no answer from the machine for {timeout:.3g} s")
            try:
                await asyncio.wait_for(self.changed.wait(), 0.5 if left is None else min(left, 0.5))
            except TimeoutError:
                pass

    async def close(self) -> None:
        for task in self.tasks:
            task.cancel()
        for task in self.tasks:
            with contextlib.suppress(BaseException):
                await task
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.client.disconnect(), 2.0)


async def _secure(client: Any, cfg: MachineConfig) -> None:
    sec = cfg.security
    if sec.user is not None:
        password = os.environ.get(sec.password_env)
        if password is None:
            raise MachineError(
                f"machine.security.user is set but the environment variable {sec.password_env} "
                "holding the password is not"
            )
        client.set_user(sec.user)
        client.set_password(password)
    if not sec.encrypted:
        return
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    if sec.certificate is None or sec.private_key is None:
        raise MachineError("machine.security: Basic256Sha256 needs certificate and private_key")
    for key in ("certificate", "private_key", "server_certificate"):
        path = getattr(sec, key)
        if path is not None and not Path(path).is_file():
            raise MachineError(f"machine.security.{key}: no file {path}")
    from .certificates import certificate_uri

    client.application_uri = certificate_uri(sec.certificate)
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        str(sec.certificate),
        str(sec.private_key),
        server_certificate=None if sec.server_certificate is None else str(sec.server_certificate),
        mode=getattr(ua.MessageSecurityMode, sec.mode),
    )


class _Controller:
    """The cycles of one run: the controller, its store entry, the report."""

    def __init__(self, scenario, config, store, name, target, cycles, log):
        self.sc, self.cfg, self.store, self.name = scenario, config, store, name
        self.target, self.limit, self.log = target, cycles, log
        self.ctrl = live_controller(scenario, name)
        self.done = store.attach(name, self.ctrl)
        self.supervisor = None  # the scenario's [supervisor], taken up from the store
        if scenario.supervisor is not None:
            from ..supervisor import Supervisor

            self.supervisor = Supervisor.attached(scenario.supervisor, store, name, self.ctrl)
        self.cycles: list[dict[str, Any]] = []
        self.latency: list[float] = []
        self.reconnects = 0

    async def serve(self, s: _Session) -> None:
        latest, last = s.latest, None
        while not self.finished:
            # a cycle not served yet on this connection (the one just served may still
            # read as running until the machine's "done" arrives)
            await s.until(
                lambda last=last: latest.get("state") == "running" and latest["cycle"] != last,
                None,
            )
            c = last = latest["cycle"]
            joined = latest.get("t_applied") != -1 or latest.get("t", -1) > 0
            await self.cycle(s, c, joined)

    @property
    def finished(self) -> bool:
        """Whether the store holds the batches asked for, or the cycles are run."""
        return self.done >= self.target or (
            self.limit is not None and len(self.cycles) >= self.limit
        )

    async def cycle(self, s: _Session, c: int, joined: bool) -> None:
        cfg, ctrl, latest = self.cfg, self.ctrl, s.latest
        S, T = self.sc.stages, self.sc.T
        k = ctrl.k
        reason = "joined in the middle of the cycle (a restart)" if joined else None
        ctrl_open = False
        if reason is None:
            ctrl.start_batch()
            ctrl_open = True
        latency: list[float] = []
        began = time.perf_counter()
        wait = max(cfg.heartbeat_timeout * 2, 10 * cfg.period, 2.0)
        t = max(int(latest.get("t", 0)), 0) if joined else 0

        def ended() -> bool:
            return latest.get("cycle") != c or latest.get("state") != "running"

        try:
            while t <= T:
                await s.until(lambda t=t: ended() or latest.get("t", -1) >= t, wait)
                if ended():
                    reason = (
                        reason or f"the machine ended the cycle as {latest.get('state')} at t = {t}"
                    )
                    break
                if latest["t"] > t and reason is None:
                    reason = f"sample t = {t} missed (the machine is at t = {latest['t']})"
                t = latest["t"]
                received = s.arrived.get("t", time.perf_counter())  # the notification of t
                if reason is None:
                    y = [float(latest[f"y{i}"]) for i in range(S - 1)]
                    try:
                        u = ctrl.step(y[0] if S == 2 else y)
                    except (BatchAborted, CascadeILCError) as exc:
                        reason = f"t = {t}: {exc}"
                        ctrl_open = not isinstance(exc, BatchAborted)
                if reason is None:
                    clamped = min(max(u, cfg.u_lower), cfg.u_upper)
                    await s.write(clamped, t)
                    latency.append(time.perf_counter() - received)
                    if clamped != u:
                        ctrl.report_applied(clamped)
                else:
                    await s.write(float(latest.get("u", cfg.safe_u)), t)  # hold the input

                def applied(t: int = t) -> bool:
                    return latest.get("cycle") == c and latest.get("t_applied", -1) >= t

                await s.until(lambda: ended() or applied(), wait)
                if not applied():
                    continue  # the cycle ended: said above
                if reason is None:
                    if latest.get("flag", 0) != 0 or latest["t_applied"] != t:
                        reason = f"t = {t}: the input was not applied in time (machine fallback)"
                    else:
                        try:
                            ctrl.observe_inner(float(latest[f"y{S - 1}"]))
                        except (BatchAborted, CascadeILCError) as exc:
                            reason = f"t = {t}: {exc}"
                            ctrl_open = not isinstance(exc, BatchAborted)
                t += 1
        except _Lost as exc:
            reason = reason or f"connection lost at t = {t}: {exc}"
            self._close(c, k, reason, ctrl_open, latency, {}, began)
            raise
        self._close(c, k, reason, ctrl_open, latency, latest, began)

    def _close(self, c, k, reason, ctrl_open, latency, latest, began) -> None:
        """End the batch: learn it, or abort it; record the events in one transaction."""
        ctrl, st = self.ctrl, self.store
        stats = _stats(latency)
        slow = int(sum(x > self.cfg.deadline for x in latency))
        timing = {"cycle": int(c), "samples": len(latency), "latency_ms": stats,
                  "missing": int(latest.get("missing", 0)), "late": int(latest.get("late", 0)),
                  "slow": slow, "seconds": time.perf_counter() - began}  # fmt: skip
        self.latency.extend(latency)
        # (a batch the fault policy aborted was learned or not by the policy already)
        learn = self.cfg.learn_incomplete
        with st.transaction():
            if reason is None:
                measured = ctrl.end_batch()  # before any learning filter
                timing["sae"] = float(sae(self.sc.reference - measured.y0))  # (50)
                st.save([self.name])
                status = "learned"
                if self.supervisor is not None:  # its action joins this transaction
                    act = self.supervisor.after_batch(ctrl, k, st.last_sae(self.name))
                    if act is not None:
                        self.log(f"cycle {c}: supervisor: {act.kind} ({act.reason})")
                        if act.kind == "stop":
                            note = f"batch {k}: the supervisor stopped it: {act.reason}"
                            st.save([], stopped={self.name: note})
                            self.target = k  # no further cycles
            else:
                samples = ctrl.abort_batch(learn=learn) if ctrl_open else None
                if ctrl.k > k:  # the complete samples were learned
                    st.save([self.name])
                status = "aborted"
                detail = {"cycle": int(c), "reason": reason, "samples": samples,
                          "learned": ctrl.k > k}  # fmt: skip
                st.record_event(self.name, k, "aborted", detail)
            # the event's latency keys are flat, in the dashboard's format (docs/dashboard.md)
            event = {key: v for key, v in timing.items() if key != "latency_ms"}
            misses = event["missing"] + event["late"]
            event.update(stats, unit="ms", misses=misses, status=status)
            st.record_event(self.name, k, "timing", event)
        self.done = st.batches(self.name)
        entry = {"cycle": int(c), "k": int(k), "status": status, "reason": reason, **timing}
        self.cycles.append(entry)
        self.log(
            f"cycle {c}: batch {k} {status}"
            + (f" ({reason})" if reason else f", SAE {timing['sae']:.6g}")
            + f"; latency p50 {_ms(stats['p50'])} p99 {_ms(stats['p99'])} max {_ms(stats['max'])}"
            + f"; missing {timing['missing']}, late {timing['late']}"
        )


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} ms"


async def _control(runner: _Controller, cfg: MachineConfig, insecure: bool) -> None:
    wait, failures, connected = cfg.backoff_first, 0, False
    while not runner.finished:
        s = _Session(cfg, insecure)
        try:
            await s.open()
            runner.reconnects += connected
            runner.log(f"{'re' if connected else ''}connected to {cfg.endpoint}")
            wait, failures, connected = cfg.backoff_first, 0, True
            await runner.serve(s)
        except MachineError:
            raise
        except (_Lost, ConnectionError, OSError, TimeoutError, ua.UaError) as exc:
            failures += 1
            if failures > cfg.backoff_attempts:
                raise MachineError(
                    f"no connection to {cfg.endpoint} after {cfg.backoff_attempts} attempts: {exc}"
                ) from None
            runner.log(
                f"connection to {cfg.endpoint} lost or refused ({exc}); retry in {wait:.2g} s"
            )
            await asyncio.sleep(wait)
            wait = min(2 * wait, cfg.backoff_max)
        finally:
            await s.close()


def run_control(
    scenario: Scenario,
    config: MachineConfig,
    store: str | os.PathLike,
    *,
    batches: int | None = None,
    cycles: int | None = None,
    insecure: bool = False,
    report: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
    timeout: float | None = None,
) -> ControlReport:
    """Control a machine over OPC UA until the store holds ``batches`` complete batches.

    Parameters
    ----------
    scenario : Scenario
        The design model, weights, reference and fault policy.
    config : MachineConfig
        The ``[machine]`` settings (:func:`~cascade_ilc.machine.machine_config`).
    store : str or os.PathLike
        The learning store; a store that holds this solution is continued.
    batches : int, optional
        Complete batches in all (default ``scenario.batches``).
    cycles : int, optional
        Stop after this many machine cycles (learned or not) at the latest.
    insecure : bool, optional
        Allow an unencrypted connection to a machine that is not on loopback.
    report : str or os.PathLike, optional
        Write the JSON report here, and its figure beside it (``.png``).
    log : callable, optional
        Called with a line of text per cycle and connection event (default: print).
    timeout : float, optional
        Give up after this many seconds in all (default: run until done).

    Returns
    -------
    ControlReport
        Cycle by cycle.
    """
    if not isinstance(scenario, Scenario):
        raise MachineError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(config, MachineConfig) or config.stages != scenario.stages:
        raise MachineError(f"config must be a MachineConfig for {scenario.stages} stages")
    name = config.solution or scenario.solutions[0]
    if name not in scenario.solutions:
        raise MachineError(
            f"machine.solution {name!r} is not among the scenario's solutions {scenario.solutions}"
        )
    target = scenario.batches if batches is None else batches
    integer("batches", target, MachineError, minimum=1)
    if cycles is not None:
        integer("cycles", cycles, MachineError, minimum=1, what="or None")
    log = log or (lambda line: print(line, flush=True))
    with LearningStore(store) as st:
        runner = _Controller(scenario, config, st, name, target, cycles, log)
        if runner.done:
            log(f"store {store}: {name} continues after batch {runner.done}")
        try:
            asyncio.run(asyncio.wait_for(_control(runner, config, insecure), timeout))
        except TimeoutError:
            raise MachineError(
                f"{runner.done} of {target} batches after the timeout of {timeout} s"
            ) from None
        out = ControlReport(
            str(store), name, runner.done, tuple(runner.cycles), runner.reconnects,
            tuple(1e3 * x for x in runner.latency),
        )  # fmt: skip
    if report is not None:
        write_report(out, report)
    return out


def write_report(report: ControlReport, path: str | os.PathLike) -> list[Path]:
    """Write the JSON report and a latency figure beside it.

    Parameters
    ----------
    report : ControlReport
        The report of :func:`run_control`.
    path : str or os.PathLike
        The JSON file; the figure goes beside it, with the suffix ``.png``.

    Returns
    -------
    list of Path
        The JSON file and the figure.
    """
    from ..plotting import save_figure
    from .plots import plot_latency

    path = Path(path)
    path.write_text(json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8")
    figure = save_figure(plot_latency(report), path.with_suffix(".png"))
    return [path, figure]
