"""Sweeps of design points over uncertainty sets and noise, on one machine or many.

A sweep is a search over design parameters, each point judged over a set of
plausible true plants and noise seeds, over many batches: for every design point, an
ensemble of ``len(plants) x noise_seeds`` closed loops runs on the compiled engine
(:func:`~cascade_ilc.simulation.simulate_ensemble`), optionally with the analysis
of every plant (:func:`~cascade_ilc.analysis.robustness`).

The sweep file (TOML; :func:`load_sweep`, :class:`Sweep`)::

    scenario = "paper.toml"        # the scenario file, relative to the sweep file
    solution = "solution2"         # or "solution1"
    batches = 200                  # K of every run
    seed = 0                       # the sweep's seed: every point's noise comes from it
    noise_seeds = 2                # noise realizations per plant
    common_noise = false           # true: every point sees the same noise
    record = ["final", "best", "sae", "verdict", "constraints"]
    chunk = 4                      # points per task (default: chosen from the work)

    [grid]                         # every combination (or [random], below)
    N = [3, 5, 8]
    M = [1, 2]
    gamma = [10, 100, 1000]

    [random]                       # or: `points` seeded draws in the ranges
    points = 200
    gamma = [1, 1000]              # weights and cut-off log-uniform, N, M, order uniform

    [uncertainty]                  # the true plants (the scenario's plant first)
    samples = 19                   # draws besides the nominal plant
    seed = 1
    gain = [0.8, 1.2]              # factor on every stage's gain, or one range per stage
    time_constant = [0.9, 1.1]     # factor on every stage's time constants
    # plants = [{ stages = [...] }, ...]   # or an explicit list
    # identification = "report.json"       # or an identification report

Parameters: ``N``, ``M``, ``alpha``, ``beta`` (every stage) or ``beta1 .. beta{S-1}``
(one stage each), ``gamma``, ``cutoff`` and ``order`` of the learning filter
(Solution 2); those not varied keep the scenario's values. A point whose design does
not exist (e.g. ``M > N`` from a grid) is recorded as ``invalid`` with its message.

Reproducibility. The noise seeds of point ``i`` come from
``numpy.random.SeedSequence(seed).spawn(points)[i]`` (the same seeds for every point
with ``common_noise``), and the random design points and the uncertainty draws from
their own seeds: a point's numbers depend on nothing but the sweep file and ``i``,
never on the number of workers or the order in which points finish.

Execution. :func:`run_sweep` takes any ``concurrent.futures.Executor`` (a process
pool, or a Dask ``distributed.Client(...).get_executor()``); what runs on a worker is
:func:`run_points`, a plain function of this module (never a jitted function or a
closure). Points go in chunks large enough that scheduling costs little beside the
work, and are written to the SQLite results file (:class:`SweepResults`) as they
come back; a rerun computes only the points missing, and a chunk whose worker died is
submitted again. docs/sweep.md shows how to run one on one machine, over SSH and on
Slurm.
"""

# main_sweep (what cascade_ilc.cli runs) and the constants docs/sweep.md names stay
# reachable as cascade_ilc.sweep.NAME, as before the split, without being in __all__.
from ._command import main_sweep as main_sweep
from ._description import PARAMETERS, RECORD, Sweep, load_sweep, sweep_from_dict
from ._output import SweepTable, plot_pareto, plot_sweep_map, write_report
from ._points import LEVELS as LEVELS
from ._points import PointResult, run_points
from ._results import SweepResults
from ._run import ANALYSIS_SAMPLES as ANALYSIS_SAMPLES
from ._run import POOL_ATTEMPTS as POOL_ATTEMPTS
from ._run import TASK_SAMPLES as TASK_SAMPLES
from ._run import SweepRun, run_sweep

__all__ = [
    "PARAMETERS",
    "RECORD",
    "PointResult",
    "Sweep",
    "SweepResults",
    "SweepRun",
    "SweepTable",
    "load_sweep",
    "plot_pareto",
    "plot_sweep_map",
    "run_points",
    "run_sweep",
    "sweep_from_dict",
    "write_report",
]
