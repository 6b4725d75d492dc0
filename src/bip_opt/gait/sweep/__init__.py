"""Gait maps: the cyclic step over a grid of speed V, step length L and, optionally, the
double-support fraction k, solved on a Dask cluster (docs/sweep.md).

Each grid point is a cyclic step (:func:`bip_opt.gait.sequence.cyclic_step_specs`) of the
configuration with ``gait.speed_m_s``, ``gait.step_length_m`` and ``gait.dsp_fraction``
set to the point's values; the transition values written ``"auto"`` follow them
(docs/gait.md).  A point whose configuration or transition postures are out of reach
(:class:`bip_opt.errors.ConfigError` while the specs are built) is recorded as
infeasible with the reason, before any solving.

The client (:func:`run_sweep`) chooses the points to solve, hands them to the workers
one task per point and writes the results as they come back:

* ``DIR/sweep.csv``: one row per point (:data:`CSV_COLUMNS`), rewritten atomically
  (and durably: fsync) after every point, so a killed sweep loses at most the points
  in flight and never leaves a half-written file;
* ``DIR/points/<id>/``: the point's phase files and ``summary.json`` in the format of
  ``bip-opt step`` (``bip-opt plot`` and ``bip-opt view`` read them), and
  ``continuation.npz``, the solution that starts its neighbours;
* ``DIR/sweep.json``: the configuration of the sweep (every value but V, L and k, with
  ``"auto"`` kept), checked on every re-run: a re-run with another configuration is
  refused; with the same one, the points already in ``sweep.csv`` are skipped.

Continuation: a point is started from the solution of the nearest solved point in
(V, L, k), measured in grid steps, within :data:`NEIGHBOUR_RADIUS` steps
(:func:`solve_from_neighbour`); points with no solved neighbour are solved from the
direct stage, nearest to the configuration's own gait first.

The parts, one concept each:

* :mod:`.grid` -- the axes, the grid and its points (:class:`SweepGrid`, :class:`Point`);
* :mod:`.worker` -- what a worker does with a point (:func:`solve_point`) and the start
  from a solved neighbour (:func:`solve_from_neighbour`);
* :mod:`.store` -- the sweep directory: ``sweep.csv`` and its rows, the points' files,
  ``continuation.npz`` (:class:`SweepDirectory`);
* :mod:`.planner` -- the order of the points and their neighbours (:class:`Planner`);
* :mod:`.progress` -- the counts and the terminal display;
* :mod:`.run` -- the client: the cluster, the tasks in flight, :func:`run_sweep`.
"""

from .grid import AXES, Point, SweepGrid, build_point, load_sweep_file, parse_axis, point_id, sweep_identity, user_settings
from .planner import NEIGHBOUR_RADIUS, Planner
from .progress import ProgressDisplay, SweepProgress
from .run import SweepInterrupted, SweepResult, run_sweep
from .store import (CERTIFIED, CSV_COLUMNS, PHASES, SweepDirectory, format_csv, infeasible_row, point_row, read_csv,
                    seed_arrays, seed_from_arrays)
from .worker import (PhaseSolve, PointTask, continuation_configs, seed_of, solve_from_neighbour,
                     solve_point, started_from_neighbour, worker_model)

__all__ = [
    "AXES", "CERTIFIED", "CSV_COLUMNS", "NEIGHBOUR_RADIUS", "PHASES", "PhaseSolve", "Planner", "Point", "PointTask",
    "ProgressDisplay", "SweepDirectory", "SweepGrid", "SweepInterrupted", "SweepProgress", "SweepResult",
    "build_point", "continuation_configs", "format_csv",
    "infeasible_row", "load_sweep_file", "parse_axis", "point_id", "point_row", "read_csv", "run_sweep", "seed_arrays",
    "seed_from_arrays", "seed_of", "solve_from_neighbour", "solve_point", "started_from_neighbour", "sweep_identity",
    "user_settings", "worker_model",
]
