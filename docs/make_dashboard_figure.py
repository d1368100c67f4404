"""Make docs/figures/dashboard.png: the browser test's screenshot, in 64 colours.

The figure is what tests/test_dashboard.py::test_page_in_chromium sees at the end of its
campaign (two entries, 9 batches, batch 5 aborted by the fault policy, Solution 1 stopped):
this script runs that test (it writes out/dashboard_test.png) and reduces the screenshot's palette.
Run: ``.venv/bin/python docs/make_dashboard_figure.py``.
"""

import subprocess
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
test = "tests/test_dashboard.py::test_page_in_chromium"
subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", test], cwd=ROOT, check=True)
shot = Image.open(ROOT / "out" / "dashboard_test.png").convert("RGB")
small = shot.quantize(colors=64, method=Image.Quantize.MEDIANCUT)
small.save(ROOT / "docs" / "figures" / "dashboard.png", optimize=True)
print(f"docs/figures/dashboard.png: {shot.size[0]} x {shot.size[1]}")
