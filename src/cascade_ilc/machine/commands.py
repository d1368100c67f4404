"""The ``machine-sim``, ``control`` and ``machine-cert`` commands of ``cascade-ilc``."""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from pathlib import Path
from typing import Any

from ..exceptions import CascadeILCError
from ..scenarios import load_scenario

__all__ = ["add_parsers", "run_command"]


def add_parsers(sub: Any, positive: Any) -> None:
    """Add the three commands to the ``cascade-ilc`` subparsers.

    Parameters
    ----------
    sub : argparse subparsers
        Of the ``cascade-ilc`` parser.
    positive : callable
        ``positive(minimum)``: the argparse type of an integer ``>= minimum``.
    """
    sim = sub.add_parser("machine-sim", help="serve a scenario's true process as an OPC UA machine")
    sim.add_argument("scenario", type=Path, help="scenario file (its [machine] table)")
    sim.add_argument("--endpoint", help="opc.tcp://127.0.0.1:PORT (default: [machine] endpoint)")
    pace = sim.add_mutually_exclusive_group()
    pace.add_argument("--period", type=_seconds, help="seconds per sample (real time)")
    pace.add_argument("--lockstep", action="store_true", help="wait for every input")
    sim.add_argument("--seed", type=positive(0), help="seed of the noise")
    sim.add_argument("--cycles", type=positive(1), help="stop after this many cycles")
    sim.add_argument("--pause", type=_seconds, default=0.2, help="seconds between cycles")
    sim.add_argument("--plant", help="MODULE:CALLABLE returning a BatchPlant for the scenario")
    sim.add_argument("--glitch", action="append", default=[], metavar="CYCLE:T:STAGE=VALUE",
                     help="make a sensor read VALUE (e.g. nan) once")  # fmt: skip
    ctl = sub.add_parser("control", help="control a machine over OPC UA, learning into a store")
    ctl.add_argument("scenario", type=Path, help="scenario file (its [machine] table)")
    ctl.add_argument("--endpoint", help="opc.tcp://HOST:PORT (default: [machine] endpoint)")
    ctl.add_argument("--store", required=True, type=Path, help="SQLite learning store")
    ctl.add_argument("--batches", type=positive(1), help="complete batches in all")
    ctl.add_argument("--cycles", type=positive(1), help="stop after this many machine cycles")
    ctl.add_argument("--report", type=Path, help="JSON report (default: beside the store)")
    ctl.add_argument(
        "--insecure", action="store_true", help="allow an unencrypted non-loopback endpoint"
    )
    cert = sub.add_parser("machine-cert", help="make a self-signed OPC UA certificate and key")
    cert.add_argument("--certificate", required=True, type=Path, help="DER file to write")
    cert.add_argument("--private-key", required=True, type=Path, help="PEM file to write")
    cert.add_argument(
        "--uri", required=True, help="application URI, e.g. urn:cascade-ilc:controller"
    )
    cert.add_argument("--host", action="append", default=None, help="host name or address")


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 <= value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def _glitch(text: str) -> tuple[tuple[int, int, int], float]:
    from .config import MachineError

    try:
        where, value = text.split("=")
        c, t, i = (int(x) for x in where.split(":"))
        return (c, t, i), float(value)
    except ValueError:
        raise MachineError(f"--glitch must be CYCLE:T:STAGE=VALUE, got {text!r}") from None


def _plant(spec: str, scenario: Any) -> Any:
    from .config import MachineError

    module, _, name = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise MachineError(f"--plant {spec!r}: cannot import it ({exc})") from None
    return factory(scenario)


def run_command(args: argparse.Namespace) -> int:
    """Run ``machine-sim``, ``control`` or ``machine-cert``; return the exit status.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 on success, 2 on a bad scenario, setting or machine, 130 when interrupted.
    """
    import logging

    from ..cli import _error

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)  # connection events are ours to say
    try:
        if args.command == "machine-cert":
            from .certificates import make_certificate

            hosts = tuple(args.host) if args.host else ("localhost", "127.0.0.1")
            make_certificate(args.certificate, args.private_key, uri=args.uri, hosts=hosts)
            print(f"wrote {args.certificate} and {args.private_key}")
            return 0
        from .config import load_machine_config

        scenario = load_scenario(args.scenario)
        config = load_machine_config(args.scenario, scenario.stages).with_endpoint(args.endpoint)
        if args.command == "machine-sim":
            from dataclasses import replace

            from .server import SimulatedMachine, serve_machine

            if args.period is not None:
                config = replace(
                    config, period=args.period, deadline=min(config.deadline, args.period)
                )
            machine = SimulatedMachine(
                scenario, config, lockstep=args.lockstep, seed=args.seed,
                plant=_plant(args.plant, scenario) if args.plant else None,
                cycles=args.cycles, pause=args.pause, glitches=dict(map(_glitch, args.glitch)),
            )  # fmt: skip
            serve_machine(machine)
            return 0
        from .client import run_control

        report = args.report or args.store.with_suffix(".control.json")
        result = run_control(
            scenario, config, args.store, batches=args.batches, cycles=args.cycles,
            insecure=args.insecure,
            report=report,
        )  # fmt: skip
        print(f"{result.name}: {result.batches} batch(es) in {args.store}; wrote {report}")
        return 0
    except CascadeILCError as exc:
        return _error(exc)
    except KeyboardInterrupt:
        print("cascade-ilc: interrupted", file=sys.stderr)
        return 130
