"""The user's wait (issue 10, item 3): the CLI's figures beside their targets.

Each figure is the wall time of a fresh process, the minimum over rounds interleaved with its
baseline (A, B, A, B: this machine is shared), with the CPU time of the same process
(user + system, less sensitive to the load) beside it:

- ``import cascade_ilc`` and ``import cascade_ilc.cli``, beyond ``import numpy``: <= 0.5 s;
- ``cascade-ilc run examples/paper.toml --batches 2000`` against ``import numpy, scipy,
  matplotlib``: <= 3x;
- ``cascade-ilc analyze examples/paper.toml`` against the same: <= 6x;
- ``cascade-ilc reproduce`` (``make demo``): no target, its time and ratio are reported.

Quick mode (``make bench``): five rounds of the imports, one of each command after one
warm-up ``run`` (numba's cache and the kernel's file warm), ``analyze`` stopped after
``QUICK_CAP_S`` (its figure is then a lower bound, printed with ``>=``); ``--full`` three
rounds of ``run`` and ``reproduce``, two of ``analyze``, none stopped. Run standalone with
``python bench/bench_cli.py [--full]`` or through ``make bench``.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCENARIO = HERE.parent / "examples" / "paper.toml"
#: Quick mode: ``analyze`` still running after this many seconds is stopped, and its time
#: reported as at least this.
QUICK_CAP_S = 30.0
#: The figures printed.
TARGETS: list[dict] = []


def target(name: str, value: float, goal: str, ok: bool | None, note: str = "") -> None:
    """Print one measured figure beside its target (``ok`` None: no target) and keep it."""
    TARGETS.append({"figure": name, "value": value, "target": goal, "met": ok, "note": note})
    met = "-" if ok is None else "met" if ok else "NOT met"
    print(f"{name:<46} {value:8.3g}  target {goal:<7} {met:<8} {note}", flush=True)


def _timed(cmd: list[str], cap: float | None) -> tuple[float, float, bool]:
    """Wall and CPU seconds of ``cmd`` in a fresh process; True if stopped after ``cap``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    stopped = False
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=cap)
    except subprocess.TimeoutExpired:  # subprocess.run has killed the command
        stopped = True
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, stopped


def _interleaved(cmd, base_cmd, rounds, cap=None) -> tuple[dict, dict]:
    """``cmd`` and its baseline ``rounds`` times each, alternating; the minimum of each."""
    best = {"wall": float("inf"), "cpu": float("inf"), "stopped": False}
    base = {"wall": float("inf"), "cpu": float("inf"), "stopped": False}
    for _ in range(rounds):
        for out, c, limit in ((best, cmd, cap), (base, base_cmd, None)):
            wall, cpu, stopped = _timed(c, limit)
            out["stopped"] |= stopped
            if wall < out["wall"]:
                out["wall"] = wall
            out["cpu"] = min(out["cpu"], cpu)
    return best, base


def run(full: bool = False) -> dict:
    """Print every CLI figure of item 3 beside its target; return them."""
    py = sys.executable
    exe = str(Path(py).with_name("cascade-ilc"))
    out_dir = tempfile.mkdtemp(prefix="cascade_ilc_bench_cli_")
    cap = None if full else QUICK_CAP_S
    print(f"load average {os.getloadavg()[0]:.1f} (a shared machine: figures interleaved)")
    print(f"{'figure':<46} {'value':>8}")
    heavy = [py, "-c", "import numpy, scipy, matplotlib"]
    result: dict = {"load_average": os.getloadavg()[0]}
    try:
        for module in ("cascade_ilc", "cascade_ilc.cli"):
            imp, np_ = _interleaved([py, "-c", f"import numpy, {module}"],
                                    [py, "-c", "import numpy"], 5)  # fmt: skip
            extra = imp["wall"] - np_["wall"]
            target(
                f"import {module} beyond numpy, s", extra, "<= 0.5", extra <= 0.5,
                f"{imp['wall']:.2f} s vs {np_['wall']:.2f} s; cpu {imp['cpu'] - np_['cpu']:.2f} s",
            )  # fmt: skip
            result[f"import {module}"] = {"seconds": imp, "numpy": np_}
        commands = {
            "run --batches 2000": (["run", str(SCENARIO), "--batches", "2000"], 3.0, 3),
            "reproduce (make demo)": (["reproduce"], None, 3),
            "analyze": (["analyze", str(SCENARIO)], 6.0, 2),
        }
        _timed([exe, *commands["run --batches 2000"][0], "--out", out_dir], None)  # warm
        for name, (args, goal, rounds) in commands.items():
            limit = cap if name == "analyze" else None
            cmd = [exe, *args, "--out", out_dir]
            t, base = _interleaved(cmd, heavy, rounds if full else 1, limit)
            ratio = t["wall"] / base["wall"]
            at_least = ">= " if t["stopped"] else ""
            note = (
                f"{at_least}{t['wall']:.2f} s vs {base['wall']:.2f} s; "
                f"cpu {t['cpu']:.2f} s vs {base['cpu']:.2f} s"
                + (f" (stopped after {cap:.0f} s: quick mode)" if t["stopped"] else "")
            )
            ok = None if goal is None else ratio <= goal
            target(f"{name} / import numpy+scipy+matplotlib", ratio,
                   "-" if goal is None else f"<= {goal:g}", ok, note)  # fmt: skip
            result[name] = {"seconds": t, "baseline": base, "ratio": ratio}
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
    result["targets"] = list(TARGETS)
    return result


if __name__ == "__main__":
    figures = run(full="--full" in sys.argv)
    path = HERE.parent / "out" / "bench_cli.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
