"""Write three_stage_nozzle.csv: the batch-to-batch melt disturbance of three_stage.toml.

In each of 60 batches the nozzle stage's equation error takes one step, of a size drawn
uniformly in [-2, 2], at a time drawn uniformly in 20..179 (a viscosity change of the melt, a
check-ring leak): a disturbance that differs from batch to batch, so the learning cannot
remove it and only real-time feedback can. Seeded: running this script again writes the same
file. Run from this folder: ``python three_stage_nozzle.py``.
"""

from pathlib import Path

import numpy as np

BATCHES, T, SEED = 60, 200, 5

rng = np.random.default_rng(SEED)
table = np.zeros((BATCHES, T + 1))
for k in range(BATCHES):
    start = rng.integers(20, 180)
    table[k, start:] = rng.uniform(-2.0, 2.0)
np.savetxt(Path(__file__).with_suffix(".csv"), table, fmt="%.6g", delimiter=",")
