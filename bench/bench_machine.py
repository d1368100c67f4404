"""Live control over OPC UA on loopback (issue 12): latency per sample, lockstep throughput.

The simulated machine (``cascade-ilc machine-sim``, a subprocess on 127.0.0.1) runs the
paper's process (section 5, T = 200, Solution 2); the controller
(:func:`cascade_ilc.machine.run_control`, this process) answers every sample over
asyncua. Three cases, three cycles each (two in quick mode, ``make bench``; three with
``--full``):

- real time at a 20 ms period (deadline 15 ms) and at a 5 ms period (deadline 4 ms):
  the receive-to-write latency of every sample (from the notification of ``t`` with
  ``y0(t)`` to the acknowledged write of ``u(t)``), p50 / p99 / max, and the inputs the
  machine missed (applied its fallback instead);
- lockstep (the machine waits for every input): samples per second over the cycles.

The subscription's publishing interval is 2 ms (1 ms at the 5 ms period). Figures depend on
the load of the machine: the 2 development cores are shared.

Run standalone with ``python bench/bench_machine.py`` or through ``make bench``.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cascade_ilc.machine import machine_config, run_control
from cascade_ilc.scenarios import load_scenario

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "paper.toml"
CYCLES = 3
QUICK_CYCLES = 2


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _case(
    folder: Path, label: str, period: float | None, deadline: float, publish: float, cycles: int
):
    """Run one machine (real time at ``period``, or lockstep) and the controller."""
    sc = load_scenario(EXAMPLE)
    port = _port()
    cfg = machine_config(
        {"solution": "solution2", "period": period or 0.02, "deadline": deadline,
         "publishing_interval": publish, "heartbeat": {"period": 0.05, "timeout": 1.0},
         "backoff": {"first": 0.2, "max": 0.5, "attempts": 200}},
        sc.stages,
    ).with_endpoint(f"opc.tcp://127.0.0.1:{port}")  # fmt: skip
    machine_file = folder / f"{label}.toml"
    text = EXAMPLE.read_text(encoding="utf-8")
    pace = ["--lockstep"] if period is None else ["--period", str(period)]
    machine_file.write_text(
        text + f"\n[machine]\ndeadline = {deadline}\nperiod = {period or 0.02}\n"
        "heartbeat = { period = 0.05, timeout = 1.0 }\n",
        encoding="utf-8",
    )
    cmd = [sys.executable, "-m", "cascade_ilc.cli", "machine-sim", str(machine_file),
           "--endpoint", cfg.endpoint, "--cycles", str(cycles), "--pause", "0.1",
           *pace]  # fmt: skip
    log = open(folder / f"{label}.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    try:
        report = run_control(
            sc, replace(cfg), folder / f"{label}.db", cycles=cycles, log=lambda _: None,
            timeout=300,
        )  # fmt: skip
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        log.close()
    lat = np.asarray(report.latency_ms)
    samples = sum(c["samples"] for c in report.cycles)
    seconds = sum(c["seconds"] for c in report.cycles)
    return {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "samples": int(samples),
        "missing": int(sum(c["missing"] for c in report.cycles)),
        "aborted": int(sum(c["status"] == "aborted" for c in report.cycles)),
        "samples_per_s": samples / seconds,
    }


def run(full: bool = False) -> dict:
    """Measure the three cases (``CYCLES`` cycles each if ``full``, else ``QUICK_CYCLES``)."""
    cycles = CYCLES if full else QUICK_CYCLES
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cases = {
            "period_20ms": (0.02, 0.015, 0.002),
            "period_5ms": (0.005, 0.004, 0.001),
            "lockstep": (None, 0.015, 0.002),
        }
        for label, (period, deadline, publish) in cases.items():
            start = time.perf_counter()
            out[label] = _case(folder, label, period, deadline, publish, cycles)
            out[label]["wall_s"] = time.perf_counter() - start
    print(f"paper scenario, Solution 2, T = 200, {cycles} cycles per case, loopback OPC UA")
    print(f"{'case':<13}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'missing':>9}{'aborted':>9}"
          f"{'samples/s':>11}")  # fmt: skip
    for label, r in out.items():
        rate = f"{r['samples_per_s']:>11.0f}" if label == "lockstep" else f"{'-':>11}"
        print(f"{label:<13}{r['p50_ms']:>9.2f}{r['p99_ms']:>9.2f}{r['max_ms']:>9.2f}"
              f"{r['missing']:>9}{r['aborted']:>9}{rate}")  # fmt: skip
    out["cycles"] = cycles
    return out


if __name__ == "__main__":
    run(full="--full" in sys.argv)
