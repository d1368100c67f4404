"""Importing the package and its CLI stays light: heavy dependencies load only when used."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: Imported only by the functions that need them (issue 10: the user's wait).
HEAVY = ("matplotlib", "scipy.signal", "scipy.sparse", "numba", "qpsolvers")


@pytest.mark.parametrize("module", ["cascade_ilc", "cascade_ilc.cli"])
def test_import_does_not_load_heavy_dependencies(module):
    code = f"import sys, {module}; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == []  # none of HEAVY was imported
