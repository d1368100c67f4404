"""Importing the package and its CLI stays light: heavy dependencies load only when used."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: Imported only by the functions that need them (issue 10: the user's wait). ``scipy`` as a
#: whole: the analysis (scipy.linalg) is loaded on first use of its names (PEP 562), the
#: design and the identification import scipy inside their functions; tqdm.auto (asyncio)
#: only when a bar is shown, threadpoolctl when a command runs.
HEAVY = ("matplotlib", "scipy", "numba", "qpsolvers", "tqdm", "threadpoolctl")


@pytest.mark.parametrize("module", ["cascade_ilc", "cascade_ilc.cli"])
def test_import_does_not_load_heavy_dependencies(module):
    code = f"import sys, {module}; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == []  # none of HEAVY was imported


def test_lazy_names_resolve():
    # every lazily loaded name is the object of its module, and dir() lists it
    code = (
        "import cascade_ilc as c, cascade_ilc.analysis as a, cascade_ilc.sweep as s;"
        "assert c.analyze is a.analyze and c.Verdict is a.Verdict and c.run_sweep is s.run_sweep;"
        "assert c.analysis is a and 'tuning_map' in dir(c);"
        "assert all(hasattr(c, n) for n in c.__all__); print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


def test_unknown_name_is_an_attribute_error():
    import cascade_ilc

    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        cascade_ilc.not_a_name  # noqa: B018
