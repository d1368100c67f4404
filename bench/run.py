"""Run every ``bench/bench_*.py`` module and write their figures to ``out/bench.json``.

Each module's ``run()`` prints its own tables and returns a dict of figures; this
driver calls them (the engine first, the slow analysis last) and writes
``{module: figures}`` (non-finite numbers as ``null``) after each, so that an interrupted
run keeps what it measured. A module that fails is reported and the others still run; the exit
status is then 1. Benchmarks are never part of the tests (``make bench``).

``python bench/run.py`` runs the quick figures (every target of the engine, minutes in
all); ``--full`` also the long measurements (scaling tables, memory of long campaigns,
cold and warm caches) and the issue-sized runs of the other modules (without it they run
smaller sizes and say which). ``full`` is passed only to modules whose ``run()`` accepts it.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import json
import math
import sys
import time
import traceback
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "out" / "bench.json"
#: Run first (0), then the rest by name, then last (2).
ORDER = {"bench_engine": 0, "bench_analysis": 2}


def _plain(value: Any) -> Any:
    """JSON-ready: numpy scalars and arrays as Python numbers, non-finite as None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):
        return _plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark modules; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="also the long measurements")
    full = parser.parse_args(argv).full
    sys.path.insert(0, str(HERE))
    results: dict[str, Any] = {}
    status = 0
    paths = sorted(HERE.glob("bench_*.py"), key=lambda p: (ORDER.get(p.stem, 1), p.stem))
    for path in paths:
        print(f"\n=== {path.stem} ===", flush=True)
        start = time.perf_counter()
        try:
            spec = importlib.util.spec_from_file_location(path.stem, path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            takes_full = "full" in inspect.signature(module.run).parameters
            results[path.stem] = module.run(full=full) if takes_full else module.run()
        except Exception:  # report it, run the others
            traceback.print_exc()
            results[path.stem] = {"error": traceback.format_exc(limit=3)}
            status = 1
        print(f"({path.stem}: {time.perf_counter() - start:.1f} s)", flush=True)
        OUT.parent.mkdir(parents=True, exist_ok=True)
        OUT.write_text(json.dumps(_plain(results), indent=2) + "\n", encoding="utf-8")
    print(f"\nwrote {OUT}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
